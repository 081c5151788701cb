"""Shared feature extractor (PSMNet's): residual tower plus spatial pyramid pooling.

(B, H, W, 3) standardised image -> (B, H/4, W/4, 32) features, H and W >= 256 so that
the 64-wide pooling window fits at 1/4 scale.

Every BatchNorm takes one of three kinds of statistics (`STATISTICS`), the `statistics`
argument of each call:
- "batch": training; the batch's own statistics, and the running averages updated;
- "running": evaluation as in the release; the running averages;
- "per_image": evaluation with each image's own statistics, nothing updated. What training at
  batch 1 computes: there a statistic is one image's, so a network trained so learns with
  per-image normalisation, which no fixed statistic reproduces. At the coarsest pyramid
  branch (a 64-wide pool of a 1/4-scale map: 1x1 at 256x256) one image's variance is zero,
  so training sees that branch as its bias alone, while running statistics pass its values.
"""

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from srh_jax.models import layers


def block_mean(x, size):
  """Mean over non-overlapping size x size blocks: PyTorch's AvgPool2d(size, size).

  Rows and columns past the last whole block are dropped, as there. A reshape and a mean,
  whose gradient is a broadcast: on XLA's CPU backend the gradients of the four equivalent
  `reduce_window` pools are a large share of a training step.
  (B, h, w, C) -> (B, h // size, w // size, C).
  """
  b, h, w, c = x.shape
  x = x[:, :h // size * size, :w // size * size]
  return x.reshape(b, h // size, size, w // size, size, c).mean((2, 4))


STATISTICS = ("batch", "running", "per_image")
_EPSILON = 1e-5


def _per_image_norm(x, scale, bias):
  """BatchNorm of each image over its own (H, W), as flax computes batch statistics
  (float32 mean and mean of squares); (B, H, W, C) -> (B, H, W, C)."""
  x32 = x.astype(jnp.float32)
  mean = x32.mean((1, 2), keepdims=True)
  var = jnp.maximum(jnp.square(x32).mean((1, 2), keepdims=True) - jnp.square(mean), 0)
  return ((x32 - mean) * (scale * jax.lax.rsqrt(var + _EPSILON)) + bias).astype(x.dtype)


class ConvBN(nn.Module):
  """Convolution without bias -> BatchNorm (eps 1e-5, PyTorch momentum 0.1), optional ReLU."""
  features: int
  kernel: int = 3
  strides: int = 1
  padding: int = 1
  dilation: int = 1
  relu: bool = True
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, statistics):
    # PSMNet's convbn pads by the dilation when it is above one.
    padding = self.dilation if self.dilation > 1 else self.padding
    x = layers.Conv(self.features, (self.kernel, self.kernel), self.strides, padding,
                    self.dilation, dtype=self.dtype, name="conv")(x)
    bn = nn.BatchNorm(use_running_average=statistics != "batch", momentum=0.9,
                      epsilon=_EPSILON, dtype=self.dtype, name="bn")
    if statistics == "per_image" and not self.is_initializing():
      params = self.variables["params"]["bn"]
      x = _per_image_norm(x, params["scale"], params["bias"])
    else:
      x = bn(x)
    return nn.relu(x) if self.relu else x


class BasicBlock(nn.Module):
  """conv3x3-BN-ReLU, conv3x3-BN, plus the (optionally 1x1 conv-BN) shortcut; no final ReLU."""
  features: int
  strides: int = 1
  dilation: int = 1
  downsample: bool = False
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, statistics):
    y = ConvBN(self.features, 3, self.strides, 1, self.dilation, dtype=self.dtype,
               name="conv1")(x, statistics)
    y = ConvBN(self.features, 3, 1, 1, self.dilation, relu=False, dtype=self.dtype,
               name="conv2")(y, statistics)
    if self.downsample:
      x = ConvBN(self.features, 1, self.strides, 0, relu=False, dtype=self.dtype,
                 name="downsample")(x, statistics)
    return y + x


class FeatureExtractor(nn.Module):
  """PSMNet feature extractor: (B, H, W, 3) -> (B, H/4, W/4, 32).

  remat: rematerialise each first convolution and residual block in the backward pass, so
    that only their inputs are kept from the forward (one more forward of the features).
  """
  dtype: Any = jnp.float32
  remat: bool = False

  def _wrap(self, module):
    return nn.remat(module, static_argnums=(2,)) if self.remat else module

  def _layer(self, x, statistics, name, blocks, features, strides=1, dilation=1):
    downsample = strides != 1 or x.shape[-1] != features
    block = self._wrap(BasicBlock)
    for b in range(blocks):
      x = block(features, strides if b == 0 else 1, dilation, downsample and b == 0,
                dtype=self.dtype, name=f"{name}_{b}")(x, statistics)
    return x

  @nn.compact
  def __call__(self, image, statistics="running"):
    """(B, H, W, 3) -> (B, H/4, W/4, 32); statistics: one of `STATISTICS`."""
    if statistics not in STATISTICS:
      raise ValueError(f"FeatureExtractor: statistics must be one of {STATISTICS}, got "
                       f"{statistics!r}")
    x = image
    conv_bn = self._wrap(ConvBN)
    for j, strides in enumerate((2, 1, 1)):
      x = conv_bn(32, 3, strides, dtype=self.dtype, name=f"firstconv_{j}")(x, statistics)
    x = self._layer(x, statistics, "layer1", 3, 32)
    raw = self._layer(x, statistics, "layer2", 16, 64, strides=2)
    x = self._layer(raw, statistics, "layer3", 3, 128)
    skip = self._layer(x, statistics, "layer4", 3, 128, dilation=2)

    b, h, w, _ = skip.shape
    branches = []
    # Concatenation order of the release: pool 8, 16, 32, 64 (branch4 .. branch1).
    for j, size in ((4, 8), (3, 16), (2, 32), (1, 64)):
      y = block_mean(skip, size)
      y = ConvBN(32, 1, padding=0, dtype=self.dtype, name=f"branch{j}")(y, statistics)
      branches.append(jax.image.resize(y, (b, h, w, 32), "bilinear").astype(y.dtype))
    x = jnp.concatenate([raw, skip] + branches, axis=-1)
    x = ConvBN(128, 3, dtype=self.dtype, name="lastconv")(x, statistics)
    return layers.Conv(32, (1, 1), padding=0, dtype=self.dtype, name="lastconv_1")(x)
