"""benchmarks/local_soft_argmin.py: the windowed soft-argmin against its two limits."""

import jax
import numpy as np

from benchmarks import local_soft_argmin
from srh_jax.models import regression

MAX_DISP, H, W = 16, 8, 12


def _costs(seed=0):
  return jax.random.normal(jax.random.PRNGKey(seed), (2, MAX_DISP // 4 + 1, H // 4, W // 4)) * 3


def test_a_window_covering_the_range_is_the_release_soft_argmin():
  costs = _costs()
  np.testing.assert_allclose(local_soft_argmin.windowed(MAX_DISP)(costs, MAX_DISP, H, W),
                             regression.volume(costs, MAX_DISP, H, W), rtol=1e-5, atol=1e-5)


def test_a_zero_window_is_the_most_probable_disparity():
  costs = _costs(1)
  prob = np.exp(np.asarray(regression.log_prob(costs, MAX_DISP, H, W)))
  np.testing.assert_allclose(local_soft_argmin.windowed(0)(costs, MAX_DISP, H, W),
                             prob.argmax(1), atol=1e-5)


def test_the_window_keeps_the_mode_that_a_bimodal_mean_misses():
  # Two planes of equal low cost, 0 and 16 px, and a higher one between: the release's mean
  # lands near 8 px, between the modes; a +-4 px window around the argmax stays at one of them.
  costs = np.full((1, MAX_DISP // 4 + 1, 1, 1), 10.0, np.float32)
  costs[0, 0], costs[0, -1] = 0.0, 0.1
  full = float(regression.volume(costs, MAX_DISP, 4, 4)[0, 0, 0])
  local = float(local_soft_argmin.windowed(4)(costs, MAX_DISP, 4, 4)[0, 0, 0])
  assert 6 < full < 10
  assert local < 1
