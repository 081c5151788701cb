"""Training losses of SRH-Net over the pixels with usable ground truth: the release's weighted
smooth L1 on the regressed disparities, and an optional loss on each pixel's distribution over
disparities (the KL divergence from a Laplacian centred on the ground truth, as AcfNet's
unimodal cost-volume supervision; it penalises mass on wrong modes that the soft-argmin's
average can hide).

  total, partials = losses.disparity_loss((d1, d2), gt, valid, max_disp=192, weights=(0.4, 1.2))
  total, partials = losses.distribution_loss((lp1, lp2), gt, valid, max_disp=192,
                                             weights=(0.4, 1.2), scale=1.0)
"""

import jax
import jax.numpy as jnp


def smooth_l1(x, beta=1.0):
  """Elementwise smooth L1 (Huber / beta): 0.5 x^2 / beta where |x| < beta, |x| - 0.5 beta else.

  Args:
    x: array of residuals.
    beta: the transition point (PyTorch's `F.smooth_l1_loss` beta; 1 in the release).

  Returns:
    float32 array of the shape of `x`.
  """
  x = jnp.abs(jnp.asarray(x, jnp.float32))
  return jnp.where(x < beta, 0.5 * x * x / beta, x - 0.5 * beta)


def loss_mask(gt, valid, max_disp):
  """Pixels the loss covers: valid ground truth with 0 < gt < max_disp (as the release trains).

  Args:
    gt: (B, H, W) ground-truth disparity.
    valid: (B, H, W) bool, True where ground truth exists.
    max_disp: the model's disparity range D.

  Returns:
    (B, H, W) bool.
  """
  return valid & (gt > 0) & (gt < max_disp)


def masked_mean(values, mask):
  """Mean of `values` over `mask`; 0 where the mask is empty (a batch without ground truth).

  Args:
    values: (B, H, W) float array.
    mask: (B, H, W) bool.

  Returns:
    float32 scalar.
  """
  mask = mask.astype(jnp.float32)
  return jnp.sum(values * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def _check_weights(outputs, weights):
  """Raises ValueError unless there is one loss weight per head's output."""
  if len(outputs) != len(weights):
    raise ValueError(f"loss_weights has {len(weights)} entries but the model has "
                     f"{len(outputs)} heads; give one weight per head")


def disparity_loss(predictions, gt, valid, *, max_disp, weights, beta=1.0):
  """Weighted sum over heads of the masked-mean smooth L1 loss.

  Args:
    predictions: tuple of (B, H, W) disparities, one per head of the model.
    gt: (B, H, W) ground-truth disparity.
    valid: (B, H, W) bool.
    max_disp: the model's disparity range D (the mask keeps 0 < gt < D).
    weights: one weight per head, e.g. (0.4, 1.2) for "srh".
    beta: smooth L1 transition point.

  Returns:
    (total loss, tuple of the per-head unweighted losses), float32 scalars.
  """
  _check_weights(predictions, weights)
  mask = loss_mask(gt, valid, max_disp)
  partials = tuple(masked_mean(smooth_l1(p - gt, beta), mask) for p in predictions)
  total = sum(w * l for w, l in zip(weights, partials))
  return total, partials


def unimodal_target(gt, max_disp, scale):
  """Log of the Laplacian target over disparities k = 0 .. D: q_k proportional to
  exp(-|k - gt| / scale), normalised over k.

  Args:
    gt: (B, H, W) ground-truth disparity (finite).
    max_disp: the disparity range D.
    scale: the Laplacian's scale b in pixels of disparity.

  Returns:
    (B, D + 1, H, W) float32 log q.
  """
  k = jnp.arange(max_disp + 1, dtype=jnp.float32)[None, :, None, None]
  return jax.nn.log_softmax(-jnp.abs(k - jnp.asarray(gt, jnp.float32)[:, None]) / scale, axis=1)


def distribution_loss(log_probs, gt, valid, *, max_disp, weights, scale=1.0):
  """Weighted sum over heads of the masked-mean KL(q || p), q the `unimodal_target` and p a
  head's distribution over disparities (0 where p equals q).

  Args:
    log_probs: tuple of (B, D + 1, H, W) log-distributions, one per head
      (`SRHNet(..., train=True, log_prob=True)`).
    gt: (B, H, W) ground-truth disparity.
    valid: (B, H, W) bool.
    max_disp: the model's disparity range D.
    weights: one weight per head.
    scale: the target's scale in pixels.

  Returns:
    (total loss, tuple of the per-head unweighted losses), float32 scalars.
  """
  _check_weights(log_probs, weights)
  mask = loss_mask(gt, valid, max_disp)
  log_q = unimodal_target(jnp.where(mask, gt, 0), max_disp, scale)
  q = jnp.exp(log_q)
  partials = tuple(masked_mean(jnp.sum(q * (log_q - lp), 1), mask) for lp in log_probs)
  total = sum(w * l for w, l in zip(weights, partials))
  return total, partials


def end_point_error(prediction, gt, valid, max_disp):
  """Mean absolute disparity error over the loss mask.

  Args:
    prediction, gt: (B, H, W) disparities.
    valid: (B, H, W) bool.
    max_disp: disparity range D.

  Returns:
    float32 scalar.
  """
  return masked_mean(jnp.abs(prediction - gt), loss_mask(gt, valid, max_disp))
