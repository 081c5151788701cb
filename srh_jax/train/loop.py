"""Training of SRH-Net: `train_and_evaluate(config, workdir)` around srh_jax/train/step.py.

  python train.py --config=configs/synthetic.py --workdir=/tmp/srh_synthetic

The batch is sharded over a mesh of all devices and the state replicated (srh_jax/train/sharding.py),
so BatchNorm statistics and gradients span the global batch. The workdir receives:
  checkpoints/       orbax checkpoints (train state, config, data iterator state); a run started
                     on a workdir that has one resumes from the latest, exactly.
  metrics.jsonl      one strict JSON object per logged step (means over the steps since the last
                     log; non-finite values as null), appended; see srh_jax/train/run_log.py.
  eval_metrics.jsonl one JSON object per evaluation.
  tensorboard/       event files: training scalars, evaluation scalars, disparity and error images.
SIGINT or SIGTERM saves a checkpoint after the current step and raises `Interrupted` (train.py
exits with 128 + the signal's number); a second SIGINT aborts. A non-finite loss, gradient,
parameter or BatchNorm statistic stops the run with FloatingPointError, saving nothing more: a
checkpoint is written only when the state in it is finite.

With config.distributed (one process per host, or several on one machine; the command lines are
in the README) every process runs this function: each loads its own rows of every global batch
(the rows process p would load are those one process would put at p, p + P, p + 2P, ... of a
batch of the same global size; see srh_jax/train/sharding.py), all of them write each checkpoint
together into the shared workdir, and process 0 (the chief) alone writes metrics.jsonl,
eval_metrics.jsonl and TensorBoard. A signal to any process stops all of them at the same step.
"""

import math
import os
import signal
import time

from absl import logging
import grain
import jax
import jax.numpy as jnp
import numpy as np
import tensorboardX
import tqdm

from srh_jax.checkpoints import formats
from srh_jax.data import datasets
from srh_jax.data import pipeline
from srh_jax.evaluation import loop as eval_loop
from srh_jax.models import srhnet
from srh_jax.train import host_memory
from srh_jax.train import run_log
from srh_jax.train import sharding
from srh_jax.train import step as train_step

def check_config(config):
  """Raises ValueError, naming the config field, for settings the training cannot run with."""
  eval_loop.check_model_config(config)
  heads = srhnet.NUM_HEADS[config.model.aggregation]
  if len(config.loss_weights) != heads:
    raise ValueError(f"config.loss_weights = {tuple(config.loss_weights)} has "
                     f"{len(config.loss_weights)} entries but aggregation "
                     f"{config.model.aggregation!r} has {heads} heads; give one weight per head "
                     f"(e.g. {srhnet.LOSS_WEIGHTS[config.model.aggregation]})")
  if config.model.regression == "window":
    raise ValueError("config.model.regression = 'window' is for evaluation (evaluate.py, "
                     "srh-predict): train with 'streaming' or 'volume'")
  if len(config.crop_size) != 2 or not srhnet.supports_size(*config.crop_size):
    raise ValueError(f"config.crop_size = {tuple(config.crop_size)} must be (height, width), "
                     f"{srhnet.SIZE_RULE} (the model's input grid)")
  if not config.distribution_loss_weight >= 0:
    raise ValueError("config.distribution_loss_weight must be 0 (the release's loss only) or "
                     f"positive, got {config.distribution_loss_weight}")
  if not config.distribution_loss_scale > 0:
    raise ValueError("config.distribution_loss_scale (the target's scale in pixels) must be "
                     f"positive, got {config.distribution_loss_scale}")
  if config.batch_size <= 0:
    raise ValueError(f"config.batch_size must be positive, got {config.batch_size}")
  if config.num_train_steps <= 0 and config.num_epochs <= 0:
    raise ValueError("set config.num_train_steps or config.num_epochs to a positive number")
  for field in ("log_every_steps", "checkpoint_every_steps"):
    if config[field] <= 0:
      raise ValueError(f"config.{field} must be positive, got {config[field]}")
  if not (math.isfinite(config.learning_rate) and config.learning_rate > 0):
    raise ValueError(f"config.learning_rate must be a positive number, got {config.learning_rate}")
  formats.check_keep(config.keep_checkpoints)
  keep_every = config.keep_checkpoint_every_steps
  if keep_every < 0 or keep_every % config.checkpoint_every_steps:
    raise ValueError(f"config.keep_checkpoint_every_steps must be 0 or a multiple of "
                     f"config.checkpoint_every_steps ({config.checkpoint_every_steps}), "
                     f"got {keep_every}")
  splits = datasets.SYNTHETIC_SPLITS if config.data.name == "synthetic" else datasets.SPLITS
  for field, split in [("train_split", config.train_split), ("eval_split", config.eval_split)] + [
      ("extra_eval_splits", split) for split in config.extra_eval_splits]:
    if split not in splits:
      raise ValueError(f"config.{field} names {split!r}; expected one of {splits} for "
                       f"data.name = {config.data.name!r}")
  if config.num_workers < 0:
    raise ValueError(f"config.num_workers must be 0 (load in this process) or a number of worker "
                     f"processes, got {config.num_workers}")
  if config.data.name == "synthetic":
    for field in ("synthetic_length", "synthetic_val_length"):
      if config.data[field] <= 0:
        raise ValueError(f"config.data.{field} must be positive, got {config.data[field]}")
  if config.init_checkpoint:
    formats.check_exists(config.init_checkpoint, "config.init_checkpoint")
  eval_loop.check_aggregate(config.eval_aggregate)


