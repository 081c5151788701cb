"""The training step: train state, optimizer, loss, one optimizer step, and their programs.

  programs = train_step.make_programs(config, steps_per_epoch, mesh)   # jitted, cached
  state = programs.init(rng)
  state, metrics = programs.train_step(state, sharded_batch)

The functions are pure; `make_programs` jits them with the config's model and optimizer
bound. srh_jax/train/loop.py runs the loop around them; benchmarks differentiate
`compute_loss`.
"""

import dataclasses
import functools
import json
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import ml_collections
import optax

from srh_jax.models import srhnet
from srh_jax.train import host_memory
from srh_jax.train import losses
from srh_jax.train import sharding


@flax.struct.dataclass
class TrainState:
  """What a checkpoint holds: step count, model variables and optimizer state."""
  step: jax.Array
  params: Any
  batch_stats: Any
  opt_state: Any


def create_learning_rate_schedule(config, steps_per_epoch):
  """Piecewise-constant: config.learning_rate, times config.lr_drop_factor after each of
  config.lr_drop_epochs (converted to steps).

  Returns:
    an optax schedule, step -> learning rate.
  """
  boundaries = {}
  for epoch in config.lr_drop_epochs:
    step = int(round(epoch * steps_per_epoch))
    boundaries[step] = boundaries.get(step, 1.0) * config.lr_drop_factor
  return optax.piecewise_constant_schedule(config.learning_rate, boundaries)


def create_optimizer(config, schedule):
  """Adam (config.adam_b1, adam_b2) with `schedule`, after optional global-norm clipping."""
  tx = optax.adam(schedule, b1=config.adam_b1, b2=config.adam_b2)
  if config.grad_clip_norm > 0:
    tx = optax.chain(optax.clip_by_global_norm(config.grad_clip_norm), tx)
  return tx


def create_train_state(rng, *, model, tx, image_size):
  """Initialises the model on a (1, h, w, 3) input and the optimizer.

  Args:
    rng: jax.random key.
    model: the SRHNet.
    tx: the optax optimizer.
    image_size: (h, w) of the init input (the training crop).

  Returns:
    TrainState at step 0.
  """
  dummy = jnp.zeros((1, *image_size, 3), jnp.float32)
  variables = model.init(rng, dummy, dummy)
  return TrainState(step=jnp.zeros((), jnp.int32), params=variables["params"],
                    batch_stats=variables["batch_stats"], opt_state=tx.init(variables["params"]))


def compute_loss(params, batch_stats, batch, *, model, max_disp, loss_weights,
                 distribution_weight=0.0, distribution_scale=1.0):
  """The training loss of a batch, with the BatchNorm statistics of that batch.

  The release's smooth L1 on each head's disparity (`losses.disparity_loss`), plus, where
  distribution_weight > 0, that weight times the loss on each head's distribution over
  disparities (`losses.distribution_loss`, the same head weights).

  Args:
    params, batch_stats: the model variables.
    batch: {"left", "right": (B, h, w, 3) standardised float32; "disparity": (B, h, w) float32;
      "valid": (B, h, w) bool}.
    model: the SRHNet (training max_disp).
    max_disp: the loss covers valid pixels with 0 < gt < max_disp.
    loss_weights: one weight per head.
    distribution_weight: weight of the distribution loss (0: the release's loss only).
    distribution_scale: the distribution loss's target scale in pixels.

  Returns:
    (loss, (per-head unweighted losses {"loss_d1", ...; "kl_d1", ... with the distribution
    loss}, (B, h, w) disparity of the last head, new batch_stats)).
  """
  variables = {"params": params, "batch_stats": batch_stats}
  with_kl = distribution_weight > 0
  outs, updates = model.apply(variables, batch["left"], batch["right"], train=True,
                              log_prob=with_kl, mutable=["batch_stats"])
  disparities, log_probs = outs if with_kl else (outs, ())
  total, partials = losses.disparity_loss(disparities, batch["disparity"], batch["valid"],
                                          max_disp=max_disp, weights=loss_weights)
  named = {f"loss_d{i + 1}": partial for i, partial in enumerate(partials)}
  if with_kl:
    kl_total, kl_partials = losses.distribution_loss(
        log_probs, batch["disparity"], batch["valid"], max_disp=max_disp, weights=loss_weights,
        scale=distribution_scale)
    total = total + distribution_weight * kl_total
    named.update({f"kl_d{i + 1}": partial for i, partial in enumerate(kl_partials)})
  return total, (named, disparities[-1], updates["batch_stats"])


