"""SRH-Net: features -> cost maps swept by a recurrent hourglass -> soft-argmin regression.

  model = SRHNet(max_disp=config.max_disp, **config.model)   # the config's model section
  variables = SRHNet().init(key, left, right)
  disparity = SRHNet().apply(variables, left, right)                     # (B, H, W)
  disparity, measures = SRHNet().apply(variables, left, right, confidence=True)
  (d1, d2), updates = SRHNet().apply(variables, left, right, train=True,
                                     mutable=["batch_stats"])
  ((d1, d2), (lp1, lp2)), updates = SRHNet().apply(variables, left, right, train=True,
                                                   log_prob=True, mutable=["batch_stats"])

Inputs are (B, H, W, 3) per-image standardised images with H and W multiples of 16 and
at least 256 (`SIZE_RULE`) (see `srh_jax.predict` for arbitrary uint8 images). The recurrent weights
are shared over disparity, so variables trained at one `max_disp` serve any other.
"""

from typing import Any

import dataclasses

import flax.linen as nn
import jax.numpy as jnp

from srh_jax.models import aggregation
from srh_jax.models import features
from srh_jax.models import regression
from srh_jax.ops import conv

# The aggregators: "srh" (the paper), "stacked_gru" and "cnn3d" (the two ablation baselines),
# each with its step module, its number of disparity heads (training returns one disparity
# per head, the last is the prediction) and the loss weight of each head: the release's
# 0.4 / 1.2 for SRH-Net, PSMNet's 0.5 / 0.7 / 1.0 for the 3-D CNN.
AGGREGATORS = {"srh": aggregation.SRHStep, "stacked_gru": aggregation.StackedGRUStep,
               "cnn3d": aggregation.Hourglass3D}
AGGREGATIONS = tuple(AGGREGATORS)
NUM_HEADS = {"srh": 2, "stacked_gru": 1, "cnn3d": 3}
LOSS_WEIGHTS = {"srh": (0.4, 1.2), "stacked_gru": (1.0,), "cnn3d": (0.5, 0.7, 1.0)}
# The input grid: H and W multiples of SIZE_MULTIPLE and at least MIN_SIZE (the features'
# 64-wide pooling window runs at 1/4 scale).
SIZE_MULTIPLE = 16
MIN_SIZE = 256
SIZE_RULE = f"multiples of {SIZE_MULTIPLE} and at least {MIN_SIZE}"
DTYPES = ("float32", "bfloat16")
BATCH_NORMS = ("running", "per_image")  # evaluation statistics (features.STATISTICS)


def check_max_disp(max_disp, name="max_disp"):
  """Raises ValueError, naming `name` (e.g. "config.max_disp"), unless max_disp is a positive
  multiple of 4: the cost maps are at 1/4 scale."""
  if max_disp <= 0 or max_disp % 4:
    raise ValueError(f"{name} must be a positive multiple of 4 (the cost maps are at 1/4 "
                     f"scale), got {max_disp}; try {max(4, round(max_disp / 4) * 4)}")


def supports_size(height, width):
  """Whether the model runs on (height, width) images: both `SIZE_RULE`."""
  return all(n % SIZE_MULTIPLE == 0 and n >= MIN_SIZE for n in (height, width))