def num_train_steps(config, steps_per_epoch):
  """config.num_train_steps if positive, else config.num_epochs epochs."""
  if config.num_train_steps > 0:
    return int(config.num_train_steps)
  return int(config.num_epochs * steps_per_epoch)


def _host_variables(state):
  """This process's copy of the replicated variables, as numpy (evaluation runs per process)."""
  to_host = lambda a: np.asarray(a.addressable_data(0))
  return {"params": jax.tree.map(to_host, state.params),
          "batch_stats": jax.tree.map(to_host, state.batch_stats)}


def _init_from_checkpoint(state, path, mesh):
  """Replaces the state's params and batch_stats by those of checkpoint `path` (fine-tuning):
  any format of `formats.load_variables` (a training run, converted release weights, a .pth)."""
  variables, _ = formats.load_variables(path)
  for key in ("params", "batch_stats"):
    expected, found = jax.tree.structure(getattr(state, key)), jax.tree.structure(variables[key])
    if expected != found:
      raise ValueError(f"config.init_checkpoint = {path!r} holds {key} of another model than "
                       "config.model describes (check config.model.aggregation)")
  variables = jax.device_put(variables, sharding.replicated(mesh))
  logging.info("Initialised params and batch_stats from %s", path)
  return state.replace(params=variables["params"], batch_stats=variables["batch_stats"])


class _StopRequest:
  """Turns SIGINT / SIGTERM into a flag checked between steps (a second SIGINT aborts)."""

  def __init__(self):
    self.signal = None
    self._previous = {}

  def __enter__(self):
    for sig in (signal.SIGINT, signal.SIGTERM):
      self._previous[sig] = signal.signal(sig, self._handle)
    return self

  def _handle(self, signum, frame):
    del frame
    if self.signal is not None and signum == signal.SIGINT:
      raise KeyboardInterrupt
    logging.warning("Received %s: saving a checkpoint after this step",
                    signal.Signals(signum).name)
    if self.signal is None:
      self.signal = signum

  def agreed(self):
    """The signal that any process received (the largest number if several), or None.

    Every process calls it between the same two steps, so that all of them stop and save at
    the same step even when the signals reach them steps apart (one process: no communication).
    """
    return sharding.max_over_processes(self.signal or 0) or None

  def __exit__(self, *exc):
    for sig, handler in self._previous.items():
      signal.signal(sig, handler)


