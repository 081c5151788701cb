"""Tests of srh_jax/visualize.py: the KITTI error colours and the comparison figure."""

import cv2
import numpy as np

from srh_jax import visualize


def test_error_colours_follow_the_kitti_scale():
  gt = np.full((1, 4), 40.0, np.float32)  # tolerance max(3, 0.05 * 40) = 3 px
  prediction = np.array([[40.0, 42.0, 100.0, 0.0]], np.float32)  # errors 0, 2/3, 20, 40/3
  valid = np.array([[True, True, True, False]])
  rgb = visualize.colorize_error(prediction, gt, valid)
  assert tuple(rgb[0, 0]) == (49, 54, 149)     # < 1/16 of the tolerance: darkest blue
  assert tuple(rgb[0, 1]) == (224, 243, 248)   # 1/2 .. 1: the last colour under the tolerance
  assert tuple(rgb[0, 2]) == (165, 0, 38)      # >= 16x: darkest red
  assert tuple(rgb[0, 3]) == (0, 0, 0)         # no ground truth: black


def test_comparison_figure_has_a_row_per_method(tmp_path):
  rng = np.random.default_rng(0)
  left = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
  gt = rng.uniform(0, 16, (48, 64)).astype(np.float32)
  valid = gt > 1
  sizes = []
  for methods in (1, 3):
    path = tmp_path / f"{methods}.png"
    predictions = {f"method {i}": (gt + i, f"EPE {i} px") for i in range(methods)}
    visualize.comparison_figure(path, left, gt, valid, predictions, max_disp=16, title="t")
    image = cv2.imread(str(path))
    assert image is not None, path
    sizes.append(image.shape[:2])
  # Two more rows make the figure taller at the same width.
  assert sizes[1][1] == sizes[0][1] and sizes[1][0] > 1.5 * sizes[0][0]
