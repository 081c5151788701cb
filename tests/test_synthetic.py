"""Tests for srh_jax.data.synthetic: determinism, ranges and stereo geometry."""

import cv2
import numpy as np
import pytest

from srh_jax.data import synthetic


def _warp_right_to_left(right, disparity):
  """Bilinear sample of right at (x - d, y): the left view as the right camera saw it."""
  height, width = disparity.shape
  map_x = np.arange(width, dtype=np.float32)[None, :] - disparity
  map_y = np.repeat(np.arange(height, dtype=np.float32)[:, None], width, axis=1)
  return cv2.remap(right.astype(np.float32),
                   map_x,
                   map_y,
                   cv2.INTER_LINEAR,
                   borderMode=cv2.BORDER_REPLICATE)


def test_deterministic_per_seed_and_index():
  a = synthetic.generate(3, 5, 48, 64, 32)
  b = synthetic.generate(3, 5, 48, 64, 32)
  for key in ("left", "right", "disparity", "valid", "nocc"):
    np.testing.assert_array_equal(a[key], b[key])
  assert a["name"] == b["name"]
  assert not np.array_equal(a["left"], synthetic.generate(3, 6, 48, 64, 32)["left"])
  assert not np.array_equal(a["left"], synthetic.generate(4, 5, 48, 64, 32)["left"])


@pytest.mark.parametrize("height, width, max_disp", [(37, 61, 16), (64, 96, 48), (128, 256, 192)])
def test_shapes_dtypes_and_disparity_range(height, width, max_disp):
  for index in range(4):
    sample = synthetic.generate(0, index, height, width, max_disp)
    assert sample["left"].shape == sample["right"].shape == (height, width, 3)
    assert sample["left"].dtype == sample["right"].dtype == np.uint8
    assert sample["disparity"].shape == (height, width) and sample["disparity"].dtype == np.float32
    assert sample["valid"].dtype == sample["nocc"].dtype == bool
    assert sample["valid"].all()
    assert sample["disparity"].min() >= 0 and sample["disparity"].max() < max_disp


def test_integer_mode_right_view_matches_left_exactly_on_non_occluded_pixels():
  height, width = 96, 160
  for index in range(6):
    sample = synthetic.generate(7, index, height, width, 64, integer_disparity=True, noise_std=0)
    disparity, nocc = sample["disparity"], sample["nocc"]
    np.testing.assert_array_equal(disparity, np.round(disparity))
    x_right = np.arange(width)[None, :] - disparity.astype(int)
    # Out-of-frame correspondences are occluded by definition.
    assert not nocc[x_right < 0].any()
    assert nocc.mean() > 0.3
    rows = np.arange(height)[:, None]
    warped = sample["right"][rows, np.clip(x_right, 0, width - 1)]
    np.testing.assert_array_equal(warped[nocc], sample["left"][nocc])


def test_slanted_planes_warp_close_to_left_view():
  sample = synthetic.generate(11, 0, 128, 256, 64, noise_std=0)
  left = sample["left"].astype(np.float32)
  # Keep pixels whose 3x3 neighbourhood is non-occluded: bilinear sampling mixes neighbours.
  inner = cv2.erode(sample["nocc"].astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
  error = np.abs(_warp_right_to_left(sample["right"], sample["disparity"]) - left)[inner]
  no_shift = np.abs(
      _warp_right_to_left(sample["right"], np.zeros_like(sample["disparity"])) - left)[inner]
  assert inner.mean() > 0.3
  assert np.median(error) < 2.0
  assert np.median(error) * 5 < np.median(no_shift)


def test_sensor_noise_is_independent_between_views():
  clean = synthetic.generate(2, 0, 64, 96, 32, integer_disparity=True, noise_std=0)
  noisy = synthetic.generate(2, 0, 64, 96, 32, integer_disparity=True, noise_std=4.0)
  np.testing.assert_array_equal(clean["disparity"], noisy["disparity"])
  diff_left = noisy["left"].astype(float) - clean["left"]
  diff_right = noisy["right"].astype(float) - clean["right"]
  assert 3.0 < diff_left.std() < 5.0
  assert not np.array_equal(diff_left, diff_right)


def test_dataset_sequence():
  dataset = synthetic.SyntheticDataset(seed=1, length=3, height=32, width=48, max_disp=16)
  assert len(dataset) == 3
  np.testing.assert_array_equal(dataset[2]["left"], synthetic.generate(1, 2, 32, 48, 16)["left"])
  np.testing.assert_array_equal(dataset[-1]["left"], dataset[2]["left"])
  with pytest.raises(IndexError, match="index 3 out of range for length 3"):
    dataset[3]


def test_bad_arguments():
  with pytest.raises(ValueError, match="height and width must be positive"):
    synthetic.generate(0, 0, 0, 32, 16)
  with pytest.raises(ValueError, match="max_disp must be at least"):
    synthetic.generate(0, 0, 32, 32, 2)
  with pytest.raises(ValueError, match="length must be positive"):
    synthetic.SyntheticDataset(0, 0, 32, 32, 16)
