"""Regression: the volume form against a NumPy reference, streaming against volume, the
streamed window against the window over the materialised volume."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from srh_jax.models import regression


def _linear_resize_axis(a, axis, out):
  """PyTorch's linear interpolation with align_corners=False along one axis."""
  n = a.shape[axis]
  src = np.maximum((np.arange(out) + 0.5) * n / out - 0.5, 0)
  lo = np.minimum(np.floor(src).astype(int), n - 1)
  hi = np.minimum(lo + 1, n - 1)
  w = (src - lo).reshape([-1 if d == axis else 1 for d in range(a.ndim)])
  return np.take(a, lo, axis) * (1 - w) + np.take(a, hi, axis) * w


def test_volume_regression_matches_numpy_trilinear_soft_argmin():
  rng = np.random.default_rng(0)
  costs = rng.normal(size=(2, 5, 4, 6)) * 3
  max_disp, height, width = 16, 16, 24
  up = costs
  for axis, out in ((1, max_disp + 1), (2, height), (3, width)):
    up = _linear_resize_axis(up, axis, out)
  logits = -up - (-up).max(axis=1, keepdims=True)
  p = np.exp(logits) / np.exp(logits).sum(axis=1, keepdims=True)
  expected = (p * np.arange(max_disp + 1)[None, :, None, None]).sum(1)
  got = regression.volume(jnp.asarray(costs, jnp.float32), max_disp, height, width)
  np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-4, atol=1e-4)


def test_sharp_minimum_regresses_to_its_disparity():
  # A single low-cost plane j at 1/4 scale maps to full-resolution disparity near
  # (j + 0.5) * (D + 1) / n - 0.5.
  n, max_disp = 13, 48
  costs = np.full((1, n, 4, 4), 100.0, np.float32)
  costs[:, 6] = -100.0
  got = np.asarray(regression.volume(jnp.asarray(costs), max_disp, 16, 16))
  centre = (6 + 0.5) * (max_disp + 1) / n - 0.5
  np.testing.assert_allclose(got, centre, atol=0.6)


@pytest.mark.parametrize("max_disp,n", [(32, 9), (48, 13), (192, 49)])
def test_streaming_equals_volume(max_disp, n):
  rng = np.random.default_rng(max_disp)
  costs = jnp.asarray(rng.normal(size=(2, n, 8, 12)) * 4, jnp.float32)
  vol = regression.volume(costs, max_disp, 32, 48)
  stream = jax.jit(regression.streaming, static_argnums=(1, 2, 3))(costs, max_disp, 32, 48)
  assert float(jnp.max(jnp.abs(vol - stream))) < 1e-3


@pytest.mark.parametrize("max_disp,n,batch,sharp", [(32, 9, 1, False), (192, 49, 2, False),
                                                    (48, 13, 1, True)])