class Interrupted(Exception):
  """SIGINT or SIGTERM stopped the run after its checkpoint of `step` was saved.

  Attributes:
    signum: the signal's number; the process should exit with `exit_code` = 128 + signum, as a
      shell reports a process that the signal ended, so that a scheduler can tell the run from
      a finished one.
    step: the step saved.
    state: the TrainState at that step.
  """

  def __init__(self, signum, step, state, directory):
    super().__init__(f"stopped by {signal.Signals(signum).name} at step {step}; checkpoint saved "
                     f"in {directory}; run again on the same workdir to resume")
    self.signum, self.step, self.state = signum, step, state
    self.exit_code = 128 + signum


@jax.jit
def _all_finite(tree):
  return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]))


def _check_finite(history, state, step, directory, last_saved):
  """Raises FloatingPointError unless the steps in `history` (metrics up to `step`) and `state`
  (after `step`) are finite.

  The loss and gradient are those before each update, so an update that overflows shows only in
  the parameters; checking the state too keeps a non-finite one out of every checkpoint.
  """
  finite = [bool(np.isfinite(m["loss"]) and np.isfinite(m["grad_norm"])) for m in history]
  state_finite = bool(_all_finite((state.params, state.batch_stats)).addressable_data(0))
  if all(finite) and not state_finite:
    what, bad_step = "parameters or BatchNorm statistics after the update", step
  elif not all(finite):
    what, bad_step = "loss or gradient", step - len(history) + 1 + finite.index(False)
  else:
    return
  kept = ("no checkpoint has been saved; start again" if last_saved is None else
          f"the last good checkpoint in {directory} (step {last_saved}) is kept; resume from it")
  raise FloatingPointError(f"non-finite {what} at step {bad_step}; stopping without saving: "
                           f"{kept} with a lower config.learning_rate or config.grad_clip_norm set")


