"""Tests for srh_jax.data.transforms: standardisation and the training augmentations."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import default
from srh_jax.data import transforms


def _coded_sample(height=32, width=48):
  """A sample whose arrays encode their own pixel coordinates, so crops can be located."""
  ys, xs = np.mgrid[:height, :width]
  left = np.stack([ys, xs, np.zeros_like(xs)], axis=-1).astype(np.uint8)
  return {
      "left": left,
      "right": left + 1,
      "disparity": (ys * 100 + xs).astype(np.float32),
      "valid": (xs % 2 == 0),
      "nocc": (ys % 2 == 0),
      "name": "coded",
  }


def _pair(seed=0, height=24, width=32):
  rng = np.random.default_rng(seed)
  return rng.integers(0, 256, (height, width, 3), dtype=np.uint8), rng.integers(0,
                                                                                256,
                                                                                (height, width, 3),
                                                                                dtype=np.uint8)


def test_standardize_zero_mean_unit_std_per_channel():
  image = np.random.default_rng(0).integers(0, 256, (2, 8, 10, 3)).astype(np.uint8)
  out = transforms.standardize(image)
  assert out.dtype == np.float32
  np.testing.assert_allclose(out.mean(axis=(1, 2)), 0, atol=1e-5)
  np.testing.assert_allclose(out.std(axis=(1, 2)), 1, atol=1e-4)


def _standardized_exactly(image):
  """Per-image, per-channel standardisation with correctly rounded sums (math.fsum), float64."""
  values = np.asarray(image, np.float64)
  flat = values.reshape((-1,) + values.shape[-3:])
  out = np.empty_like(flat)
  for b in range(flat.shape[0]):
    for c in range(flat.shape[-1]):
      channel = flat[b, ..., c]
      mean = math.fsum(channel.ravel()) / channel.size
      std = math.sqrt(math.fsum(((channel - mean)**2).ravel()) / channel.size)
      out[b, ..., c] = (channel - mean) / std
  return out.reshape(values.shape)


def _hard_images():
  rng = np.random.default_rng(0)
  return {
      # Large and odd-sized: a float32 sum over (H, W) drifts (the release's 500x741 case).
      "uint8_500x741": rng.integers(0, 256, (500, 741, 3), dtype=np.uint8),
      # Large mean, tiny std (about 0.14): a float32 mean is off by a visible part of the std.
      "uint8_near_constant": np.where(rng.random((2, 250, 301, 3)) < 0.02, 201,
                                      200).astype(np.uint8),
      "float32_200_std_0.01": (200 + 0.01 * rng.standard_normal((300, 257, 3))).astype(np.float32),
  }


@pytest.mark.parametrize("xp", ["numpy", "jax.numpy"])
@pytest.mark.parametrize("name", list(_hard_images()))
def test_standardize_matches_float64(name, xp):
  image = _hard_images()[name]
  if xp == "numpy":
    out = transforms.standardize(image)
  else:
    out = jax.jit(lambda x: transforms.standardize(x, jnp))(image)
  assert out.dtype == np.float32
  # The release's float64 statistics to ~1e-6 relative (absolute below 1): float32 output
  # rounding is 6e-8, and float32 statistics are off by 1e-5 .. 1e-1 on these images.
  np.testing.assert_allclose(np.asarray(out), _standardized_exactly(image), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("xp", [np, jnp])
def test_standardize_constant_channel_gives_zeros(xp):
  image = np.random.default_rng(1).integers(0, 256, (16, 20, 3), dtype=np.uint8)
  image[..., 1] = 77
  out = np.asarray(transforms.standardize(image, xp))
  np.testing.assert_array_equal(out[..., 1], 0)
  np.testing.assert_allclose(out[..., 0].std(), 1, rtol=1e-5)


def test_compensated_sum_recovers_what_float32_rounds_away():
  # Each 1 added to +-1e8 is below float32 rounding (ulp 8) there; the exact sum is 2000.
  x = np.tile(np.array([1e8, 1, -1e8, 1], np.float32), 1000).reshape(2, -1, 1)
  compensated_sum = transforms._compensated_sum  # pylint: disable=protected-access
  total = jax.jit(lambda a: compensated_sum(a, (0, 1)))(x)
  assert total.shape == (1, 1, 1)
  assert float(total[0, 0, 0]) == 2000


def test_random_crop_same_window_everywhere():
  sample = _coded_sample()
  out = transforms.random_crop(sample, (16, 20), np.random.default_rng(3))
  y0, x0 = int(out["left"][0, 0, 0]), int(out["left"][0, 0, 1])
  window = (slice(y0, y0 + 16), slice(x0, x0 + 20))
  for key in ("left", "right", "disparity", "valid", "nocc"):
    assert out[key].shape[:2] == (16, 20)
    np.testing.assert_array_equal(out[key], sample[key][window])
  assert out["name"] == "coded"
  positions = {
      tuple(transforms.random_crop(sample, (16, 20), np.random.default_rng(s))["left"][0, 0, :2])
      for s in range(20)
  }
  assert len(positions) > 5


def test_random_crop_pads_small_samples_as_invalid():
  sample = _coded_sample(10, 12)
  out = transforms.random_crop(sample, (16, 20), np.random.default_rng(0))
  assert out["left"].shape == (16, 20, 3)
  np.testing.assert_array_equal(out["left"][:10, :12], sample["left"])
  assert not out["valid"][10:].any() and not out["valid"][:, 12:].any()
  assert not out["left"][10:].any()


def test_random_scale_scales_disparity_with_width():
  sample = _coded_sample()
  sample["disparity"] = np.full((32, 48), 10.0, np.float32)
  sample["valid"] = np.ones((32, 48), bool)
  out = transforms.random_scale(sample, np.random.default_rng(0), (1.0, 1.0))  # scale exactly 2
  assert out["left"].shape == (64, 96, 3)
  np.testing.assert_array_equal(out["disparity"], 20.0)
  assert out["valid"].all()
  out = transforms.random_scale(sample, np.random.default_rng(0), (-3.0, -3.0), min_size=(16, 40))
  assert out["left"].shape[0] >= 16 and out["left"].shape[1] >= 40
  np.testing.assert_allclose(out["disparity"], 10.0 * out["left"].shape[1] / 48)


def test_random_scale_keeps_sparse_ground_truth_sparse():
  sample = _coded_sample(64, 64)
  sample["valid"] = np.random.default_rng(1).random((64, 64)) < 0.3
  out = transforms.random_scale(sample, np.random.default_rng(0), (-0.5, -0.5))
  assert abs(out["valid"].mean() - 0.3) < 0.08
  # Nearest-neighbour resizing only ever copies existing disparities, scaled by the width ratio.
  ratio = out["left"].shape[1] / 64
  assert set(np.unique(out["disparity"] / ratio).round(3)) <= set(
      np.unique(sample["disparity"]).round(3))


def test_symmetric_jitter_keeps_views_consistent_and_asymmetric_does_not():
  config = default.get_config().data.augment
  image, _ = _pair()
  config.asymmetric_prob = 0.0
  left, right = transforms.photometric_jitter(image, image, np.random.default_rng(0), config)
  np.testing.assert_array_equal(left, right)
  assert not np.array_equal(left, image)
  config.asymmetric_prob = 1.0
  left, right = transforms.photometric_jitter(image, image, np.random.default_rng(0), config)
  assert not np.array_equal(left, right)


def test_jitter_identity_settings_and_grey_invariance():
  config = default.get_config().data.augment
  config.update(brightness=0.0, contrast=0.0, saturation=0.0, hue=0.0, gamma=(1.0, 1.0))
  left, right = _pair()
  out_left, out_right = transforms.photometric_jitter(left, right, np.random.default_rng(0), config)
  assert np.abs(out_left.astype(int) - left).max() <= 1
  assert np.abs(out_right.astype(int) - right).max() <= 1
  # A hue rotation maps greys to themselves.
  config.update(hue=0.5)
  grey = np.repeat(left[..., :1], 3, axis=-1)
  out, _ = transforms.photometric_jitter(grey, grey, np.random.default_rng(0), config)
  assert np.abs(out.astype(int) - grey).max() <= 1
  # Brightness alone scales a flat grey image by a factor in [0.6, 1.4].
  config.update(hue=0.0, brightness=0.4)
  flat = np.full((8, 8, 3), 100, np.uint8)
  values = set()
  for seed in range(20):
    out, _ = transforms.photometric_jitter(flat, flat, np.random.default_rng(seed), config)
    assert len(np.unique(out)) == 1
    values.add(int(out[0, 0, 0]))
  assert min(values) >= 60 and max(values) <= 140 and len(values) > 5


def test_occlude_right_paints_mean_colour_rectangle():
  _, right = _pair(height=64, width=96)
  out = transforms.occlude_right(right, np.random.default_rng(0), (10, 20))
  changed = np.any(out != right, axis=-1)
  ys, xs = np.nonzero(changed)
  assert changed.mean() > 0
  np.testing.assert_array_equal(
      out[changed],
      np.rint(right.reshape(-1, 3).mean(0)).astype(np.uint8)[None].repeat(changed.sum(), 0))
  assert ys.max() - ys.min() < 64 and xs.max() - xs.min() < 96


@pytest.mark.parametrize("switch", ["none", "photometric", "occlusion", "scaling", "all"])
def test_augment_shapes_and_determinism(switch):
  config = default.get_config().data.augment
  for name in ("photometric", "occlusion", "scaling"):
    config[name] = switch in (name, "all")
  config.occlusion_prob = 1.0
  sample = _coded_sample(40, 60)
  sample["left"] = np.random.default_rng(5).integers(0, 256, (40, 60, 3), dtype=np.uint8)
  a = transforms.augment(dict(sample), (24, 32), np.random.default_rng(9), config)
  b = transforms.augment(dict(sample), (24, 32), np.random.default_rng(9), config)
  for key in ("left", "right", "disparity", "valid", "nocc"):
    assert a[key].shape[:2] == (24, 32)
    np.testing.assert_array_equal(a[key], b[key])
  assert a["left"].dtype == np.uint8 and a["disparity"].dtype == np.float32
