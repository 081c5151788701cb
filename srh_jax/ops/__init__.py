"""Array operators below the Flax modules: the convolution and its backends (conv.py)."""