def train_and_evaluate(config, workdir):
  """Trains (or resumes training) as the config says, evaluating and checkpointing on the way.

  Args:
    config: ml_collections.ConfigDict with the fields of configs/default.py.
    workdir: output folder; an existing checkpoint there is resumed from.

  Returns:
    the final TrainState.

  Raises:
    ValueError: a config field the training cannot run with (the message names it).
    FloatingPointError: a non-finite loss, gradient or state (the last good checkpoint is kept).
    Interrupted: SIGINT or SIGTERM, after the checkpoint of the current step was saved.
  """
  check_config(config)
  sharding.initialize_distributed(config)
  mesh = sharding.make_mesh()
  local_batch = sharding.local_batch_size(config.batch_size, mesh)
  workdir = os.path.abspath(os.path.expanduser(workdir))
  os.makedirs(workdir, exist_ok=True)
  is_chief = jax.process_index() == 0
  logging.info("Process %d of %d, local devices %s", jax.process_index(), jax.process_count(),
               jax.local_devices())

  train_data = datasets.build(config.data, config.train_split)
  evaluating = config.num_eval_images != 0
  eval_splits = (config.eval_split, *config.extra_eval_splits) if evaluating else ()
  eval_data = {split: datasets.build(config.data, split) for split in eval_splits}
  steps_per_epoch = max(1, len(train_data) // config.batch_size)
  total_steps = num_train_steps(config, steps_per_epoch)
  programs = train_step.make_programs(config, steps_per_epoch, mesh)
  iterator = pipeline.make_train_iterator(
      train_data, batch_size=local_batch, crop_size=tuple(config.crop_size), seed=config.seed,
      augment=config.data.augment, num_workers=config.num_workers, max_disp=config.max_disp,
      shard_options=(grain.sharding.ShardByJaxProcess(drop_remainder=True)
                     if jax.process_count() > 1 else None))

  # XLA:CPU compiles the threefry bits of ~400 initialisers for minutes; RngBitGenerator keys
  # compile several times faster (the key only seeds the initialisation).
  rng = jax.random.key(config.seed, impl="rbg")
  ckpt = formats.Checkpointer(os.path.join(workdir, "checkpoints"),
                              keep=config.keep_checkpoints,
                              keep_every=config.keep_checkpoint_every_steps)
  metrics_path = os.path.join(workdir, "metrics.jsonl")
  if ckpt.latest_step() is not None:
    replicated = sharding.replicated(mesh)
    abstract = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=replicated),
                            jax.eval_shape(programs.init, rng))
    state, _, data_state = ckpt.restore(abstract)
    pipeline.restore(iterator, data_state, train_data)
    logging.info("Resumed from %s at step %d", ckpt.directory, int(state.step))
  else:
    state = programs.init(rng)
    if config.init_checkpoint:
      state = _init_from_checkpoint(state, config.init_checkpoint, mesh)
  start_step = int(state.step)
  if is_chief:
    for name in ("metrics.jsonl", "eval_metrics.jsonl"):
      run_log.truncate(os.path.join(workdir, name), start_step)
  writer = tensorboardX.SummaryWriter(os.path.join(workdir, "tensorboard")) if is_chief else None
  logging.info("Training %s on %d devices, steps %d..%d (%d per epoch), global batch %d",
               config.model.aggregation, mesh.size, start_step, total_steps, steps_per_epoch,
               config.batch_size)

  last_saved = ckpt.latest_step()
  compiled_step = None  # programs.train_step, compiled for this run's state and batch
  pending = []  # device metrics of the steps since the last log
  with _StopRequest() as stop, tqdm.tqdm(total=total_steps, initial=start_step, unit="step",
                                         disable=not (config.progress_bar and is_chief)) as bar:
    tick = time.time()
    step = start_step
    try:
      while step < total_steps:
        stopping = stop.agreed()  # the signal all processes stop for
        if stopping is not None:
          break
        batch = sharding.shard_batch(next(iterator), mesh)
        if compiled_step is None:
          # Compiled ahead of its first run, so that the compiler's freed heap goes back to
          # the OS before the step's buffers are allocated.
          compiled_step = host_memory.compile_and_release_heap(programs.train_step, state, batch)
        state, metrics = compiled_step(state, batch)
        if pending:
          # At most one step in flight ahead of the host: the bar's rate is true and a signal is
          # answered within about two steps.
          jax.block_until_ready(pending[-1])
        step += 1
        bar.update(1)
        pending.append(metrics)
        is_last = step == total_steps
        log_now = step % config.log_every_steps == 0 or is_last
        eval_now = evaluating and (is_last or (config.eval_every_steps > 0 and
                                               step % config.eval_every_steps == 0))
        save_now = step % config.checkpoint_every_steps == 0 or is_last
        if not (log_now or eval_now or save_now):
          continue
        history = jax.device_get(pending)
        _check_finite(history, state, step, ckpt.directory, last_saved)
        if log_now:
          record = {"step": step}
          record.update({k: float(np.mean([m[k] for m in history])) for k in history[0]})
          record["steps_per_sec"] = len(history) / (time.time() - tick)
          if is_chief:
            run_log.append(metrics_path, record)
            for name, value in record.items():
              if name != "step":
                writer.add_scalar(f"train/{name}", value, step)
          bar.set_postfix(loss=f"{record['loss']:.4f}", epe=f"{record['epe']:.3f}")
          pending = []
          tick = time.time()
        if save_now:
          ckpt.save(step, state, config, iterator.get_state())
          last_saved = step
        if eval_now:
          variables = _host_variables(state)
          for split, dataset in eval_data.items():
            eval_loop.evaluate_and_log(config, variables, dataset, split, step, writer, workdir)
          tick = time.time()
      else:  # the last step done: a signal during it still ends the run as Interrupted
        stopping = stop.agreed()
      if stopping is not None and step != last_saved:
        # The signal came while the host waited for the last step.
        _check_finite(jax.device_get(pending), state, step, ckpt.directory, last_saved)
        ckpt.save(step, state, config, iterator.get_state())
    finally:
      ckpt.close()
      if writer is not None:
        writer.close()
  if stopping is not None:
    raise Interrupted(stopping, step, state, ckpt.directory)
  return state
