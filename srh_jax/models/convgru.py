"""Convolutional GRU cell as released: one GroupNorm, applied three times.

  [r~, u~] = split(Conv(concat[x, h]));  r = sigmoid(GN(r~));  u = sigmoid(GN(u~))
  c = tanh(GN(Conv(concat[x, r * h])));  h' = u * h + (1 - u) * c
"""

from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from srh_jax.models import layers


class ConvGRU(nn.Module):
  """(B, h, w, Cx), state (B, h, w, features) -> new state (B, h, w, features)."""
  features: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, state):
    gn = layers.group_norm(self.features, dtype=self.dtype, name="gn")
    gates = layers.Conv(2 * self.features, use_bias=True, dtype=self.dtype,
                        name="ConvGates")(jnp.concatenate([x, state], axis=-1))
    reset_gate, update_gate = jnp.split(gates, 2, axis=-1)
    reset_gate = nn.sigmoid(gn(reset_gate))
    update_gate = nn.sigmoid(gn(update_gate))
    candidate = layers.Conv(self.features, use_bias=True, dtype=self.dtype, name="Conv_ct")(
        jnp.concatenate([x, reset_gate * state], axis=-1))
    candidate = jnp.tanh(gn(candidate))
    return update_gate * state + (1 - update_gate) * candidate
