"""Training loss of SRH-Net: weighted smooth L1 over the pixels with usable ground truth.

  total, partials = losses.disparity_loss((d1, d2), gt, valid, max_disp=192, weights=(0.4, 1.2))
"""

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
  if len(predictions) != len(weights):
    raise ValueError(f"loss_weights has {len(weights)} entries but the model has "
                     f"{len(predictions)} heads; give one weight per head")
  mask = loss_mask(gt, valid, max_disp)
  partials = tuple(masked_mean(smooth_l1(p - gt, beta), mask) for p in predictions)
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