def padded_size(height, width):
  """The smallest size the model runs at that holds (height, width): each rounded up to a
  multiple of SIZE_MULTIPLE, and at least MIN_SIZE."""
  up = lambda n: max(MIN_SIZE, -(-n // SIZE_MULTIPLE) * SIZE_MULTIPLE)
  return up(height), up(width)


def check_inputs(left_shape, right_shape):
  """Raises ValueError unless the model can run on images of these shapes."""
  if tuple(left_shape) != tuple(right_shape):
    raise ValueError(f"left and right images differ in shape: {tuple(left_shape)} vs "
                     f"{tuple(right_shape)}")
  if len(left_shape) != 4 or left_shape[-1] != 3:
    raise ValueError(f"expected images of shape (B, H, W, 3), got {tuple(left_shape)}")
  _, h, w, _ = left_shape
  if not supports_size(h, w):
    raise ValueError(
        f"image size {h}x{w} is not supported: H and W must be {SIZE_RULE} (the 64-wide "
        "pooling window of the features runs at 1/4 scale); pad the images "
        "(srh_jax.predict does) and crop the disparity back")


class SRHNet(nn.Module):
  """Stereo network. Fields:

  max_disp: disparity range D (a multiple of 4); disparities 0 .. D are regressed.
  aggregation: "srh" (the paper), "stacked_gru" or "cnn3d" (the two ablation baselines).
  remat: "none", "step" or "nested" rematerialisation of the recurrent sweep (training
    memory O(D), O(D) with smaller states, or about O(sqrt(D))); no effect on "cnn3d".
  remat_features: rematerialise the feature extractor's blocks in the backward pass
    (training keeps their inputs only; one more forward of the features).
  regression: "volume" (the release), "streaming" (same result, O(H * W) memory) or, for
    evaluation only, "window" (the soft-argmin around each pixel's most probable disparity;
    `regression.window`, streamed like "streaming": O(H * W) memory).
  dtype: compute dtype of the features and the aggregation, "float32" or "bfloat16" (a name
    or the jnp type); regression runs in float32.
  conv_backend: "auto", "xla" or "onednn": where the 2-D convolutions and their gradients
    run (`srh_jax.ops.conv.conv_backend`); "auto" takes oneDNN on a single CPU device where its
    library builds (`srh_jax.ops.onednn`), XLA elsewhere. The same function either way.
  batch_norm: the BatchNorm statistics of evaluation: "running" (the release: the running
    averages) or "per_image" (each image's own, as training at batch 1 computes them: the
    right choice for weights trained at batch 1; `features.STATISTICS`). Training always
    uses the batch's.
  """
  max_disp: int = 192
  aggregation: str = "srh"
  remat: str = "step"
  remat_features: bool = False
  regression: str = "volume"
  dtype: Any = jnp.float32
  conv_backend: str = "auto"
  batch_norm: str = "running"

  def check_fields(self, where="SRHNet"):
    """Raises ValueError naming `where`.field (e.g. "config.model.remat") for a field other
    than max_disp (`check_max_disp`) that the model cannot run with; called by `setup` and by
    the config checks before any tracing."""
    try:
      dtype = jnp.dtype(self.dtype).name
    except TypeError:
      dtype = self.dtype
    for field, value, allowed in (("aggregation", self.aggregation, AGGREGATIONS),
                                  ("remat", self.remat, aggregation.REMAT_MODES),
                                  ("regression", self.regression, regression.MODES),
                                  ("dtype", dtype, DTYPES),
                                  ("conv_backend", self.conv_backend, conv.CONV_BACKENDS),
                                  ("batch_norm", self.batch_norm, BATCH_NORMS)):
      if value not in allowed:
        raise ValueError(f"{where}.{field} must be one of {allowed}, got {value!r}")

  def setup(self):
    self.check_fields()
    check_max_disp(self.max_disp, "SRHNet.max_disp")
    self._dtype = jnp.dtype(self.dtype)
    self.feature = features.FeatureExtractor(dtype=self._dtype, remat=self.remat_features)
    self.aggregator = AGGREGATORS[self.aggregation](self._dtype)

  def __call__(self, left, right, train=False, confidence=False, log_prob=False):
    """Args:
      left, right: (B, H, W, 3) standardised images.
      train: training mode (batch statistics, every head's output).
      confidence: evaluation only: also return the last head's per-pixel confidence
        measures (`regression.CONFIDENCE_MEASURES`, from its disparity distribution; with
        "streaming" or "window" computed inside the sweep, so memory stays flat in D).
      log_prob: training only: also return each head's (B, D + 1, H, W) log-distribution
        over disparities (`regression.log_prob`), for a loss on the distribution. It is the
        full-resolution volume, O(D * H * W) memory whatever `regression` is.

    Returns:
      (B, H, W) float32 disparity from the last head; with train=True a tuple of them,
      one per head: (d1, d2) for "srh", (d,) for "stacked_gru", (d1, d2, d3) for "cnn3d";
      with confidence=True, (disparity, {measure: (B, H, W) in (0, 1]}); with
      log_prob=True, (disparities, log-distributions), a tuple of each.
    """
    if train and confidence:
      raise ValueError("SRHNet: confidence=True is for evaluation; call it with train=False")
    if log_prob and not train:
      raise ValueError("SRHNet: log_prob=True is for training; call it with train=True")
    if train and self.regression == "window":
      raise ValueError("SRHNet: regression='window' is for evaluation (its argmax has no "
                       "gradient); train with 'volume' or 'streaming'")
    with conv.conv_backend(self.conv_backend):
      return self._disparities(left, right, train, confidence, log_prob)

  def _disparities(self, left, right, train, confidence, log_prob):
    check_inputs(left.shape, right.shape)
    b, h, w, _ = left.shape
    if train:
      # As in the release, each view gets its own BatchNorm statistics (and update).
      f_left = self.feature(left.astype(self._dtype), "batch")
      f_right = self.feature(right.astype(self._dtype), "batch")
    else:
      feats = self.feature(jnp.concatenate([left, right], 0).astype(self._dtype),
                           self.batch_norm)
      f_left, f_right = feats[:b], feats[b:]
    num_steps = self.max_disp // 4 + 1
    if self.aggregation == "cnn3d":
      costs = self.aggregator(f_left, f_right, num_steps, train)
    elif self.regression in ("streaming", "window") and not train:
      # Each cost map goes into the soft-argmin as the sweep makes it: memory flat in D.
      fold = regression.make_fold(self.regression, num_steps, self.max_disp, h, w, confidence)
      return aggregation.recurrent_sweep(self, f_left, f_right, num_steps, remat="none",
                                         train=False, fold=fold)
    else:
      costs = aggregation.recurrent_sweep(self, f_left, f_right, num_steps, remat=self.remat,
                                          train=train)
    if confidence:
      return regression.regress_with_confidence(costs[-1], self.max_disp, h, w, self.regression)
    disps = tuple(regression.regress(c, self.max_disp, h, w, self.regression) for c in costs)
    if log_prob:
      return disps, tuple(regression.log_prob(c, self.max_disp, h, w) for c in costs)
    return disps if train else disps[-1]


# SRHNet's fields besides max_disp: what config.model holds, `SRHNet(max_disp=config.max_disp,
# **config.model)`.
OPTION_FIELDS = tuple(f.name for f in dataclasses.fields(SRHNet)
                      if f.name not in ("max_disp", "parent", "name"))
