"""Native kernels for XLA:CPU (oneDNN convolutions)."""
