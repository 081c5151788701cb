"""Cost aggregation: the recurrent hourglass step, the two ablation aggregators, the sweep.

The recurrent aggregators ("srh", "stacked_gru") are steps over disparity: each takes
its hidden states and one cost map C(i) and returns new states plus 1-channel cost
maps. `recurrent_sweep` runs them as one `scan` over disparity whose carry holds the
states, with per-step or nested (chunked) rematerialisation for training; the SRH step
runs as a wavefront, its second hourglass at disparity i beside its first at i + 1. The
3D-CNN baseline ("cnn3d", PSMNet's stacked hourglass) filters the materialised volume
instead.
"""

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from srh_jax.models import convgru
from srh_jax.models import cost
from srh_jax.models import layers

REMAT_MODES = ("none", "step", "nested")


class Head(nn.Module):
  """BasicConv 3x3 32->8 with GroupNorm(1 group), then 3x3 conv 8->1 with bias.

  (B, h, w, 32) -> (B, h, w) cost map.
  """
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    x = layers.BasicConv(8, groups=1, dtype=self.dtype, name="basic")(x)
    return layers.Conv(1, use_bias=True, dtype=self.dtype, name="conv")(x)[..., 0]


class SRHStep(nn.Module):
  """One disparity of the stacked recurrent hourglass (the release's `gru_f` forward, one step).

  State: (h1a, h2a) (B, h, w, 32); (h3a, h1b) (B, h/2, w/2, 48); (h4a, h2b) (B, h/4, w/4, 64).
  The cost map is a (B, h, w, 64) array or its `convgru.InputConv` (see `cost_inputs`).

  The step is two stages. `hourglass1` (the pre-processing GRUs and hourglass 1) updates
  h1a, h2a, h3a and h4a from the cost map; `hourglass2` updates h1b and h2b from their old
  values and hourglass 1's outputs of the same disparity, the link (rem1, rem0, h4a). So
  hourglass 1 at disparity i + 1 and hourglass 2 at i are independent: `recurrent_sweep`
  runs them side by side. `__call__` is the whole step, one stage after the other.
  """
  FIRST_GRU = "gru1a"  # the ConvGRU that reads the cost map
  dtype: Any = jnp.float32

  @staticmethod
  def initial_state(f_left):
    b, h, w, _ = f_left.shape
    z = lambda s, c: jnp.zeros((b, h // s, w // s, c), f_left.dtype)
    return (z(1, 32), z(1, 32), z(2, 48), z(2, 48), z(4, 64), z(4, 64))

  def setup(self):
    # The release's layers under its names (the checkpoints' parameter tree), in its order.
    d = self.dtype
    self.gru1a = convgru.ConvGRU(32, d)  # the two pre-processing GRUs
    self.gru2a = convgru.ConvGRU(32, d)
    self.conv1a = layers.BasicConv(48, 2, dtype=d)  # hourglass 1
    self.gru3a = convgru.ConvGRU(48, d)
    self.conv2a = layers.BasicConv(64, 2, dtype=d)
    self.gru4a = convgru.ConvGRU(64, d)
    self.deconv2 = layers.Conv2x(48, True, d)
    self.deconv1 = layers.Conv2x(32, True, d)
    self.conv1b = layers.Conv2x(48, False, d)  # hourglass 2
    self.gru1b = convgru.ConvGRU(48, d)
    self.conv2b = layers.Conv2x(64, False, d)
    self.gru2b = convgru.ConvGRU(64, d)
    self.deconv4b = layers.Conv2x(48, True, d)
    self.deconv3b = layers.Conv2x(32, True, d)
    self.head1 = Head(d)  # on rem1
    self.head2 = Head(d)  # on hourglass 2's output

  def hourglass1(self, state, cost_map, train):
    """The first stage: returns (state with new h1a, h2a, h3a, h4a; the link (rem1, rem0,
    h4a); outs), outs (head 1's (B, h, w) cost map,) in training, () otherwise."""
    h1a, h2a, h3a, h1b, h4a, h2b = state
    h1a = self.gru1a(cost_map, h1a)
    h2a = self.gru2a(h1a, h2a)
    h3a = self.gru3a(self.conv1a(h2a), h3a)
    h4a = self.gru4a(self.conv2a(h3a), h4a)
    rem0 = self.deconv2(h4a, h3a)
    rem1 = self.deconv1(rem0, h2a)
    # The first head only feeds the training loss; initialisation must create it anyway.
    outs = (self.head1(rem1),) if train or self.is_initializing() else ()
    return (h1a, h2a, h3a, h1b, h4a, h2b), (rem1, rem0, h4a), outs

  def hourglass2(self, state, link, train):
    """The second stage: returns (state with new h1b, h2b; (head 2's (B, h, w) cost map,))."""
    del train
    h1a, h2a, h3a, h1b, h4a, h2b = state
    rem1, rem0, h4a_now = link
    h1b = self.gru1b(self.conv1b(rem1, rem0), h1b)
    h2b = self.gru2b(self.conv2b(h1b, h4a_now), h2b)
    f = self.deconv4b(h2b, h1b)
    g = self.deconv3b(f, rem1)
    return (h1a, h2a, h3a, h1b, h4a, h2b), (self.head2(g),)

  def __call__(self, state, cost_map, train):
    """Returns (new state, (out1, out2)) in training, (new state, (out2,)) otherwise."""
    state, link, outs1 = self.hourglass1(state, cost_map, train)
    state, outs2 = self.hourglass2(state, link, train)
    return state, outs1 + outs2


class StackedGRUStep(nn.Module):
  """The RMVSNet-style ablation: three stacked 3x3 ConvGRUs (32 ch), then the 2-conv head."""
  FIRST_GRU = "gru1"
  dtype: Any = jnp.float32

  @staticmethod
  def initial_state(f_left):
    b, h, w, _ = f_left.shape
    return tuple(jnp.zeros((b, h, w, 32), f_left.dtype) for _ in range(3))

  @nn.compact
  def __call__(self, state, cost_map, train):
    del train
    x, new_state = cost_map, []
    for j, h in enumerate(state):
      x = convgru.ConvGRU(32, self.dtype, name=f"gru{j + 1}")(x, h)
      new_state.append(x)
    return tuple(new_state), (Head(self.dtype, name="head")(x),)


def cost_inputs(step, params, f_left, f_right_padded):
  """What each disparity step reads in place of its cost map, and how.

  The first ConvGRU's convolutions of the cost maps are computed by parts
  (`cost.conv_parts`): the disparity-independent parts once, then a few selects and a
  shifted slice per step, saving two thirds of that ConvGRU's multiply-adds.

  Args:
    step: the step module (`SRHStep` or `StackedGRUStep`).
    params: its parameters, or None (initialisation) for plain cost maps.
    f_left: (B, h, w, C) left features.
    f_right_padded: (B, h, w + P, C) from `cost.pad_right_features`.

  Returns:
    (inputs, at): `at(inputs, i)` is the step input of disparity index i.
  """
  if params is None:
    return (f_left, f_right_padded), lambda inputs, i: cost.cost_map(*inputs, i)
  channels = 2 * f_left.shape[-1]
  kernel = convgru.InputConv.kernel(params[step.FIRST_GRU], channels)
  parts = cost.conv_parts(f_left, f_right_padded, kernel.astype(f_left.dtype))
  return parts, lambda parts, i: convgru.InputConv.split(channels, cost.conv_at(parts, i))


def recurrent_sweep(model, f_left, f_right, num_steps, *, remat, train, fold=None):
  """Runs `model.aggregator` (a step module) over disparities 0 .. num_steps - 1.

  `StackedGRUStep` runs as a plain scan of its step. `SRHStep` runs as a wavefront: its
  first stage at disparity 0 before the scan, then a scan over i = 0 .. num_steps - 2 whose
  body holds two independent halves, the second stage at disparity i and the first at i + 1
  (so XLA can run them at once), then the second stage at num_steps - 1. The same function
  as the plain scan of the whole step; the carry also holds the link of `SRHStep.hourglass2`.

  Args:
    model: the bound parent module holding the step module as `aggregator`.
    f_left, f_right: (B, h, w, 32) features.
    num_steps: D/4 + 1.
    remat: "none", "step" (rematerialise each scan step, and the wavefront's first and last
      stage, in the backward pass) or "nested" (scan over chunks of about sqrt(num_steps)
      steps, each chunk rematerialised, so only chunk-boundary states and one chunk's step
      states are stored).
    train: whether the training outputs are wanted.
    fold: for evaluation, a `regression.StreamingFold`: the last head's cost map of each
      disparity is folded into it as it is produced (nothing is stacked; remat is moot).

  Returns:
    Tuple of (B, num_steps, h, w) cost stacks, one per output head; with `fold`,
    `fold.result(...)`: the (B, H, W) disparity, or (disparity, measures) for a fold
    with_confidence.
  """
  padded = cost.pad_right_features(f_right, num_steps)
  state = model.aggregator.initial_state(f_left)
  # Initialisation creates the parameters on plain cost maps.
  params = None if model.is_initializing() else model.aggregator.variables["params"]
  inputs, at = cost_inputs(model.aggregator, params, f_left, padded)
  scan = lambda fn: nn.scan(fn, variable_broadcast="params", split_rngs={"params": False},
                            in_axes=(0, nn.broadcast))
  step_remat = (lambda fn: fn) if remat == "none" else (
      lambda fn: nn.remat(fn, prevent_cse=False))

  def sweep(body, carry, length):
    """Scans body(mdl, carry, i, inputs) -> (carry, outs) over i = 0 .. length - 1: returns
    (carry, outs stacked on a leading axis), or with `fold` (carry, folded), outs[-1] of
    each i folded in as disparity i."""
    if fold is not None:
      def fold_body(mdl, carry, i, inputs):
        carry, folded = carry
        carry, outs = body(mdl, carry, i, inputs)
        return (carry, fold.update(folded, outs[-1].astype(jnp.float32), i)), None

      (carry, folded), _ = scan(fold_body)(model, (carry, fold.init(f_left.shape[0])),
                                           jnp.arange(length), inputs)
      return carry, folded
    if remat == "nested":
      chunk = max(1, round(math.sqrt(length)))
      num_chunks = -(-length // chunk)

      def masked_body(mdl, carry, i, inputs):
        # Steps past the last one (padding of the final chunk) leave the carry alone.
        new, outs = body(mdl, carry, i, inputs)
        return jax.tree.map(lambda a, b: jnp.where(i < length, a, b), new, carry), outs

      def chunk_fn(mdl, carry, idx, inputs):
        return scan(step_remat(masked_body))(mdl, carry, idx, inputs)

      idx = jnp.arange(num_chunks * chunk).reshape(num_chunks, chunk)
      carry, outs = scan(nn.remat(chunk_fn, prevent_cse=False))(model, carry, idx, inputs)
      return carry, jax.tree.map(lambda o: o.reshape((-1,) + o.shape[2:])[:length], outs)
    return scan(step_remat(body))(model, carry, jnp.arange(length), inputs)

  if not isinstance(model.aggregator, SRHStep):
    def step(mdl, carry, i, inputs):
      return mdl.aggregator(carry, at(inputs, i), train)

    _, outs = sweep(step, state, num_steps)  # with `fold`, the folded soft-argmin
    if fold is not None:
      return fold.result(outs)
  else:
    # The first and last stages run outside the scan, rematerialised as its steps are.
    edge_remat = (lambda fn: fn) if remat == "none" else nn.remat

    def first(mdl, state, inputs):
      return mdl.aggregator.hourglass1(state, at(inputs, 0), train)

    def wavefront(mdl, carry, i, inputs):
      state, link = carry
      state, outs2 = mdl.aggregator.hourglass2(state, link, train)  # disparity i
      state, link, outs1 = mdl.aggregator.hourglass1(state, at(inputs, i + 1), train)
      return (state, link), outs1 + outs2

    def last(mdl, carry):
      return mdl.aggregator.hourglass2(*carry, train)[1]

    state, link, first_outs = edge_remat(first)(model, state, inputs)
    carry, outs = sweep(wavefront, (state, link), num_steps - 1)
    last_outs = edge_remat(last)(model, carry)
    if fold is not None:
      return fold.result(fold.update(outs, last_outs[-1].astype(jnp.float32), num_steps - 1))
    # The scan made head 1's maps of disparities 1 .. num_steps - 1 and head 2's of
    # 0 .. num_steps - 2: put the first and last stages' in front and behind.
    n1 = len(first_outs)
    outs = tuple(jnp.concatenate([o[None], s]) for o, s in zip(first_outs, outs[:n1])) + \
        tuple(jnp.concatenate([s, o[None]]) for s, o in zip(outs[n1:], last_outs))
  # Scan outputs are (num_steps, B, h, w); the regression wants disparity second.
  return tuple(jnp.swapaxes(o, 0, 1).astype(jnp.float32) for o in outs)


class Hourglass3D(nn.Module):
  """The stacked 3D-CNN hourglass baseline (PSMNet "stackhourglass").

  Materialises the (B, n, h, w, 64) volume: the memory baseline the paper measures against.
  """
  dtype: Any = jnp.float32

  def _convbn(self, x, features, train, name, strides=1, relu=True):
    x = layers.Conv(features, (3, 3, 3), strides, 1, dtype=self.dtype, name=f"{name}_conv")(x)
    x = nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5,
                     dtype=self.dtype, name=f"{name}_bn")(x)
    return nn.relu(x) if relu else x

  def _deconvbn(self, x, features, like, train, name):
    x = layers.ConvTranspose(features, (3, 3, 3), 2, 1, 1, dtype=self.dtype,
                             name=f"{name}_deconv")(x)
    # Odd disparity counts (D/4 + 1) come back one plane long: crop to the skip's shape.
    x = x[:, :like.shape[1], :like.shape[2], :like.shape[3]]
    return nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5,
                        dtype=self.dtype, name=f"{name}_bn")(x)

  def _hourglass(self, x, presqu, postsqu, train, name):
    out = self._convbn(x, 64, train, f"{name}_1", strides=2)
    pre = self._convbn(out, 64, train, f"{name}_2", relu=False)
    pre = nn.relu(pre + postsqu if postsqu is not None else pre)
    out = self._convbn(pre, 64, train, f"{name}_3", strides=2)
    out = self._convbn(out, 64, train, f"{name}_4")
    post = self._deconvbn(out, 64, pre, train, f"{name}_5")
    post = nn.relu(post + (presqu if presqu is not None else pre))
    out = self._deconvbn(post, 32, x, train, f"{name}_6")
    return out, pre, post

  def _head(self, x, train, name):
    x = self._convbn(x, 32, train, f"{name}_1")
    return layers.Conv(1, (3, 3, 3), dtype=self.dtype, name=f"{name}_2")(x)[..., 0]

  @nn.compact
  def __call__(self, f_left, f_right, num_steps, train):
    """Returns the three (B, n, h, w) cost stacks in training, the last otherwise."""
    volume = cost.cost_volume(f_left, f_right, num_steps).astype(self.dtype)
    cost0 = self._convbn(self._convbn(volume, 32, train, "dres0_1"), 32, train, "dres0_2")
    cost0 = self._convbn(self._convbn(cost0, 32, train, "dres1_1"), 32, train, "dres1_2",
                         relu=False) + cost0
    out1, pre1, post1 = self._hourglass(cost0, None, None, train, "dres2")
    out1 = out1 + cost0
    out2, _, post2 = self._hourglass(out1, pre1, post1, train, "dres3")
    out2 = out2 + cost0
    out3, _, _ = self._hourglass(out2, pre1, post2, train, "dres4")
    out3 = out3 + cost0
    cost1 = self._head(out1, train, "classif1")
    cost2 = self._head(out2, train, "classif2") + cost1
    cost3 = self._head(out3, train, "classif3") + cost2
    costs = (cost1, cost2, cost3) if train else (cost3,)
    return tuple(c.astype(jnp.float32) for c in costs)
