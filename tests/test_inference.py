"""Tests for srh_jax/inference.py: the grid the model runs at, padding and cropping, layouts.

Random weights at max_disp 16 on 200x250 images (padded to 256x256): one compiled function,
the one tests/test_cli.py runs too.
"""

import jax
import numpy as np
import pytest

from srh_jax.checkpoints import formats
from srh_jax.data import transforms
from srh_jax import inference
from srh_jax.models import regression
from srh_jax.models import srhnet
import test_geometry

H, W, MAX_DISP = 200, 250, 16
OPTIONS = {"aggregation": "srh", "regression": "streaming"}


def test_padded_size():
  assert srhnet.padded_size(H, W) == (256, 256)
  assert srhnet.padded_size(375, 1242) == (384, 1248)
  assert srhnet.padded_size(256, 512) == (256, 512)


def test_random_variables_have_the_model_s_layout():
  image = jax.ShapeDtypeStruct((1, 256, 256, 3), np.float32)
  shapes = jax.eval_shape(srhnet.SRHNet().init, jax.random.key(0), image, image)
  variables = formats.random_variables(0)
  assert jax.tree.structure(variables) == jax.tree.structure(shapes)
  assert all(a.shape == b.shape and a.dtype == b.dtype
             for a, b in zip(jax.tree.leaves(variables), jax.tree.leaves(shapes)))
  # Running variances positive, as BatchNorm in inference mode needs.
  variances = [v for path, v in jax.tree_util.tree_leaves_with_path(variables["batch_stats"])
               if path[-1].key == "var"]
  assert variances and all(float(v.min()) >= 1.0 for v in variances)


def test_predict_pads_at_the_top_left_and_crops_back():
  variables = formats.random_variables(0)
  rng = np.random.default_rng(0)
  left = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
  right = np.roll(left, -3, axis=1)
  disparity = inference.predict(variables, left, right, max_disp=MAX_DISP, **OPTIONS)
  assert disparity.shape == (H, W) and disparity.dtype == np.float32
  # The release's test-time padding, written out: zeros above and left of the standardised
  # images up to 256x256, the disparity's bottom-right H x W kept.
  pad = ((0, 0), (256 - H, 0), (256 - W, 0), (0, 0))
  padded = [np.pad(transforms.standardize(x[None]), pad) for x in (left, right)]
  full = inference._jitted_apply(False, max_disp=MAX_DISP, **OPTIONS)(variables, *padded)
  np.testing.assert_array_equal(disparity, np.asarray(full)[0, 256 - H:, 256 - W:])
  # A batch of one gives the same; a grey image is its three-channel copy.
  batched = inference.predict(variables, left[None], right[None], max_disp=MAX_DISP, **OPTIONS)
  np.testing.assert_array_equal(batched, disparity[None])
  grey = inference.predict(variables, left[..., 0], right[..., 0], max_disp=MAX_DISP, **OPTIONS)
  np.testing.assert_array_equal(grey, inference.predict(
      variables, np.repeat(left[..., :1], 3, -1), np.repeat(right[..., :1], 3, -1),
      max_disp=MAX_DISP, **OPTIONS))


def test_bad_images_are_value_errors():
  variables = formats.random_variables(0)
  image = np.zeros((H, W, 3), np.uint8)
  with pytest.raises(ValueError, match="differ in shape"):
    inference.predict(variables, image, image[:, :-1], max_disp=MAX_DISP)
  with pytest.raises(ValueError, match=r"left image must be .* got shape \(200, 250, 2\)"):
    inference.predict(variables, image[..., :2], image[..., :2], max_disp=MAX_DISP)


def test_predict_confidence_is_cropped_like_the_disparity():
  variables = formats.random_variables(0)
  rng = np.random.default_rng(1)
  left = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
  right = np.roll(left, -3, axis=1)
  disparity, confidence = inference.predict(variables, left, right, max_disp=MAX_DISP,
                                            confidence=True, **OPTIONS)
  assert confidence.shape == (H, W) and confidence.dtype == np.float32
  assert np.all((confidence > 0) & (confidence <= 1))
  pad = ((0, 0), (256 - H, 0), (256 - W, 0), (0, 0))
  padded = [np.pad(transforms.standardize(x[None]), pad) for x in (left, right)]
  full_disparity, measures = inference._jitted_apply(True, max_disp=MAX_DISP, **OPTIONS)(
      variables, *padded)
  np.testing.assert_array_equal(disparity, np.asarray(full_disparity)[0, 256 - H:, 256 - W:])
  np.testing.assert_array_equal(confidence, np.asarray(
      measures[regression.DEFAULT_CONFIDENCE])[0, 256 - H:, 256 - W:])
  # The disparity is the one without confidence (tests/test_confidence.py checks the measures
  # against the full softmax's).
  np.testing.assert_allclose(disparity, inference.predict(
      variables, left, right, max_disp=MAX_DISP, **OPTIONS), atol=1e-4)
  _, every = inference.predict(variables, left, right, max_disp=MAX_DISP, confidence="all",
                               **OPTIONS)
  assert sorted(every) == sorted(regression.CONFIDENCE_MEASURES)
  for name in regression.CONFIDENCE_MEASURES:
    np.testing.assert_array_equal(every[name], np.asarray(measures[name])[0, 256 - H:, 256 - W:])
  with pytest.raises(ValueError, match="confidence must be True, False, .all. or one of"):
    inference.predict(variables, left, right, max_disp=MAX_DISP, confidence="mass")