def train_step(state, batch, *, model, tx, schedule, max_disp, loss_weights,
               distribution_weight=0.0, distribution_scale=1.0):
  """One optimizer step on a batch (pure; jit it with the model and optimizer bound).

  Args:
    state: TrainState.
    batch: as for `compute_loss`.
    model: the SRHNet (training max_disp).
    tx: the optax optimizer.
    schedule: the learning-rate schedule (for the metrics).
    max_disp: the loss covers valid pixels with 0 < gt < max_disp.
    loss_weights: one weight per head.
    distribution_weight, distribution_scale: as for `compute_loss`.

  Returns:
    (new state, metrics): float32 scalars "loss", "loss_d1", ... (one unweighted loss per head;
    "kl_d1", ... too with the distribution loss), "epe" (last head, over the loss mask),
    "grad_norm" and "learning_rate" (of this step).
  """
  loss_fn = functools.partial(compute_loss, batch_stats=state.batch_stats, batch=batch,
                              model=model, max_disp=max_disp, loss_weights=loss_weights,
                              distribution_weight=distribution_weight,
                              distribution_scale=distribution_scale)
  (loss, (partials, disparity, batch_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
      state.params)
  updates, opt_state = tx.update(grads, state.opt_state, state.params)
  params = optax.apply_updates(state.params, updates)
  metrics = {"loss": loss,
             "epe": losses.end_point_error(disparity, batch["disparity"], batch["valid"], max_disp),
             "grad_norm": optax.tree.norm(grads),
             "learning_rate": jnp.asarray(schedule(state.step), jnp.float32),
             **partials}
  new_state = TrainState(step=state.step + 1, params=params, batch_stats=batch_stats,
                         opt_state=opt_state)
  return new_state, metrics


# Config fields that only steer the loop around the programs. Every other field, a new knob
# included, is part of the programs' cache key: changing it builds them again.
_LOOP_FIELDS = ("num_train_steps", "num_epochs", "log_every_steps", "eval_every_steps",
                "checkpoint_every_steps", "keep_checkpoints", "keep_checkpoint_every_steps",
                "progress_bar")


@dataclasses.dataclass(frozen=True)
class Programs:
  """The model, optimizer and the jitted init and train step of one setup."""
  model: srhnet.SRHNet
  tx: optax.GradientTransformation
  schedule: Any
  init: Any  # rng -> replicated TrainState
  train_step: Any  # (state, sharded batch) -> (state, metrics); the state is donated


@functools.lru_cache(maxsize=8)
def _build_programs(config_json, steps_per_epoch, mesh):
  # Built from the key itself, so that nothing outside it can reach the programs.
  config = ml_collections.ConfigDict(json.loads(config_json))
  schedule = create_learning_rate_schedule(config, steps_per_epoch)
  tx = create_optimizer(config, schedule)
  model = srhnet.SRHNet(max_disp=config.max_disp, **config.model)
  replicated = sharding.replicated(mesh)
  init = jax.jit(functools.partial(create_train_state, model=model, tx=tx,
                                   image_size=tuple(config.crop_size)), out_shardings=replicated)
  step_fn = functools.partial(train_step, model=model, tx=tx, schedule=schedule,
                              max_disp=config.max_disp, loss_weights=tuple(config.loss_weights),
                              distribution_weight=config.distribution_loss_weight,
                              distribution_scale=config.distribution_loss_scale)
  platform = mesh.devices.flat[0].platform
  options = host_memory.scheduler_options(platform) if config.cpu_memory_scheduler else None
  step_fn = jax.jit(step_fn, in_shardings=(replicated, sharding.batch_sharding(mesh)),
                    out_shardings=(replicated, replicated), donate_argnums=0,
                    compiler_options=options)
  return Programs(model=model, tx=tx, schedule=schedule, init=init, train_step=step_fn)


def make_programs(config, steps_per_epoch, mesh):
  """The model, optimizer, jitted init and jitted train step for a config on a mesh.

  Cached per process on the config's JSON (all fields but the loop's `_LOOP_FIELDS`),
  steps_per_epoch and mesh, so that repeated `train_and_evaluate` calls (resuming, tests,
  sweeps) reuse the compiled programs and any other change of the config builds them again.

  Args:
    config: the training ConfigDict.
    steps_per_epoch: optimizer steps per epoch (for the learning-rate schedule).
    mesh: the data-parallel mesh.

  Returns:
    Programs.
  """
  key = {k: v for k, v in json.loads(config.to_json_best_effort()).items()
         if k not in _LOOP_FIELDS}
  return _build_programs(json.dumps(key, sort_keys=True), int(steps_per_epoch), mesh)
