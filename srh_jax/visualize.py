"""Colour maps for disparity and error images (TensorBoard, evaluation outputs, the predict CLI).

  rgb = visualize.colorize_disparity(disparity, vmin=0, vmax=192)       # (H, W, 3) uint8
  rgb = visualize.colorize_error(prediction, gt, valid)                 # (H, W, 3) uint8
  visualize.write_png(path, rgb)
"""

import cv2
import matplotlib
import numpy as np

# KITTI devkit's error colour scale: (upper bound in units of the 3 px / 5 % tolerance, colour).
_ERROR_BINS = (
    (0.0625, (49, 54, 149)), (0.125, (69, 117, 180)), (0.25, (116, 173, 209)),
    (0.5, (171, 217, 233)), (1.0, (224, 243, 248)), (2.0, (254, 224, 144)),
    (4.0, (253, 174, 97)), (8.0, (244, 109, 67)), (16.0, (215, 48, 39)),
    (np.inf, (165, 0, 38)))


def colorize_disparity(disparity, vmin=None, vmax=None, cmap="magma"):
  """Maps a disparity image to colours (near = bright).

  Args:
    disparity: (H, W) array; non-finite values are drawn black.
    vmin, vmax: the range mapped onto the colour map; by default the finite min and max.
    cmap: a matplotlib colour map name.

  Returns:
    (H, W, 3) uint8 RGB image.
  """
  disparity = np.asarray(disparity, np.float32)
  if disparity.ndim != 2:
    raise ValueError(f"colorize_disparity expects an (H, W) disparity, got shape {disparity.shape}")
  finite = np.isfinite(disparity)
  values = disparity[finite]
  if vmin is None:
    vmin = float(values.min()) if values.size else 0.0
  if vmax is None:
    vmax = float(values.max()) if values.size else vmin + 1.0
  scaled = np.clip((np.where(finite, disparity, vmin) - vmin) / max(vmax - vmin, 1e-6), 0, 1)
  rgb = matplotlib.colormaps[cmap](scaled)[..., :3]
  rgb[~finite] = 0
  return np.round(rgb * 255).astype(np.uint8)


def colorize_error(prediction, gt, valid=None, abs_thresh=3.0, rel_thresh=0.05):
  """Colours the disparity error as the KITTI devkit does (blue = small, red = large).

  The error is measured in units of the outlier tolerance max(abs_thresh, rel_thresh * gt), so
  colours above the middle (yellow to red) are D1 outliers. Pixels without ground truth are black.

  Args:
    prediction, gt: (H, W) disparities.
    valid: (H, W) bool, True where ground truth exists; by default finite gt > 0.
    abs_thresh, rel_thresh: the outlier tolerance (3 px and 5 % for KITTI D1).

  Returns:
    (H, W, 3) uint8 RGB image.
  """
  prediction = np.asarray(prediction, np.float32)
  gt = np.asarray(gt, np.float32)
  if prediction.shape != gt.shape or prediction.ndim != 2:
    raise ValueError(f"colorize_error expects two (H, W) arrays of one shape, got "
                     f"{prediction.shape} and {gt.shape}")
  valid = np.isfinite(gt) & (gt > 0) if valid is None else np.asarray(valid, bool)
  with np.errstate(invalid="ignore"):
    error = np.abs(prediction - gt) / np.maximum(abs_thresh, rel_thresh * np.abs(gt))
  rgb = np.zeros(gt.shape + (3,), np.uint8)
  lower = 0.0
  for upper, colour in _ERROR_BINS:
    rgb[valid & (error >= lower) & (error < upper)] = colour
    lower = upper
  rgb[valid & ~np.isfinite(error)] = _ERROR_BINS[-1][1]
  return rgb


def write_png(path, rgb):
  """Writes an (H, W, 3) uint8 RGB image as PNG (raises OSError if it cannot be written)."""
  rgb = np.asarray(rgb)
  if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[-1] != 3:
    raise ValueError(f"write_png expects an (H, W, 3) uint8 image, got {rgb.dtype} {rgb.shape}")
  if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
    raise OSError(f"could not write {path}")
