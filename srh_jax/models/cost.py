"""Cost maps: one (B, H/4, W/4, 64) slice of the concatenation cost volume per disparity.

C(i) = concat[F_L, F_R shifted right by i]; columns x < i are zero in all 64 channels
(the release's volume construction). Built inside each recurrent step from the two
feature maps and i, so the 4D volume never exists for the recurrent aggregators.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from srh_jax.ops import conv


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


class ConvParts(NamedTuple):
  """What `conv_parts` precomputes; each (B, h, w, Cout) unless noted.

  With u_dx the 3x1 convolution of F_L by the kernel's column dx of the left half (zero
  outside 0 <= x < w): `left` the full 3x3 convolution of F_L, `left_at` u_0[x] + u_1[x + 1]
  and `left_before` u_1[x + 1]; `right` (B, h, w + P, Cout) the 3x3 convolution of the
  padded F_R by the right half; `right_last_tap` (B, h, w + 1, Cout) the 3x1 convolution of
  F_R by the right half's column +1, with a zero column appended.
  """
  left: jax.Array
  left_at: jax.Array
  left_before: jax.Array
  right: jax.Array
  right_last_tap: jax.Array


def conv_parts(f_left, f_right_padded, kernel):
  """The disparity-independent parts of the 3x3 (padding 1) convolution of every cost map.

  The cost map's two halves enter the convolution separately: the left half is F_L
  masked to x >= i, whose convolution equals that of F_L except at columns i - 1 and i;
  the right half is F_R shifted by i, whose convolution is the shifted convolution of
  the padded F_R except at the last column (where the shifted map's padding is a column
  of F_R). `conv_at` puts them together for each i.

  Args:
    f_left: (B, h, w, C) left features.
    f_right_padded: (B, h, w + P, C) right features from `pad_right_features`.
    kernel: (3, 3, 2C, Cout), the first input half meeting F_L.

  Returns:
    The `ConvParts`.
  """
  c = f_left.shape[-1]
  pad = f_right_padded.shape[2] - f_left.shape[2]
  left_kernel, right_kernel = kernel[:, :, :c], kernel[:, :, c:]
  # The three column taps of the left half as one 3x1 convolution: (B, h, w, 3, Cout).
  taps = _conv3x1(f_left, _columns_as_outputs(left_kernel))
  taps = taps.reshape(taps.shape[:3] + (3, -1))
  shift_left = lambda a: jnp.pad(a[:, :, 1:], ((0, 0), (0, 0), (0, 1), (0, 0)))
  left_before = shift_left(taps[..., 2, :])
  left_at = taps[..., 1, :] + left_before
  left = left_at + jnp.pad(taps[:, :, :-1, 0], ((0, 0), (0, 0), (1, 0), (0, 0)))
  right = conv.conv(f_right_padded, right_kernel, 1, 1, 1)
  right_last_tap = _conv3x1(f_right_padded[:, :, pad:], right_kernel[:, 2:])
  right_last_tap = jnp.pad(right_last_tap, ((0, 0), (0, 0), (0, 1), (0, 0)))
  return ConvParts(left, left_at, left_before, right, right_last_tap)


def _conv3x1(x, kernel):
  """(B, h, w, Cin) by a (3, 1, Cin, Cout) kernel, padded by 1 row: (B, h, w, Cout)."""
  return conv.conv(x, kernel, 1, 1, 1)[:, :, 1:-1]


def _columns_as_outputs(kernel):
  """(3, 3, Cin, Cout) -> (3, 1, Cin, 3 Cout): the column taps side by side as outputs."""
  k, _, cin, cout = kernel.shape
  return jnp.moveaxis(kernel, 1, 2).reshape(k, 1, cin, 3 * cout)


def conv_at(parts, i):
  """The 3x3 (padding 1) convolution of cost map i, (B, h, w, Cout), from `conv_parts`.

  Equals `conv.conv(cost_map(f_left, f_right_padded, i), kernel)` up to float rounding.
  """
  w = parts.left.shape[2]
  pad = parts.right.shape[2] - w
  x = jnp.arange(w)[None, None, :, None]
  left = jnp.where(x > i, parts.left, jnp.where(x == i, parts.left_at, jnp.where(
      x == i - 1, parts.left_before, 0)))
  # Shifts past the padding slice the same zero columns as a shift by the padding.
  shift = jnp.minimum(i, pad)
  b, h, _, cout = parts.left.shape
  right = jax.lax.dynamic_slice(parts.right, (0, 0, pad - shift, 0), (b, h, w, cout))
  # The last column's tap +1 reads F_R(w - shift) in `right`, but the padding in the cost map.
  last = jax.lax.dynamic_slice(parts.right_last_tap, (0, 0, w - shift, 0), (b, h, 1, cout))
  return left + right - jnp.where(x == w - 1, last, 0)
