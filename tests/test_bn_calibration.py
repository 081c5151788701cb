"""Tests of srh_jax.bn_calibration against statistics computed by hand."""

import flax.linen as nn
import jax
import numpy as np
import pytest

from srh_jax import bn_calibration


class _TwoViews(nn.Module):
  """One BatchNorm applied to each view in turn, as the feature extractor is in training."""
  momentum: float = 0.9

  @nn.compact
  def __call__(self, left, right, train=False):
    norm = nn.BatchNorm(use_running_average=not train, momentum=self.momentum)
    return norm(left) + norm(right)


def test_recalibrate_is_the_mean_of_each_batch_statistics():
  rng = np.random.default_rng(0)
  model = _TwoViews()
  batches = [(rng.normal(3 * k, 1 + k, (2, 4, 4, 5)).astype(np.float32),
              rng.normal(-k, 2, (2, 4, 4, 5)).astype(np.float32)) for k in range(3)]
  variables = model.init(jax.random.key(0), *batches[0])
  variables = {"params": variables["params"],
               "batch_stats": jax.tree.map(lambda a: a + 7.0, variables["batch_stats"])}
  result = bn_calibration.recalibrate(model, variables, batches)

  # Two calls per batch: new = m (m old + (1 - m) s_left) + (1 - m) s_right, so each batch's
  # statistic is (m s_left + s_right) / (1 + m); Flax's variance is the biased one.
  m = 0.9
  stat = lambda x, f: f(x.reshape(-1, x.shape[-1]), axis=0)
  for name, f in (("mean", np.mean), ("var", np.var)):
    expected = np.mean([(m * stat(l, f) + stat(r, f)) / (1 + m) for l, r in batches], axis=0)
    got = np.asarray(result["batch_stats"]["BatchNorm_0"][name])
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-4)
  assert result["params"] is variables["params"]


def test_recalibrate_needs_batches():
  model = _TwoViews()
  x = np.zeros((1, 2, 2, 3), np.float32)
  variables = model.init(jax.random.key(0), x, x)
  with pytest.raises(ValueError, match="no batches"):
    bn_calibration.recalibrate(model, variables, [])
