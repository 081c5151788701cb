"""Convolutional GRU cell as released: one GroupNorm, applied three times.

  [r~, u~] = split(Conv(concat[x, h]));  r = sigmoid(GN(r~));  u = sigmoid(GN(u~))
  c = tanh(GN(Conv(concat[x, r * h])));  h' = u * h + (1 - u) * c
"""

from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from srh_jax.models import layers


class InputConv(NamedTuple):
  """A ConvGRU input given by its convolutions (no bias) with the input rows of the two
  kernels, computed elsewhere: `channels` input channels, `gates` (B, h, w, 2 features),
  `candidate` (B, h, w, features)."""
  channels: int
  gates: jax.Array
  candidate: jax.Array

  @staticmethod
  def kernel(params, channels):
    """A ConvGRU's input rows of both kernels side by side: (3, 3, channels, 3 features)."""
    kernel = jnp.concatenate([params["ConvGates"]["kernel"], params["Conv_ct"]["kernel"]], -1)
    return kernel[:, :, :channels]

  @classmethod
  def split(cls, channels, y):
    """The InputConv of y, x convolved with `kernel`: (B, h, w, 3 features)."""
    features = y.shape[-1] // 3
    return cls(channels, y[..., :2 * features], y[..., 2 * features:])


class ConvGRU(nn.Module):
  """(B, h, w, Cx) or `InputConv`, state (B, h, w, features) -> new state (B, h, w, features).

  Each convolution of a concatenation [x, h] runs as the sum of its two halves' convolutions
  (`layers.Conv` of the pair): the input's can be given precomputed, and under oneDNN the
  state's convolution adds the input's as it writes its output, saving XLA a pass over both
  (measured in docs/performance.md, "Convolution backends").
  """
  features: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, state):
    gn = layers.group_norm(self.features, dtype=self.dtype, name="gn")
    given = isinstance(x, InputConv)
    channels = x.channels if given else x.shape[-1]

    def conv(name, features, h, part):
      layer = layers.Conv(features, use_bias=True, dtype=self.dtype, name=name)
      if given:
        return layer(h, skipped_inputs=channels, add=getattr(x, part))
      return layer((x, h))

    gates = conv("ConvGates", 2 * self.features, state, "gates")
    reset_gate, update_gate = jnp.split(gates, 2, axis=-1)
    reset_gate = nn.sigmoid(gn(reset_gate))
    update_gate = nn.sigmoid(gn(update_gate))
    candidate = jnp.tanh(gn(conv("Conv_ct", self.features, reset_gate * state, "candidate")))
    return update_gate * state + (1 - update_gate) * candidate