def test_predict_window_keeps_the_whole_distribution_s_confidence():
  # regression="window" changes the estimate, not the distribution the measures describe; the
  # fold that carries both gives the window's disparity either way.
  variables = formats.random_variables(0)
  rng = np.random.default_rng(1)
  left = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
  right = np.roll(left, -3, axis=1)
  window = dict(OPTIONS, regression="window")
  disparity, confidence = inference.predict(variables, left, right, max_disp=MAX_DISP,
                                            confidence=True, **window)
  _, whole = inference.predict(variables, left, right, max_disp=MAX_DISP, confidence=True,
                               **OPTIONS)
  np.testing.assert_allclose(confidence, whole, rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(disparity, inference.predict(
      variables, left, right, max_disp=MAX_DISP, **window), atol=1e-4)


def _exact_matcher(variables, left, right, *, max_disp, **options):
  """A stand-in for the network: per pixel, the d in 0 .. max_disp whose right pixel x - d has
  exactly the left pixel's colour (random textures make it unique)."""
  del variables, options
  left, right = left.astype(int), right.astype(int)
  costs = np.full((max_disp + 1,) + left.shape[:2], np.inf)
  for d in range(max_disp + 1):
    costs[d, :, d:] = np.abs(left[:, d:] - right[:, :left.shape[1] - d]).sum(-1)
  return np.argmin(costs, 0).astype(np.float32)


def test_right_disparity_runs_the_mirrored_pair(monkeypatch):
  # left(x) = right(x - 5): the right view's pixel x matches the left's x + 5, so d_right = 5
  # wherever x + 5 is inside the image (swapping or not flipping back would break it).
  rng = np.random.default_rng(2)
  right = rng.integers(0, 256, (20, 40, 3), dtype=np.uint8)
  left = np.concatenate([rng.integers(0, 256, (20, 5, 3), dtype=np.uint8), right[:, :-5]], 1)
  monkeypatch.setattr(inference, "predict", _exact_matcher)
  np.testing.assert_array_equal(_exact_matcher(None, left, right, max_disp=8)[:, 5:], 5)
  d_right = inference.right_disparity(None, left, right, max_disp=8)
  assert d_right.shape == (20, 40)
  np.testing.assert_array_equal(d_right[:, :35], 5)


def _matching_apply(seen):
  """A stand-in for `inference._jitted_apply`: per pixel of the padded, standardised pair, the
  d in 0 .. max_disp with the least colour difference to the right pixel x - d (and a
  confidence of 1 / (1 + d)); records each max_disp it is built for."""
  def build(confidence=False, *, max_disp, **options):
    del options
    seen.append(max_disp)

    def apply(variables, left, right):
      del variables
      left, right = np.asarray(left), np.asarray(right)
      costs = np.full((max_disp + 1,) + left.shape[:3], np.inf)
      for d in range(max_disp + 1):
        costs[d, :, :, d:] = np.abs(left[:, :, d:] - right[:, :, :left.shape[2] - d]).sum(-1)
      disparity = np.argmin(costs, 0).astype(np.float32)
      return (disparity, {"std": 1 / (1 + disparity)}) if confidence else disparity
    return apply
  return build


def test_scale_runs_the_resized_pair_and_scales_the_disparity_back(monkeypatch):
  # left(x) = right(x - 3): bicubic upsampling by 2 makes it a shift of 6 px (away from the
  # borders), the network's range 2 * 8, and the disparity resized back and halved is 3.
  rng = np.random.default_rng(3)
  right = rng.integers(0, 256, (40, 72, 3), dtype=np.uint8)
  left = np.concatenate([rng.integers(0, 256, (40, 3, 3), dtype=np.uint8), right[:, :-3]], 1)
  seen = []
  monkeypatch.setattr(inference, "_jitted_apply", _matching_apply(seen))
  disparity, confidence = inference.predict(None, left, right, max_disp=8, scale=2.0,
                                            confidence=True)
  assert seen == [16]
  assert disparity.shape == confidence.shape == (40, 72) and disparity.dtype == np.float32
  np.testing.assert_allclose(disparity[2:-2, 8:-2], 3, atol=1e-5)
  # The stand-in's sigma is its disparity: 6 px at the network, 3 px in the image's pixels.
  np.testing.assert_allclose(confidence[2:-2, 8:-2], 1 / 4, atol=1e-5)
  # A batch gives each pair's map.
  batched = inference.predict(None, np.stack([left, left]), np.stack([right, right]),
                              max_disp=8, scale=2.0)
  assert batched.shape == (2, 40, 72)
  np.testing.assert_array_equal(batched[1], disparity)
  inference.predict(None, left, right, max_disp=10, scale=1.5)
  assert seen[-1] == 16  # the range 10 * 1.5 = 15, rounded up to a multiple of 4
  with pytest.raises(ValueError, match="scale must be a finite number above 0 or a sequence "
                     "of them, got 0"):
    inference.predict(None, left, right, max_disp=8, scale=0)


def test_several_scales_take_each_pixel_from_the_narrowest_distribution(monkeypatch):
  # A stand-in network: at scale 1 (range 8) disparity 1 px with sigma 0.5 px on even columns
  # and 4 px on odd ones; at scale 2 (range 16) disparity 4 px at the network (2 px in the
  # image's pixels) with sigma 2 px there (1 px in the image's). So even columns take scale
  # 1's disparity and confidences, odd columns scale 2's.
  def build(confidence=False, *, max_disp, **options):
    del options
    assert confidence

    def apply(variables, left, right):
      del variables, right
      shape = np.asarray(left).shape[:3]
      if max_disp == 8:
        d, sigma, peak = 1.0, np.where(np.arange(shape[2]) % 2 == 0, 0.5, 4.0), 0.1
      else:
        d, sigma, peak = 4.0, 2.0, 0.9
      ones = np.ones(shape, np.float32)
      return d * ones, {"std": 1 / (1 + sigma * ones), "peak": peak * ones}
    return apply

  monkeypatch.setattr(inference, "_jitted_apply", build)
  image = np.zeros((40, 72, 3), np.uint8)  # even width: the padding keeps column parity
  disparity, measures = inference.predict(None, image, image, max_disp=8, scale=(1, 2),
                                          confidence="all")
  even = np.arange(72) % 2 == 0
  np.testing.assert_allclose(disparity, np.where(even, 1.0, 2.0)[None].repeat(40, 0), atol=1e-6)
  np.testing.assert_allclose(measures["std"][0], np.where(even, 1 / 1.5, 1 / 2), atol=1e-6)
  np.testing.assert_allclose(measures["peak"][0], np.where(even, 0.1, 0.9), atol=1e-6)
  only, std = inference.predict(None, image, image, max_disp=8, scale=[1, 2], confidence=True)
  np.testing.assert_array_equal(only, disparity)
  np.testing.assert_array_equal(std, measures["std"])
  np.testing.assert_array_equal(inference.predict(None, image, image, max_disp=8, scale=(1, 2)),
                                disparity)
  with pytest.raises(ValueError, match=r"got \(1, nan\)"):
    inference.predict(None, image, image, max_disp=8, scale=(1, float("nan")))


def test_choose_range_auto():
  left, right = test_geometry.texture_pair(2, H, W, dx=30)
  pair = left[None], right[None]
  # 30 px matches: 30 x 1.25 + 8 rounded up to 48; at least the weights' 64.
  assert inference.choose_range(*pair, "auto", 1.0) == (48, (1.0,))
  assert inference.choose_range(*pair, "auto", 1.0, trained_max_disp=64) == (64, (1.0,))
  # scale="auto": 192 is over 1.5 x 64, so the pair runs at 64 / 192; 96 is not.
  assert inference.choose_range(*pair, 192, "auto", trained_max_disp=64) == (192, (1 / 3,))
  assert inference.choose_range(*pair, 96, "auto", trained_max_disp=64) == (96, (1.0,))
  with pytest.raises(ValueError, match="needs the weights' training range"):
    inference.choose_range(*pair, 192, "auto")
  flat = np.full((1, H, W, 3), 128, np.uint8)
  with pytest.raises(ValueError, match="--max_disp auto: only 0 feature matches"):
    inference.predict(formats.random_variables(0), flat, flat, max_disp="auto")
