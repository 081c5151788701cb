"""Weights on disk: the checkpoint formats and the loader for all of them (formats.py), the
weights shipped in weights/ (pretrained.py), packaging a run's weights (package.py) and the
import of the authors' PyTorch release (pytorch.py, with its key list in reference/)."""
