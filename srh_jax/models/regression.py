"""Disparity regression: upsample the per-disparity cost maps, soft-argmin over disparity.

"volume": the release's form. Stack the (B, D/4 + 1, h, w) costs, trilinearly upsample to
(B, D + 1, H, W) (align_corners=False semantics), p = softmax(-cost), d = sum_k k p_k.

"streaming": the same result with O(H * W) memory. Trilinear resizing is separable, so
full-resolution plane k is (1 - a_k) S(c[j_k]) + a_k S(c[j_k + 1]), S the spatial
bilinear resize of a low-resolution plane; an online softmax over k (running max,
running sum of exp, running sum of k * exp) never holds more than a few planes.

The streaming form resizes each low-resolution plane once, by gathering the two
neighbouring samples and blending them (what the separable linear kernel reduces to
when upsampling).
"""

import jax
import jax.numpy as jnp
import numpy as np

MODES = ("volume", "streaming")


def _taps(n, num_out):
  """Source samples and weights of each output (half-pixel linear mapping, clamped)."""
  src = (np.arange(num_out) + 0.5) * n / num_out - 0.5
  src = np.clip(src, 0, n - 1)
  j0 = np.minimum(np.floor(src).astype(np.int32), n - 1)
  j1 = np.minimum(j0 + 1, n - 1)
  return j0, j1, (src - j0).astype(np.float32)


def _resize_axis(x, axis, num_out):
  """Linear resize of one axis of x (align_corners=False): two gathers and a blend.

  The same samples and weights as jax.image.resize's 'linear' kernel when upsampling,
  without its dense (num_out, n) interpolation matrix.
  """
  j0, j1, a = _taps(x.shape[axis], num_out)
  a = jnp.asarray(a, x.dtype).reshape([-1 if d == axis else 1 for d in range(x.ndim)])
  return (1 - a) * jnp.take(x, j0, axis) + a * jnp.take(x, j1, axis)


def _resize_plane(plane, height, width):
  """(B, h, w) -> (B, H, W) bilinear upsampling."""
  return _resize_axis(_resize_axis(plane, 2, width), 1, height)


def volume(costs, max_disp, height, width):
  """(B, n, h, w) costs -> (B, H, W) disparity through the full (B, D + 1, H, W) volume."""
  b = costs.shape[0]
  # jax.image.resize contracts with dense interpolation matrices: on CPU that beats
  # gathering neighbours (`_resize_axis`) for a whole volume (0.74 vs 1.8 CPU s, 256x512).
  up = jax.image.resize(costs, (b, max_disp + 1, height, width), "trilinear")
  prob = jax.nn.softmax(-up, axis=1)
  return jnp.sum(prob * jnp.arange(max_disp + 1, dtype=costs.dtype)[None, :, None, None], 1)


def _interval_taps(n, num_out):
  """Output planes grouped by the low-resolution interval [j, j + 1] they blend.

  Returns (ks, ws, valid), each (n - 1, m): the output indices between planes j and
  j + 1, their weight on plane j + 1, and which of the m slots are used. Outputs that
  sit on the last plane (weight 0 on a clamped j + 1 = n - 1) are put in the last
  interval with weight 1, the same value.
  """
  j0, _, a = _taps(n, num_out)
  last = j0 == n - 1
  j0, a = np.where(last, n - 2, j0), np.where(last, 1.0, a)
  m = max(int(np.sum(j0 == j)) for j in range(n - 1))
  ks = np.zeros((n - 1, m), np.int32)
  ws = np.zeros((n - 1, m), np.float32)
  valid = np.zeros((n - 1, m), bool)
  for j in range(n - 1):
    idx = np.flatnonzero(j0 == j)
    ks[j, :len(idx)], ws[j, :len(idx)], valid[j, :len(idx)] = idx, a[idx], True
  return ks, ws, valid


def streaming(costs, max_disp, height, width):
  """(B, n, h, w) costs -> (B, H, W) disparity, equal to `volume`, in O(H * W) memory.

  A scan over the n - 1 low-resolution intervals resizes each low-resolution plane
  once (carrying the previous one) and folds the few output planes between two
  neighbouring planes into the online softmax.
  """
  b, n = costs.shape[:2]
  if n < 2:
    return volume(costs, max_disp, height, width)
  ks, ws, valid = _interval_taps(n, max_disp + 1)
  planes = jnp.moveaxis(costs, 1, 0)

  def body(carry, tap):
    run_max, run_sum, run_dot, low = carry
    hi_plane, k, w, ok = tap
    high = _resize_plane(hi_plane, height, width)
    for slot in range(ks.shape[1]):
      # Unused slots change nothing; the inner where keeps their exp (and its gradient) finite.
      plane = jnp.where(ok[slot], -((1 - w[slot]) * low + w[slot] * high), run_max)
      new_max = jnp.maximum(run_max, plane)
      scale = jnp.exp(run_max - new_max)
      e = jnp.where(ok[slot], jnp.exp(plane - new_max), 0)
      run_max, run_sum, run_dot = new_max, run_sum * scale + e, run_dot * scale + k[slot] * e
    return (run_max, run_sum, run_dot, high), None

  # A finite start keeps the gradient of exp(run_max - new_max) free of inf * 0.
  init = (jnp.full((b, height, width), -1e30, costs.dtype),
          jnp.zeros((b, height, width), costs.dtype), jnp.zeros((b, height, width), costs.dtype),
          _resize_plane(planes[0], height, width))
  taps = (planes[1:], jnp.asarray(ks, costs.dtype), jnp.asarray(ws), jnp.asarray(valid))
  # Rematerialising each interval keeps the backward pass at the four carried planes
  # per interval instead of every intermediate of its unrolled slots.
  (_, run_sum, run_dot, _), _ = jax.lax.scan(jax.checkpoint(body), init, taps)
  return run_dot / run_sum


def regress(costs, max_disp, height, width, mode):
  """Dispatches to `volume` or `streaming`; see the module docstring."""
  return {"volume": volume, "streaming": streaming}[mode](costs, max_disp, height, width)
