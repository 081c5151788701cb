"""Disparity regression: upsample the per-disparity cost maps, soft-argmin over disparity.

"volume": the release's form. Stack the (B, D/4 + 1, h, w) costs, trilinearly upsample to
(B, D + 1, H, W) (align_corners=False semantics), p = softmax(-cost), d = sum_k k p_k.

"streaming": the same result with O(H * W) memory. Trilinear resizing is separable, so
full-resolution plane k is (1 - a_k) S(c[j_k]) + a_k S(c[j_k + 1]), S the spatial
bilinear resize of a low-resolution plane; an online softmax over k (running max,
running sum of exp, running sum of k * exp) never holds more than a few planes.
"""

import jax
import jax.numpy as jnp
import numpy as np

MODES = ("volume", "streaming")


def volume(costs, max_disp, height, width):
  """(B, n, h, w) costs -> (B, H, W) disparity through the full (B, D + 1, H, W) volume."""
  b = costs.shape[0]
  up = jax.image.resize(costs, (b, max_disp + 1, height, width), "trilinear")
  prob = jax.nn.softmax(-up, axis=1)
  return jnp.sum(prob * jnp.arange(max_disp + 1, dtype=costs.dtype)[None, :, None, None], 1)


def _disparity_taps(n, num_out):
  """Low-resolution planes and weights of each output plane (half-pixel linear mapping)."""
  src = (np.arange(num_out) + 0.5) * n / num_out - 0.5
  src = np.clip(src, 0, n - 1)
  j0 = np.minimum(np.floor(src).astype(np.int32), n - 1)
  j1 = np.minimum(j0 + 1, n - 1)
  return j0, j1, (src - j0).astype(np.float32)


def streaming(costs, max_disp, height, width):
  """(B, n, h, w) costs -> (B, H, W) disparity, equal to `volume`, in O(H * W) memory."""
  b, n = costs.shape[:2]
  j0, j1, a = _disparity_taps(n, max_disp + 1)
  resize = lambda plane: jax.image.resize(plane, (b, height, width), "bilinear")

  def body(carry, tap):
    run_max, run_sum, run_dot = carry
    k, lo, hi, w = tap
    plane = -((1 - w) * resize(costs[:, lo]) + w * resize(costs[:, hi]))
    new_max = jnp.maximum(run_max, plane)
    scale = jnp.exp(run_max - new_max)
    e = jnp.exp(plane - new_max)
    return (new_max, run_sum * scale + e, run_dot * scale + k * e), None

  # A finite start keeps the gradient of exp(run_max - new_max) free of inf * 0.
  init = (jnp.full((b, height, width), -1e30, costs.dtype),
          jnp.zeros((b, height, width), costs.dtype), jnp.zeros((b, height, width), costs.dtype))
  taps = (jnp.arange(max_disp + 1, dtype=costs.dtype), jnp.asarray(j0), jnp.asarray(j1),
          jnp.asarray(a))
  (_, run_sum, run_dot), _ = jax.lax.scan(body, init, taps)
  return run_dot / run_sum


def regress(costs, max_disp, height, width, mode):
  """Dispatches to `volume` or `streaming`; see the module docstring."""
  return {"volume": volume, "streaming": streaming}[mode](costs, max_disp, height, width)
