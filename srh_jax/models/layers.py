"""Convolution building blocks shared by the feature extractor and the aggregators.

Flax modules only: they hold the kernels and call the operator of `srh_jax.ops.conv`.

Initialisation follows the release: convolutions use Kaiming-normal (fan_out, ReLU
gain), convolution biases uniform(+-1/sqrt(fan_in)), transposed convolutions
Kaiming-uniform with a = sqrt(5) (PyTorch's default), norm scales 1 and offsets 0.
"""

import math
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from srh_jax.ops import conv as conv_ops

conv_kernel_init = nn.initializers.variance_scaling(2.0, "fan_out", "normal")


def _fan_in_bias_init(fan_in):
  bound = 1.0 / math.sqrt(fan_in)

  def init(key, shape, dtype=jnp.float32):
    return jax.random.uniform(key, shape, dtype, -bound, bound)

  return init


class Conv(nn.Module):
  """N-d convolution with PyTorch's (kernel, stride, padding, dilation) semantics.

  (B, *spatial, Cin) -> (B, *spatial', features); the kernel is stored (*k, Cin, Cout).
  """
  features: int
  kernel_size: Sequence[int] = (3, 3)
  strides: int = 1
  padding: int = 1
  dilation: int = 1
  use_bias: bool = False
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, skipped_inputs=0, add=None):
    """x: (B, *spatial, Cin), or a pair (x0, x1) standing for their concatenation along
    channels, convolved as the sum of the two parts' convolutions (a ConvGRU's input and
    state, see `convgru.ConvGRU`). skipped_inputs: leading input channels of the kernel
    that x lacks, whose share of the convolution is computed elsewhere and given as `add`
    (B, *spatial', features), which is added to the output."""
    ks = tuple(self.kernel_size)
    parts = x if type(x) is tuple else (x,)  # pylint: disable=unidiomatic-typecheck
    cin = skipped_inputs + sum(part.shape[-1] for part in parts)
    kernel = self.param("kernel", conv_kernel_init, ks + (cin, self.features))
    y, start = add, skipped_inputs
    for part in parts:
      rows = kernel[..., start:start + part.shape[-1], :]
      y = conv_ops.conv(part.astype(self.dtype), rows.astype(self.dtype), self.strides,
                        self.padding, self.dilation, add=y)
      start += part.shape[-1]
    if self.use_bias:
      bias = self.param("bias", _fan_in_bias_init(cin * math.prod(ks)), (self.features,))
      y = y + bias.astype(self.dtype)
    return y


class ConvTranspose(nn.Module):
  """PyTorch-equivalent transposed convolution without bias (kernel stored (*k, Cin, Cout))."""
  features: int
  kernel_size: Sequence[int] = (4, 4)
  strides: int = 2
  padding: int = 1
  output_padding: int = 0
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    ks = tuple(self.kernel_size)
    # PyTorch's kaiming_uniform(a=sqrt(5)) on a (Cin, Cout, *k) weight: fan_in = Cout * prod(k),
    # bound = 1 / sqrt(fan_in).
    bound = 1.0 / math.sqrt(self.features * math.prod(ks))
    kernel = self.param(
        "kernel",
        lambda key, shape: jax.random.uniform(key, shape, jnp.float32, -bound, bound),
        ks + (x.shape[-1], self.features))
    return conv_ops.conv_transpose(x.astype(self.dtype), kernel, self.strides, self.padding,
                          self.output_padding)


class GroupNorm(nn.Module):
  """GroupNorm over channels-last maps, the same function and parameters as nn.GroupNorm.

  Statistics are reduced over the spatial axes per channel first and then per group of
  consecutive channels, which XLA's CPU backend runs faster than flax's
  reduction over a (B, *spatial, groups, C / groups) view (the GroupNorms are a large
  share of the small 1/8 and 1/16 scale maps of the aggregation).
  (B, *spatial, C) -> (B, *spatial, C); variance as the mean squared deviation.
  """
  num_groups: int
  epsilon: float = 1e-5
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    c = x.shape[-1]
    scale = self.param("scale", nn.initializers.ones, (c,))
    bias = self.param("bias", nn.initializers.zeros, (c,))
    if c % self.num_groups:
      raise ValueError(f"GroupNorm: {c} channels do not split into {self.num_groups} groups")
    b, size = x.shape[0], c // self.num_groups
    spatial = tuple(range(1, x.ndim - 1))
    count = size * math.prod(x.shape[1:-1])
    xf = x.astype(jnp.float32)
    per_group = lambda v: jnp.sum(jnp.sum(v, spatial).reshape(b, self.num_groups, size), -1)
    per_channel = lambda g: jnp.repeat(g, size, axis=1).reshape((b,) + (1,) * len(spatial) + (c,))
    centred = xf - per_channel(per_group(xf) / count)
    inv = per_channel(jax.lax.rsqrt(per_group(centred * centred) / count + self.epsilon))
    return (centred * (inv * scale) + bias).astype(self.dtype)


def group_norm(channels, groups=None, dtype=jnp.float32, name=None):
  """GroupNorm as the release uses it: Ch/8 groups unless given, epsilon 1e-5."""
  return GroupNorm(num_groups=groups or channels // 8, epsilon=1e-5, dtype=dtype, name=name)


class BasicConv(nn.Module):
  """Convolution (or 4x4 stride-2 transposed convolution) -> GroupNorm -> ReLU, no bias.

  The release's BasicConv for 2D maps in the aggregation.
  """
  features: int
  strides: int = 1
  deconv: bool = False
  groups: int | None = None
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    if self.deconv:
      x = ConvTranspose(self.features, (4, 4), 2, 1, dtype=self.dtype, name="deconv")(x)
    else:
      x = Conv(self.features, (3, 3), self.strides, 1, dtype=self.dtype, name="conv")(x)
    return nn.relu(group_norm(self.features, self.groups, self.dtype, name="gn")(x))


class Conv2x(nn.Module):
  """Down (3x3 s2) or up (4x4 s2 transposed) BasicConv, concat with the skip, 3x3 BasicConv.

  (B, h, w, Cin), skip (B, h', w', features) -> (B, h', w', features).
  """
  features: int
  deconv: bool = False
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, skip):
    x = BasicConv(self.features, 2, self.deconv, dtype=self.dtype, name="conv1")(x)
    if x.shape != skip.shape:
      raise ValueError(f"Conv2x: {x.shape} does not match its skip {skip.shape}")
    x = jnp.concatenate([x, skip], axis=-1)
    return BasicConv(self.features, dtype=self.dtype, name="conv2")(x)
