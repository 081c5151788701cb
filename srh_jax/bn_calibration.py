"""Precise BatchNorm statistics: the population mean and variance under fixed parameters.

  variables = bn_calibration.recalibrate(model, variables, batches)

Training updates BatchNorm's running averages as an exponential moving average (Flax momentum
0.9: about the last ten images at batch 1, two updates per step, one per view) while the
parameters move under them, so at any step they are a noisy, lagging estimate of the
statistics the current parameters produce. `recalibrate` replaces them by the mean of each
batch's statistics over many batches with the parameters frozen (Wu & Johnson, "Rethinking
'Batch' in BatchNorm", 2021, section 3: "precise BN").

The per-batch statistics are read through the training forward pass itself, whatever its
momentum and however many times a layer is called: the running averages it returns are affine
in the ones it is given, new = a * old + b, with a the product of the momenta of the calls and
b their weighted batch statistics. One pass from zero statistics gives b; one from ones gives
a + b; b / (1 - a) is then the (call-weighted) statistic of that batch.
"""

import functools

import jax
import jax.numpy as jnp


@functools.partial(jax.jit, static_argnums=0)
def _updated_stats(model, variables, left, right):
  """The running statistics a training forward pass on (left, right) returns."""
  _, updates = model.apply(variables, left, right, train=True, mutable=["batch_stats"])
  return updates["batch_stats"]


def recalibrate(model, variables, batches):
  """Variables whose batch_stats are the mean per-batch statistics over `batches`.

  Args:
    model: the SRHNet (any max_disp: the features hold every BatchNorm layer).
    variables: {"params", "batch_stats"}.
    batches: iterable of (left, right) pairs of (B, H, W, 3) standardised float32 images,
      sized as the model takes them (multiples of 16, at least 256).

  Returns:
    {"params": the same, "batch_stats": the recalibrated statistics}.

  Raises:
    ValueError: `batches` is empty.
  """
  params = variables["params"]
  zeros = jax.tree.map(jnp.zeros_like, variables["batch_stats"])
  ones = jax.tree.map(jnp.ones_like, variables["batch_stats"])
  decay = None  # a: how much of the old statistics a forward pass keeps
  total, count = None, 0
  for left, right in batches:
    run = lambda stats: _updated_stats(model, {"params": params, "batch_stats": stats}, left,
                                       right)
    offset = run(zeros)  # b
    if decay is None:
      decay = jax.tree.map(lambda with_ones, b: with_ones - b, run(ones), offset)
    total = offset if total is None else jax.tree.map(jnp.add, total, offset)
    count += 1
  if not count:
    raise ValueError("bn_calibration.recalibrate: no batches given")
  stats = jax.tree.map(lambda b, a: b / (count * (1 - a)), total, decay)
  return {"params": params, "batch_stats": stats}
