"""Disparity regression: upsample the per-disparity cost maps, soft-argmin over disparity.

"volume": the release's form. Stack the (B, D/4 + 1, h, w) costs, trilinearly upsample to
(B, D + 1, H, W) (align_corners=False semantics), p = softmax(-cost), d = sum_k k p_k.

"window" (evaluation only): the soft-argmin restricted to |k - k*| <= WINDOW_RADIUS around each
pixel's most probable disparity k* = argmax_k p_k (the first, on ties),
d = sum_window k p_k / sum_window p_k. Where p has two modes (a foreground and a background at
an edge) the release's mean lies between them, wrong by several pixels; the window keeps the
mode that wins (the single-modal weighted average of Chen et al., ICCV 2019, with a fixed
radius). It streams like "streaming" below, in O(H * W) memory.

"streaming": the same result as "volume" with O(H * W) memory. Trilinear resizing is separable, so
full-resolution plane k is (1 - a_k) S(c[j_k]) + a_k S(c[j_k + 1]), S the spatial
bilinear resize of a low-resolution plane; an online softmax over k (running max,
running sum of exp, running sum of k * exp) never holds more than a few planes.

The streaming form resizes each low-resolution plane once, by gathering the two
neighbouring samples and blending them (what the separable linear kernel reduces to
when upsampling). `StreamingFold` takes the planes one at a time, so that evaluation
can fold each cost map into the softmax as the recurrent sweep produces it.

The window streams too: with v_k = -u_k arriving in order k = 0 .. D, the fold keeps the
running argmax k* and max M = v_k* (the softmax's own), the window's sums
S_w = sum exp(v_j - M) and T_w = sum j exp(v_j - M) over the planes j <= k seen so far with
|j - k*| <= r, and the last r full-resolution planes v_{k-r} .. v_{k-1}. A plane k with
v_k > M moves the window: S_w and T_w restart from those r planes and plane k, relative to
v_k (planes before k - r are outside the new window, planes after k are still to come).
Any other plane joins the sums if k <= k* + r. At the end d = T_w / S_w. That is r + 7
(B, H, W) planes of state (r + 10 with confidence), whatever D.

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
  j + 1 in order, their weight on plane j + 1, and which of the m slots are used (the
  first ones). Outputs that sit on the last plane (weight 0 on a clamped j + 1 = n - 1)
  are put in the last interval with weight 1, the same value.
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
  """The online soft-argmin of "streaming", or of "window" with a radius, fed one
  low-resolution plane at a time.

  `update(carry, plane, i)` takes plane i (i = 0 .. n - 1, in order), resizes it once,
  and folds the output planes between planes i - 1 and i into the running max, sum of
  exp and sum of k * exp (with `with_confidence`, also the running mean, the sum of
  exp * squared deviation and the sum of exp * log-probability terms the confidence
  needs; with `radius`, also the window's running argmax, sums and last planes, the
  module docstring's streamed window); `result(carry)` is the disparity, or (disparity,
  `confidence` measures of the whole distribution). `streaming` and `window` scan it over
  a stacked volume; the recurrent sweep feeds it each cost map as it is produced, so the
  (B, n, h, w) stack never exists either. `cotangents` is the gradient of one interval's
  outputs, for `streaming`'s backward pass (the window has none).
  """

  def __init__(self, num_planes, max_disp, height, width, with_confidence=False, radius=None):
    """radius: None for the soft-argmin over the whole distribution ("streaming"), r >= 0
    for the one over |k - k*| <= r ("window")."""
    if num_planes < 2:
      raise ValueError(f"StreamingFold needs at least 2 planes, got {num_planes}")
    self.height, self.width = height, width
    self.with_confidence = with_confidence
    self.radius = radius
    self.ks, self.ws, self.valid = _interval_taps(num_planes, max_disp + 1)

  def init(self, batch, dtype=jnp.float32):
    """The carry before plane 0: (max, sum, dot, moments, window, low plane), (B, H, W)
    arrays; moments is () or, with confidence, (mean of k, sum of exp * (k - mean)^2,
    sum of exp * (v - max)); window is () or, with a radius, (argmax, window sum, window dot,
    the last r values (r, B, H, W), oldest first)."""
    # A finite start: exp(run_max - new_max) of -inf - (-inf) would be NaN while every slot
    # so far was unused. The window's last values start there too: the planes before k = 0
    # weigh exp(-1e30 - v) = 0.
    full = lambda v: jnp.full((batch, self.height, self.width), v, dtype)
    moments = (full(0), full(0), full(0)) if self.with_confidence else ()
    window = () if self.radius is None else (
        full(0), full(0), full(0), jnp.full((self.radius, batch, self.height, self.width),
                                            -1e30, dtype))
    return full(-1e30), full(0), full(0), moments, window, full(0)

  def _interval(self, j, dtype):
    """Interval j's output indices, weights on its high plane and used slots, (m,) each."""
    return (jnp.asarray(self.ks, dtype)[j], jnp.asarray(self.ws, dtype)[j],
            jnp.asarray(self.valid)[j])

  def update(self, carry, plane, i):
    """Folds (B, h, w) plane i; at i = 0 it is only stored as the next interval's low end."""
    run_max, run_sum, run_dot, moments, window, low = carry
    high = _resize_plane(plane, self.height, self.width)
    k, w, ok = self._interval(jnp.maximum(i - 1, 0), plane.dtype)
    ok = ok & (i > 0)
    values = [-((1 - w[slot]) * low + w[slot] * high) for slot in range(self.ks.shape[1])]
    if window:
      # The planes in order: the last r, then this interval's; the r before slot s are
      # recent[s:s + r] (the used slots come first).
      sums, recent = window[:3], list(window[3]) + values
    for slot, value in enumerate(values):
      # Unused slots change nothing; the inner where keeps their exp finite.
      value = jnp.where(ok[slot], value, run_max)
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
      if window:
        sums = self._window_update(sums, value, k[slot], recent[slot:slot + self.radius],
                                   value > run_max, e)
      run_max, run_sum, run_dot = new_max, run_sum * scale + e, run_dot * scale + k[slot] * e
    if window:
      # Sliced once per interval: a ring of planes shifted slot by slot, a grid of r x m
      # selects, took XLA eight times as long to compile.
      window = sums + (jax.lax.dynamic_slice_in_dim(jnp.stack(recent), jnp.sum(ok),
                                                    self.radius),)
    return run_max, run_sum, run_dot, moments, window, high

  def _window_update(self, sums, value, k, before, is_max, e):
    """Folds output plane k into the window's (argmax, sum, dot): value v_k; before, the r
    values before it, oldest first; is_max, whether v_k is above the running max (the first
    maximum is kept on ties, as argmax does); e = exp(v_k - M') with M' the new running
    max, 0 for an unused slot."""
    arg, w_sum, w_dot = sums
    # A new maximum moves the window to the r planes before k and plane k, relative to v_k
    # (the minimum only keeps the exps finite where v_k is no maximum and the where drops
    # them).
    before = [jnp.exp(jnp.minimum(v - value, 0)) for v in before]
    moved_sum = 1 + sum(before)
    moved_dot = k + sum((k - self.radius + j) * p for j, p in enumerate(before))
    # Otherwise plane k joins a window that reaches it; M is unchanged then.
    joined = jnp.where(k <= arg + self.radius, e, 0)
    return (jnp.where(is_max, k, arg), jnp.where(is_max, moved_sum, w_sum + joined),
            jnp.where(is_max, moved_dot, w_dot + k * joined))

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
    _, run_sum, run_dot, moments, window, _ = carry
    disp = run_dot / run_sum if self.radius is None else window[2] / window[1]
    if not self.with_confidence:
      return disp
    _, run_m2, run_ent = moments
    # The running max is the largest v_k, so the peak probability is exp(0) / S.
    return disp, confidence(1 / run_sum, jnp.log(run_sum) - run_ent / run_sum,
                            run_m2 / run_sum)


def make_fold(mode, num_planes, max_disp, height, width, with_confidence=False):
  """The `StreamingFold` of "streaming" (the whole distribution) or "window" (radius
  `WINDOW_RADIUS`, read at the call) for num_planes low-resolution planes."""
  radius = WINDOW_RADIUS if mode == "window" else None
  return StreamingFold(num_planes, max_disp, height, width, with_confidence, radius)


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


def window(costs, max_disp, height, width):
  """(B, n, h, w) costs (n >= 2) -> (B, H, W) disparity: the soft-argmin over
  |k - argmax_k p_k| <= WINDOW_RADIUS (the module docstring's "window"), a scan of its
  `StreamingFold` in O(H * W) memory. For evaluation (its argmax has no gradient)."""
  fold = make_fold("window", costs.shape[1], max_disp, height, width)
  return fold.result(_fold_scan(fold, costs))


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
  if mode == "volume" or (mode == "streaming" and costs.shape[1] < 2):
    return volume_with_confidence(costs, max_disp, height, width)
  fold = make_fold(mode, costs.shape[1], max_disp, height, width, with_confidence=True)
  return fold.result(_fold_scan(fold, costs))
