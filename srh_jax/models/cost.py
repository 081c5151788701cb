"""Cost maps: one (B, H/4, W/4, 64) slice of the concatenation cost volume per disparity.

C(i) = concat[F_L, F_R shifted right by i]; columns x < i are zero in all 64 channels
(the release's volume construction). Built inside each recurrent step from the two
feature maps and i, so the 4D volume never exists for the recurrent aggregators.
"""

import jax
import jax.numpy as jnp


def pad_right_features(f_right, num_steps):
  """Zero-pads (B, h, w, C) right features on the left for shifting by 0 .. num_steps - 1.

  By min(num_steps, w) columns: a shift of w or more leaves nothing, and `cost_map`
  then slices the w zero columns at the start.
  """
  pad = min(num_steps, f_right.shape[2])
  return jnp.pad(f_right, ((0, 0), (0, 0), (pad, 0), (0, 0)))


def cost_map(f_left, f_right_padded, i):
  """The cost map of disparity index i (a traced int32 is fine).

  Args:
    f_left: (B, h, w, C) left features.
    f_right_padded: (B, h, w + P, C) right features from `pad_right_features`.
    i: disparity index at 1/4 scale.

  Returns:
    (B, h, w, 2C): concat[F_L(x), F_R(x - i)] where x >= i, zero elsewhere.
  """
  b, h, w, c = f_left.shape
  pad = f_right_padded.shape[2] - w
  # Clipped at 0 explicitly: dynamic_slice would count a negative start from the end.
  start = jnp.maximum(pad - i, 0)
  shifted = jax.lax.dynamic_slice(f_right_padded, (0, 0, start, 0), (b, h, w, c))
  keep = (jnp.arange(w) >= i)[None, None, :, None]
  return jnp.concatenate([jnp.where(keep, f_left, 0), shifted], axis=-1)


def cost_volume(f_left, f_right, num_steps):
  """The materialised (B, num_steps, h, w, 2C) volume, for the 3D-CNN baseline only."""
  padded = pad_right_features(f_right, num_steps)
  return jax.vmap(lambda i: cost_map(f_left, padded, i), out_axes=1)(jnp.arange(num_steps))
