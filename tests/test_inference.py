"""Tests for srh_jax/inference.py: the grid the model runs at, padding and cropping, layouts.

Random weights at max_disp 16 on 200x250 images (padded to 256x256): one compiled function,
the one tests/test_cli.py runs too.
"""

import jax
import numpy as np
import pytest

from srh_jax import inference
from srh_jax.data import transforms
from srh_jax.models import srhnet

H, W, MAX_DISP = 200, 250, 16
OPTIONS = {"aggregation": "srh", "regression": "streaming"}


def test_padded_size():
  assert inference.padded_size(H, W) == (256, 256)
  assert inference.padded_size(375, 1242) == (384, 1248)
  assert inference.padded_size(256, 512) == (256, 512)


def test_random_variables_have_the_model_s_layout():
  image = jax.ShapeDtypeStruct((1, 256, 256, 3), np.float32)
  shapes = jax.eval_shape(srhnet.SRHNet().init, jax.random.key(0), image, image)
  variables = inference.random_variables(0)
  assert jax.tree.structure(variables) == jax.tree.structure(shapes)
  assert all(a.shape == b.shape and a.dtype == b.dtype
             for a, b in zip(jax.tree.leaves(variables), jax.tree.leaves(shapes)))
  # Running variances positive, as BatchNorm in inference mode needs.
  variances = [v for path, v in jax.tree_util.tree_leaves_with_path(variables["batch_stats"])
               if path[-1].key == "var"]
  assert variances and all(float(v.min()) >= 1.0 for v in variances)


def test_predict_pads_at_the_top_left_and_crops_back():
  variables = inference.random_variables(0)
  rng = np.random.default_rng(0)
  left = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
  right = np.roll(left, -3, axis=1)
  disparity = inference.predict(variables, left, right, max_disp=MAX_DISP, **OPTIONS)
  assert disparity.shape == (H, W) and disparity.dtype == np.float32
  # The release's test-time padding, written out: zeros above and left of the standardised
  # images up to 256x256, the disparity's bottom-right H x W kept.
  pad = ((0, 0), (256 - H, 0), (256 - W, 0), (0, 0))
  padded = [np.pad(transforms.standardize(x[None]), pad) for x in (left, right)]
  full = inference._jitted_apply(max_disp=MAX_DISP, **OPTIONS)(variables, *padded)
  np.testing.assert_array_equal(disparity, np.asarray(full)[0, 256 - H:, 256 - W:])
  # A batch of one gives the same; a grey image is its three-channel copy.
  batched = inference.predict(variables, left[None], right[None], max_disp=MAX_DISP, **OPTIONS)
  np.testing.assert_array_equal(batched, disparity[None])
  grey = inference.predict(variables, left[..., 0], right[..., 0], max_disp=MAX_DISP, **OPTIONS)
  np.testing.assert_array_equal(grey, inference.predict(
      variables, np.repeat(left[..., :1], 3, -1), np.repeat(right[..., :1], 3, -1),
      max_disp=MAX_DISP, **OPTIONS))


def test_bad_images_are_value_errors():
  variables = inference.random_variables(0)
  image = np.zeros((H, W, 3), np.uint8)
  with pytest.raises(ValueError, match="differ in shape"):
    inference.predict(variables, image, image[:, :-1], max_disp=MAX_DISP)
  with pytest.raises(ValueError, match=r"left image must be .* got shape \(200, 250, 2\)"):
    inference.predict(variables, image[..., :2], image[..., :2], max_disp=MAX_DISP)