def test_streaming_gradient_equals_volume_gradient(max_disp, n, batch, sharp):
  # The streaming gradient is a hand-written second scan; the volume's is JAX's autodiff of
  # the dense resize and softmax. A random cotangent weighs every pixel differently.
  rng = np.random.default_rng(n)
  costs = rng.normal(size=(batch, n, 4, 6))
  if sharp:  # one-hot softmax: exp(200) overflows float32 unless taken relative to the max
    costs[:, n // 2, 1:3] = -200.0
  costs = jnp.asarray(costs, jnp.float32)
  g = jnp.asarray(rng.normal(size=(batch, 16, 24)), jnp.float32)
  d_vol, vjp_vol = jax.vjp(lambda c: regression.volume(c, max_disp, 16, 24), costs)
  d_stream, vjp_stream = jax.vjp(lambda c: regression.streaming(c, max_disp, 16, 24), costs)
  (g_vol,), (g_stream,) = vjp_vol(g), vjp_stream(g)
  np.testing.assert_allclose(np.asarray(d_stream), np.asarray(d_vol), atol=1e-3)
  assert np.all(np.isfinite(np.asarray(g_stream)))
  np.testing.assert_allclose(np.asarray(g_stream), np.asarray(g_vol), rtol=1e-3, atol=1e-4)


def test_streaming_gradient_keeps_no_full_resolution_plane_per_disparity():
  # Autodiff of the forward scan would keep its 4 carried (B, H, W) planes for each of the 49
  # planes (about 200 planes of buffers); the written-out gradient recomputes them.
  costs = jnp.zeros((1, 49, 16, 32), jnp.float32)
  grad = jax.jit(jax.grad(lambda c: jnp.sum(regression.streaming(c, 192, 64, 128))))
  temp = grad.lower(costs).compile().memory_analysis().temp_size_in_bytes
  assert temp < 40 * 64 * 128 * 4


def _upsampled(costs, max_disp, height, width):
  """The (B, D + 1, H, W) trilinear volume in float64, the disparity axis first."""
  up = np.asarray(costs, np.float64)
  for axis, out in ((1, max_disp + 1), (2, height), (3, width)):
    up = _linear_resize_axis(up, axis, out)
  return up


def _window_reference(costs, max_disp, height, width, radius):
  """The window over the materialised volume: argmax of v = -u over k (the first on ties),
  p_k masked to |k - argmax| <= radius, their weighted mean of k."""
  v = -_upsampled(costs, max_disp, height, width)
  k = np.arange(max_disp + 1)[None, :, None, None]
  p = np.exp(v - v.max(1, keepdims=True))
  p = np.where(np.abs(k - v.argmax(1)[:, None]) <= radius, p, 0)
  return (p * k).sum(1) / p.sum(1)


def _fed_plane_by_plane(costs, max_disp, height, width, radius, with_confidence=False):
  """A window `StreamingFold` fed the planes one at a time, as the recurrent sweep feeds it
  (eagerly: small planes, no compile)."""
  fold = regression.StreamingFold(costs.shape[1], max_disp, height, width, with_confidence,
                                  radius)
  carry = fold.init(costs.shape[0])
  for i in range(costs.shape[1]):
    carry = fold.update(carry, jnp.asarray(costs[:, i], jnp.float32), i)
  return fold.result(carry)


def _profile_costs(profile, noise, shape=(2, 3)):
  """(2, n, *shape) costs: the per-plane profile at every pixel of batch item 0 and reversed
  in disparity in item 1, plus noise * N(0, 1) that varies over the pixels."""
  profile = np.asarray(profile, np.float64)
  costs = np.stack([profile, profile[::-1]])[:, :, None, None] * np.ones(shape)
  return costs + noise * np.random.default_rng(len(profile)).normal(size=costs.shape)


# Profiles over n = 13 planes (D = 48, 49 / 13 = 3.8 px between planes). Zero costs stay
# exactly zero through the resize, so "ties" has equal maxima at k = 0, 1 and k = 47, 48 (the
# clamped ends; the first wins) and "flat top" the whole interval between planes 4 and 5.
# Batch item 1 reverses each, so each maximum at k = 0 is also one at k = D.
PROFILES = {
    "rising": (np.arange(13.0), 0.1),
    "ties": ([0] + [3] * 11 + [0], 0),
    "flat top": ([3] * 4 + [0, 0] + [3] * 7, 0),
    # A second, larger mode 23 px after the first: the window moves.
    "later larger mode": ([4, 4, 4, 1] + [4] * 5 + [0, 4, 4, 4], 0.1),
    # A larger mode 7.5 px after the first: within +-8 of it, outside +-4.
    "nearby larger mode": ([4] * 5 + [0.5, 3, 0] + [4] * 5, 0.1),
}


@pytest.mark.parametrize("radius", [0, 4, 8])
@pytest.mark.parametrize("profile", sorted(PROFILES))
def test_streamed_window_equals_the_window_over_the_volume(profile, radius):
  costs = _profile_costs(*PROFILES[profile])
  got = _fed_plane_by_plane(costs, 48, 7, 10, radius)
  np.testing.assert_allclose(got, _window_reference(costs, 48, 7, 10, radius), atol=1e-4)


@pytest.mark.parametrize("max_disp,n,low,size", [(16, 5, (3, 5), (10, 19)),
                                                 (192, 49, (4, 6), (16, 24))])
def test_window_on_random_costs_equals_the_reference_with_the_whole_distribution_s_measures(
    max_disp, n, low, size):
  rng = np.random.default_rng(max_disp)
  costs = rng.normal(size=(2, n) + low) * 4
  costs[0, n // 3, 1:] = -60.0  # near one-hot pixels
  costs = jnp.asarray(costs, jnp.float32)
  expected = _window_reference(costs, max_disp, *size, regression.WINDOW_RADIUS)
  disp = jax.jit(regression.window, static_argnums=(1, 2, 3))(costs, max_disp, *size)
  np.testing.assert_allclose(disp, expected, atol=1e-4)
  disp, measures = jax.jit(regression.regress_with_confidence, static_argnums=(1, 2, 3, 4))(
      costs, max_disp, *size, "window")
  np.testing.assert_allclose(disp, expected, atol=1e-4)
  _, whole = regression.volume_with_confidence(costs, max_disp, *size)
  for name in regression.CONFIDENCE_MEASURES:
    np.testing.assert_allclose(measures[name], whole[name], rtol=1e-3, atol=1e-4, err_msg=name)


def test_the_window_s_memory_is_flat_in_max_disp():
  # The fold holds WINDOW_RADIUS + 7 planes of (B, H, W) whatever D; the volume form holds
  # D + 1 of them, so at 256x512 it grows about 3x from D = 64 to 192.
  def temp(fn, max_disp):
    costs = jax.ShapeDtypeStruct((1, max_disp // 4 + 1, 64, 128), jnp.float32)
    compiled = jax.jit(lambda c: fn(c, max_disp, 256, 512)).lower(costs).compile()
    return compiled.memory_analysis().temp_size_in_bytes

  streamed = [temp(regression.window, d) for d in (64, 192)]
  assert streamed[1] < 1.3 * streamed[0]
  assert streamed[1] < 64 * 256 * 512 * 4
  assert temp(regression.volume, 192) > 2.5 * temp(regression.volume, 64)


def _window_costs(seed=0, max_disp=16, h=8, w=12):
  return jax.random.normal(jax.random.PRNGKey(seed), (2, max_disp // 4 + 1, h // 4, w // 4)) * 3


def test_a_window_covering_the_range_is_the_release_soft_argmin():
  costs = _window_costs()
  np.testing.assert_allclose(_fed_plane_by_plane(costs, 16, 8, 12, radius=16),
                             regression.volume(costs, 16, 8, 12), rtol=1e-5, atol=1e-5)


def test_a_zero_window_is_the_most_probable_disparity():
  costs = _window_costs(1)
  prob = np.exp(np.asarray(regression.log_prob(costs, 16, 8, 12)))
  np.testing.assert_allclose(_fed_plane_by_plane(costs, 16, 8, 12, radius=0), prob.argmax(1),
                             atol=1e-5)


def test_the_window_keeps_the_mode_that_a_bimodal_mean_misses():
  # Two planes of equal low cost, 0 and 16 px, and a higher one between: the release's mean
  # lands near 8 px, between the modes; a +-4 px window around the argmax stays at one of them.
  costs = np.full((1, 16 // 4 + 1, 1, 1), 10.0, np.float32)
  costs[0, 0], costs[0, -1] = 0.0, 0.1
  full = float(regression.volume(costs, 16, 4, 4)[0, 0, 0])
  local = float(regression.window(costs, 16, 4, 4)[0, 0, 0])
  assert 6 < full < 10
  assert local < 1
  # By hand: plane 0 (cost 0) upsampled to disparities 0 and 1 keeps cost 0 there (the
  # half-pixel mapping clamps below plane 0's centre at 1.5); over k = 0 .. 4 the window
  # averages k under p_k proportional to exp(-cost_k).
  up = np.asarray(regression.log_prob(costs, 16, 4, 4))[0, :, 0, 0]
  k = np.arange(5)
  np.testing.assert_allclose(local, np.sum(k * np.exp(up[:5])) / np.sum(np.exp(up[:5])),
                             rtol=1e-5)


def test_window_fed_with_confidence_is_the_window_and_the_whole_distribution_s_measures():
  # As the recurrent sweep feeds it with confidence=True.
  costs = _window_costs(2)
  disp, measures = _fed_plane_by_plane(costs, 16, 8, 12, regression.WINDOW_RADIUS, True)
  np.testing.assert_allclose(
      disp, _window_reference(costs, 16, 8, 12, regression.WINDOW_RADIUS), atol=1e-4)
  _, whole = regression.volume_with_confidence(costs, 16, 8, 12)
  for name in regression.CONFIDENCE_MEASURES:
    np.testing.assert_allclose(measures[name], whole[name], rtol=1e-4, atol=1e-5)
  np.testing.assert_array_equal(regression.regress(costs, 16, 8, 12, "window"),
                                regression.window(costs, 16, 8, 12))
