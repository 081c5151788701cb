"""Array operators below the Flax modules: the convolution (conv.py) and its oneDNN backend
(onednn.py, an XLA FFI library built from onednn_conv.cc: `python -m srh_jax.ops.onednn --build`)."""
