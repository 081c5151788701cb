"""Stereo data: file formats, datasets, the synthetic generator, transforms and the input pipeline."""
