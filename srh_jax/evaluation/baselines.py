"""Classical baselines scored through the same protocol as the network: OpenCV's StereoSGBM.

  disparity = baselines.sgbm(left_uint8, right_uint8, max_disp=192)
  python evaluate.py --baseline=sgbm --config=configs/pretrain.py --output_dir=out/sgbm_ood

SGBM leaves pixels without a match (occlusions, failed uniqueness or left-right checks). Like the
KITTI development kit, which fills missing predictions before scoring, those pixels get the
smaller (farther) of the nearest valid disparities to their left and right on the same row, so
every pixel is scored, as the network's are.
"""

import cv2
import numpy as np

# Parameters (OpenCV's documented recommendations for colour images, P1 = 8 * channels * size^2,
# P2 = 32 * channels * size^2, with the three-way mode); fixed, never tuned on any data set.
BLOCK_SIZE = 5
SGBM_PARAMETERS = {
    "blockSize": BLOCK_SIZE,
    "P1": 8 * 3 * BLOCK_SIZE**2,
    "P2": 32 * 3 * BLOCK_SIZE**2,
    "disp12MaxDiff": 1,
    "preFilterCap": 63,
    "uniquenessRatio": 10,
    "speckleWindowSize": 100,
    "speckleRange": 2,
    "mode": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
}


def fill_invalid(disparity, valid):
  """Fills invalid pixels per row with the smaller of the nearest valid values left and right.

  Args:
    disparity: (H, W) float32.
    valid: (H, W) bool.

  Returns:
    (H, W) float32; rows without any valid pixel become 0.
  """
  h, w = disparity.shape
  columns = np.broadcast_to(np.arange(w), (h, w))
  # Index of the nearest valid pixel at or left of each pixel (-1: none), and at or right (w: none).
  left_index = np.maximum.accumulate(np.where(valid, columns, -1), axis=1)
  right_index = np.minimum.accumulate(np.where(valid, columns, w)[:, ::-1], axis=1)[:, ::-1]
  rows = np.arange(h)[:, None]
  padded = np.concatenate([disparity, np.zeros((h, 1), disparity.dtype)], axis=1)
  inf = np.float32(np.inf)
  from_left = np.where(left_index >= 0, padded[rows, np.maximum(left_index, 0)], inf)
  from_right = np.where(right_index < w, padded[rows, np.minimum(right_index, w)], inf)
  filled = np.minimum(from_left, from_right)
  return np.where(np.isfinite(filled), filled, 0).astype(np.float32)


def sgbm(left, right, *, max_disp=192):
  """StereoSGBM disparity of the left view, holes filled (`fill_invalid`).

  Args:
    left, right: uint8 images (H, W) or (H, W, 1|3) (RGB), the same shape.
    max_disp: disparity range; SGBM searches 0 .. max_disp rounded up to a multiple of 16.

  Returns:
    float32 (H, W) disparity.
  """
  left, right = np.asarray(left), np.asarray(right)
  if left.shape != right.shape or left.ndim not in (2, 3) or left.dtype != np.uint8:
    raise ValueError(f"sgbm needs two uint8 images of one shape (H, W[, C]), got {left.shape} "
                     f"{left.dtype} and {right.shape} {right.dtype}")
  if max_disp <= 0:
    raise ValueError(f"sgbm: max_disp must be positive, got {max_disp}")
  num_disparities = -(-int(max_disp) // 16) * 16
  matcher = cv2.StereoSGBM_create(minDisparity=0, numDisparities=num_disparities,
                                  **SGBM_PARAMETERS)
  # OpenCV takes BGR; grey inputs are used as they are.
  to_bgr = lambda image: image[..., ::-1].copy() if image.ndim == 3 and image.shape[2] == 3 else image
  raw = matcher.compute(to_bgr(left), to_bgr(right))  # int16, 4 fractional bits; < 0: no match
  disparity = raw.astype(np.float32) / 16.0
  return fill_invalid(disparity, raw >= 0)


# name -> (function, its fixed parameters).
METHODS = {"sgbm": (sgbm, SGBM_PARAMETERS)}


def _method(name):
  if name not in METHODS:
    raise ValueError(f"unknown baseline {name!r}; expected one of {sorted(METHODS)}")
  return METHODS[name]


def predictor(name, max_disp):
  """predict(left, right) -> (H, W) disparity of the baseline `name` (a key of METHODS)."""
  function, _ = _method(name)
  return lambda left, right: function(left, right, max_disp=max_disp)


def describe(name):
  """What metrics.json records of the baseline: its name and parameters."""
  _, parameters = _method(name)
  return {"method": f"baseline {name}", "parameters": {k: int(v) for k, v in parameters.items()},
          "holes": "filled per row with the smaller neighbouring valid disparity"}
