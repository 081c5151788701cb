"""Image transforms shared by training, evaluation and inference."""

import numpy as np


def standardize(image):
  """Standardises each image per channel with its own mean and std, as the release does.

  Args:
    image: (..., H, W, C) array of any real dtype (uint8 images included).

  Returns:
    float32 array of the same shape, zero mean and unit std over (H, W) per channel.
  """
  image = np.asarray(image, np.float32)
  mean = image.mean(axis=(-3, -2), keepdims=True)
  std = image.std(axis=(-3, -2), keepdims=True)
  return (image - mean) / np.maximum(std, 1e-6)
