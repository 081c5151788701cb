"""Disparity regression: upsample the per-disparity cost maps, soft-argmin over disparity.

"volume": the release's form. Stack the (B, D/4 + 1, h, w) costs, trilinearly upsample to
(B, D + 1, H, W) (align_corners=False semantics), p = softmax(-cost), d = sum_k k p_k.

"window" (evaluation only): the soft-argmin restricted to |k - k*| <= WINDOW_RADIUS around each
pixel's most probable disparity k* = argmax_k p_k, d = sum_window k p_k / sum_window p_k, through
the full volume. Where p has two modes (a foreground and a background at an edge) the release's
mean lies between them, wrong by several pixels; the window keeps the mode that wins (the
single-modal weighted average of Chen et al., ICCV 2019, with a fixed radius).

"streaming": the same result as "volume" with O(H * W) memory. Trilinear resizing is separable, so
full-resolution plane k is (1 - a_k) S(c[j_k]) + a_k S(c[j_k + 1]), S the spatial
bilinear resize of a low-resolution plane; an online softmax over k (running max,
running sum of exp, running sum of k * exp) never holds more than a few planes.

The streaming form resizes each low-resolution plane once, by gathering the two
neighbouring samples and blending them (what the separable linear kernel reduces to
when upsampling). `StreamingFold` takes the planes one at a time, so that evaluation
can fold each cost map into the softmax as the recurrent sweep produces it.

Confidence (evaluation only), from the shape of each pixel's distribution p_k, k = 0 .. D,
each in (0, 1], higher = more confident, and independent of D:
  "peak":    max_k p_k. With v_k = -u_k, M = max_k v_k and S = sum_k exp(v_k - M), it is 1 / S.
  "entropy": exp(-H), H = -sum_k p_k log p_k = log S - T / S with T = sum_k exp(v_k - M)(v_k - M)
             (1 / the effective number of candidates).
  "std":     1 / (1 + sigma), sigma^2 = sum_k p_k (k - d)^2 (sigma in pixels).
The fold keeps T and, as weighted Welford updates do, the running mean and
sum_k exp(v_k - M)(k - mean)^2 beside its sums (sum_k k^2 p_k - d^2 would lose sigma to
float32 cancellation at large d), so all three come out of the same sweep in O(H * W)
memory. The probability mass within +-r of the estimate d is not among them: its window
is known only once d is, after the sweep, so it takes a second pass over the planes (or
keeping them).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np

MODES = ("volume", "streaming", "window")
# "window"'s radius in pixels: of +-1, 2, 4 and 8, +-4 gave the lowest bad-2 of the step-4500
# weights on 16 out-of-style procedural validation pairs, and of +-2 and 4 the step-5000 ones'
# (benchmarks/results/test_time.md).
WINDOW_RADIUS = 4
CONFIDENCE_MEASURES = ("peak", "entropy", "std")
# The measure `srh_jax.predict(..., confidence=True)` returns: the one whose sparsification AUC
# was lowest on the out-of-style validation pairs (studies/results/confidence_measures.md).
DEFAULT_CONFIDENCE = "std"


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


def log_prob(costs, max_disp, height, width):
  """(B, n, h, w) costs -> (B, D + 1, H, W) log-softmax of the upsampled negative costs: the
  log of the distribution over disparities 0 .. D that the soft-argmin averages."""
  b = costs.shape[0]
  # jax.image.resize contracts with dense interpolation matrices: on CPU that beats
  # gathering neighbours (`_resize_axis`) for a whole volume (0.74 vs 1.8 CPU s, 256x512).
  up = jax.image.resize(costs, (b, max_disp + 1, height, width), "trilinear")
  return jax.nn.log_softmax(-up, axis=1)


def volume(costs, max_disp, height, width):
  """(B, n, h, w) costs -> (B, H, W) disparity through the full (B, D + 1, H, W) volume."""
  prob = jnp.exp(log_prob(costs, max_disp, height, width))
  return jnp.sum(prob * jnp.arange(max_disp + 1, dtype=costs.dtype)[None, :, None, None], 1)


def window(costs, max_disp, height, width, radius=WINDOW_RADIUS):
  """(B, n, h, w) costs -> (B, H, W) disparity: the soft-argmin over |k - argmax_k p_k| <= radius
  (the module docstring's "window"), through the full (B, D + 1, H, W) volume."""
  prob = jnp.exp(log_prob(costs, max_disp, height, width))
  k = jnp.arange(max_disp + 1, dtype=costs.dtype)[None, :, None, None]
  # The window holds the maximum, so its sum is positive.
  prob = jnp.where(jnp.abs(k - jnp.argmax(prob, 1)[:, None]) <= radius, prob, 0)
  return jnp.sum(prob * k, 1) / jnp.sum(prob, 1)


def confidence(peak, entropy, variance):
  """The measures of `CONFIDENCE_MEASURES` (module docstring) from the distribution's maximum
  probability, entropy (nats) and variance (px^2), each (B, H, W).

  Returns:
    {"peak", "entropy", "std"}: (B, H, W) each, in (0, 1].
  """
  return {"peak": peak, "entropy": jnp.exp(-entropy),
          "std": 1 / (1 + jnp.sqrt(jnp.maximum(variance, 0)))}


def volume_with_confidence(costs, max_disp, height, width):
  """`volume` and its `confidence` measures from the full softmax.

  Returns:
    ((B, H, W) disparity, {measure: (B, H, W)}).
  """
  log_p = log_prob(costs, max_disp, height, width)
  prob = jnp.exp(log_p)
  k = jnp.arange(max_disp + 1, dtype=costs.dtype)[None, :, None, None]
  disp = jnp.sum(prob * k, 1)
  variance = jnp.sum(prob * (k - disp[:, None]) ** 2, 1)
  return disp, confidence(jnp.max(prob, 1), -jnp.sum(prob * log_p, 1), variance)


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


class StreamingFold:
  """The online soft-argmin of "streaming", fed one low-resolution plane at a time.

  `update(carry, plane, i)` takes plane i (i = 0 .. n - 1, in order), resizes it once,
  and folds the output planes between planes i - 1 and i into the running max, sum of
  exp and sum of k * exp (with `with_confidence`, also the running mean, the sum of
  exp * squared deviation and the sum of exp * log-probability terms the confidence
  needs); `result(carry)` is the disparity, or (disparity, `confidence` measures).
  `streaming` scans it over a stacked volume; the recurrent sweep feeds it each cost map
  as it is produced, so the (B, n, h, w) stack never exists either. `cotangents` is the
  gradient of one interval's outputs, for `streaming`'s backward pass.
  """

  def __init__(self, num_planes, max_disp, height, width, with_confidence=False):
    if num_planes < 2:
      raise ValueError(f"StreamingFold needs at least 2 planes, got {num_planes}")
    self.height, self.width = height, width
    self.with_confidence = with_confidence
    self.ks, self.ws, self.valid = _interval_taps(num_planes, max_disp + 1)

  def init(self, batch, dtype=jnp.float32):
    """The carry before plane 0: (max, sum, dot, moments, low plane), (B, H, W) arrays;
    moments is () or, with confidence, (mean of k, sum of exp * (k - mean)^2,
    sum of exp * (v - max))."""
    # A finite start: exp(run_max - new_max) of -inf - (-inf) would be NaN while every slot
    # so far was unused.
    full = lambda v: jnp.full((batch, self.height, self.width), v, dtype)
    moments = (full(0), full(0), full(0)) if self.with_confidence else ()
    return full(-1e30), full(0), full(0), moments, full(0)

  def _interval(self, j, dtype):
    """Interval j's output indices, weights on its high plane and used slots, (m,) each."""
    return (jnp.asarray(self.ks, dtype)[j], jnp.asarray(self.ws, dtype)[j],
            jnp.asarray(self.valid)[j])

  def update(self, carry, plane, i):
    """Folds (B, h, w) plane i; at i = 0 it is only stored as the next interval's low end."""
    run_max, run_sum, run_dot, moments, low = carry
    high = _resize_plane(plane, self.height, self.width)
    k, w, ok = self._interval(jnp.maximum(i - 1, 0), plane.dtype)
    ok = ok & (i > 0)
    for slot in range(self.ks.shape[1]):
      # Unused slots change nothing; the inner where keeps their exp finite.
      value = jnp.where(ok[slot], -((1 - w[slot]) * low + w[slot] * high), run_max)
      new_max = jnp.maximum(run_max, value)
      scale = jnp.exp(run_max - new_max)
      e = jnp.where(ok[slot], jnp.exp(value - new_max), 0)
      if moments:
        mean, run_m2, run_ent = moments
        # Weighted Welford: the new weight e moves the mean by e (k - mean) / S'; rescaling
        # by the new max scales every weight but not the mean. S' is 0 only before the first
        # used slot (then e = 0 too), and at least 1 after it.
        delta = k[slot] - mean
        mean = mean + e * delta / jnp.maximum(run_sum * scale + e, 1e-30)
        # Each earlier term exp(v - M)(v - M) becomes scale * exp(v - M)(v - M + M - M').
        moments = (mean, run_m2 * scale + e * delta * (k[slot] - mean),
                   scale * (run_ent + (run_max - new_max) * run_sum) + e * (value - new_max))
      run_max, run_sum, run_dot = new_max, run_sum * scale + e, run_dot * scale + k[slot] * e
    return run_max, run_sum, run_dot, moments, high

  def cotangents(self, low, high, i, run_max, scale, disp):
    """The gradients on planes i - 1 (low) and i (high, both resized) of the disparity
    through interval i's output planes (i >= 1), given the final running max M, scale =
    g / S (g the disparity's cotangent, S the final sum of exp) and the disparity d.
    All (B, H, W); returns (g_low, g_high), (B, H, W) each."""
    k, w, ok = self._interval(i - 1, low.dtype)
    g_low, g_high = jnp.zeros_like(low), jnp.zeros_like(high)
    for slot in range(self.ks.shape[1]):
      # d disp / d u_k = p_k (d - k); unused slots (ok False) contribute nothing.
      u = (1 - w[slot]) * low + w[slot] * high
      g_u = jnp.where(ok[slot], jnp.exp(-u - run_max) * scale * (disp - k[slot]), 0)
      g_low, g_high = g_low + (1 - w[slot]) * g_u, g_high + w[slot] * g_u
    return g_low, g_high

  def result(self, carry):
    """(B, H, W) disparity; with confidence, (disparity, {measure: (B, H, W)})."""
    _, run_sum, run_dot, moments, _ = carry
    disp = run_dot / run_sum
    if not self.with_confidence:
      return disp
    _, run_m2, run_ent = moments
    # The running max is the largest v_k, so the peak probability is exp(0) / S.
    return disp, confidence(1 / run_sum, jnp.log(run_sum) - run_ent / run_sum,
                            run_m2 / run_sum)


def streaming(costs, max_disp, height, width):
  """(B, n, h, w) costs -> (B, H, W) disparity, equal to `volume`, in O(H * W) memory.

  A scan of `StreamingFold` over the n low-resolution planes. Its gradient (`_streaming_bwd`)
  is a second scan that recomputes each interval's planes from the final softmax maximum and
  sum, so training keeps no per-plane state either. (A custom VJP: reverse mode only, no
  jvp / jacfwd.)
  """
  if costs.shape[1] < 2:
    return volume(costs, max_disp, height, width)
  return _streaming(costs, max_disp, height, width)


@functools.partial(jax.custom_vjp, nondiff_argnums=(1, 2, 3))
def _streaming(costs, max_disp, height, width):
  """`streaming` for n >= 2 planes, with the gradient of `_streaming_bwd`."""
  return _streaming_fwd(costs, max_disp, height, width)[0]


def _streaming_fwd(costs, max_disp, height, width):
  """The fold scanned over the planes: the disparity, and as residuals the costs and the
  final running max, sum of exp and disparity ((B, H, W) each)."""
  fold = StreamingFold(costs.shape[1], max_disp, height, width)
  carry = _fold_scan(fold, costs)
  disp = fold.result(carry)
  return disp, (costs, carry[0], carry[1], disp)


def _fold_scan(fold, costs):
  """`fold`'s final carry after scanning it over the (B, n, h, w) costs' planes."""
  b, n = costs.shape[:2]
  body = lambda carry, tap: (fold.update(carry, *tap), None)
  carry, _ = jax.lax.scan(body, fold.init(b, costs.dtype),
                          (jnp.moveaxis(costs, 1, 0), jnp.arange(n)))
  return carry


def _streaming_bwd(max_disp, height, width, residuals, g):
  """With p_k = exp(-u_k - M) / S the softmax over the full-resolution planes u_k, the
  gradient of d = sum_k k p_k is g p_k (d - k) on u_k. Scanning the intervals again, each
  step resizes plane i, forms the gradients of the two planes its outputs blend, and
  completes plane i - 1's (its outputs in intervals i - 1 and i), which the transposed
  resize takes back to low resolution."""
  costs, run_max, run_sum, disp = residuals
  b, n, h, w = costs.shape
  fold = StreamingFold(n, max_disp, height, width)
  resize = lambda plane: _resize_plane(plane, height, width)
  resize_t = jax.linear_transpose(resize, jax.ShapeDtypeStruct((b, h, w), costs.dtype))
  planes = jnp.moveaxis(costs, 1, 0)
  scale = g / run_sum

  def body(carry, tap):
    low, pending = carry
    plane, i = tap
    high = resize(plane)
    g_low, g_high = fold.cotangents(low, high, i, run_max, scale, disp)
    return (high, g_high), resize_t(pending + g_low)[0]

  zeros = jnp.zeros((b, height, width), costs.dtype)
  (_, pending), g_planes = jax.lax.scan(body, (resize(planes[0]), zeros),
                                        (planes[1:], jnp.arange(1, n)))
  g_planes = jnp.concatenate([g_planes, resize_t(pending)[0][None]], 0)
  return (jnp.moveaxis(g_planes, 0, 1),)


_streaming.defvjp(_streaming_fwd, _streaming_bwd)


def regress(costs, max_disp, height, width, mode):
  """Dispatches to `volume`, `streaming` or `window`; see the module docstring."""
  return {"volume": volume, "streaming": streaming, "window": window}[mode](
      costs, max_disp, height, width)


def regress_with_confidence(costs, max_disp, height, width, mode):
  """`regress` and the `confidence` measures, for evaluation (no custom gradient: a gradient
  through the "streaming" form here would keep every plane's carry).

  Args:
    costs: (B, n, h, w) cost stack.
    max_disp, height, width: the output range and size.
    mode: "volume", "streaming" or "window" (its disparity; the measures describe the whole
      distribution, as for the others).

  Returns:
    ((B, H, W) disparity, {measure: (B, H, W)}).
  """
  if mode == "window":
    return (window(costs, max_disp, height, width),
            volume_with_confidence(costs, max_disp, height, width)[1])
  if mode == "volume" or costs.shape[1] < 2:
    return volume_with_confidence(costs, max_disp, height, width)
  fold = StreamingFold(costs.shape[1], max_disp, height, width, with_confidence=True)
  return fold.result(_fold_scan(fold, costs))
