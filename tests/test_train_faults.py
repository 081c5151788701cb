"""Fault injection into the training loop: a diverging update, a torn log, SIGTERM, SIGKILL.

tests/tiny_training.py's config, in this process and in train.py as a user runs it: one train
step for all of them (tests/test_train.py's too), through the session's persistent compilation
cache; the faults are injected into its inputs, not into the program.
"""

import json
import logging
import os
import signal
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from absl import logging as absl_logging

from srh_jax.checkpoints import formats
from srh_jax.train import loop as train_loop
import tiny_training


def _config(num_train_steps, **changes):
  return tiny_training.config({"num_train_steps": num_train_steps, **changes})


def _strict_records(workdir):
  def refuse(constant):
    raise ValueError(f"non-standard JSON constant {constant}")
  with open(os.path.join(workdir, "metrics.jsonl")) as f:
    return [json.loads(line, parse_constant=refuse) for line in f]


def _latest_step(workdir):
  ckpt = formats.Checkpointer(os.path.join(workdir, "checkpoints"))
  try:
    return ckpt.latest_step()
  finally:
    ckpt.close()


def _all_finite(variables):
  return all(np.all(np.isfinite(leaf)) for leaf in jax.tree.leaves(variables))


def _with_exploded_moments(restore):
  """`Checkpointer.restore`, its state's Adam first moments set to float32's largest value."""
  def restore_exploded(self, abstract_state, step=None):
    state, config, data_state = restore(self, abstract_state, step)
    mu = optax.tree_utils.tree_get(state.opt_state, "mu")
    huge = jax.tree.map(lambda m: jnp.full_like(m, np.finfo(np.float32).max), mu)
    return state.replace(opt_state=optax.tree_utils.tree_set(state.opt_state, mu=huge)), \
        config, data_state
  return restore_exploded


def test_diverging_update_keeps_a_finite_checkpoint_and_a_torn_log_resumes(tmp_path, caplog,
                                                                            monkeypatch):
  workdir = str(tmp_path)
  train_loop.train_and_evaluate(_config(1), workdir)
  # Resumed with moments that explode: the update of step 2, learning_rate * mu / (1 - b1^2)
  # / (sqrt(nu) + eps), overflows the parameters (to -inf) while the loss and gradient
  # computed before it are finite (the same compiled step; the checkpoint on disk is left
  # alone): step 2 must not be saved.
  monkeypatch.setattr(formats.Checkpointer, "restore",
                      _with_exploded_moments(formats.Checkpointer.restore))
  with pytest.raises(FloatingPointError, match=r"non-finite parameters or BatchNorm statistics "
                     r"after the update at step 2; stopping without saving: .*\(step 1\) is kept"):
    train_loop.train_and_evaluate(_config(3), workdir)
  monkeypatch.undo()
  assert _latest_step(workdir) == 1
  assert _all_finite(formats.load_variables(workdir)[0])

  # A crash during an append leaves a torn last line; the resumed run drops it and says so.
  with open(os.path.join(workdir, "metrics.jsonl"), "a") as f:
    f.write('{"step": 2, "loss": 0.')
  with caplog.at_level(logging.WARNING):
    state = train_loop.train_and_evaluate(_config(2), workdir)
  assert "metrics.jsonl:2: dropped a torn last line" in caplog.text
  assert int(state.step) == 2 and _all_finite((state.params, state.batch_stats))
  records = _strict_records(workdir)
  assert [r["step"] for r in records] == [1, 2]
  assert all(np.isfinite(r["loss"]) for r in records)


def _train_py(workdir, log):
  """train.py on the tiny config for many steps; its log (stderr) goes to the file `log`."""
  return tiny_training.start_train_py(workdir, log, {"num_train_steps": 1000})


def _wait_for(condition, process, log, timeout, what):
  deadline = time.time() + timeout
  while not condition():
    if process.poll() is not None:
      pytest.fail(f"train.py exited with {process.returncode} before {what}:\n" +
                  tiny_training.tail(log))
    if time.time() > deadline:
      process.kill()
      pytest.fail(f"timed out waiting for {what}")
    time.sleep(0.002)


def _logged_steps(workdir):
  path = os.path.join(workdir, "metrics.jsonl")
  if not os.path.exists(path):
    return 0
  with open(path) as f:
    return sum(1 for line in f if line.endswith("\n"))


def test_sigterm_exits_143_after_saving_and_sigkill_during_a_save_resumes(tmp_path):
  workdir = str(tmp_path / "run")
  ckpt_dir, log = os.path.join(workdir, "checkpoints"), str(tmp_path / "train.log")

  process = _train_py(workdir, log)
  _wait_for(lambda: _logged_steps(workdir) >= 1, process, log, 600, "the first step")
  process.send_signal(signal.SIGTERM)
  process.wait(timeout=300)
  assert process.returncode == 128 + signal.SIGTERM, tiny_training.tail(log)
  assert "stopped by SIGTERM at step" in tiny_training.tail(log)
  stopped = _latest_step(workdir)
  assert stopped >= 1

  # Resumed, then killed while orbax writes a checkpoint (its temporary folder exists).
  process = _train_py(workdir, log)
  def saving():
    names = os.listdir(ckpt_dir) if os.path.isdir(ckpt_dir) else []
    return any(".orbax-checkpoint-tmp" in n and int(n.split(".")[0]) > stopped for n in names)
  _wait_for(saving, process, log, 600, "a checkpoint save")
  process.kill()
  process.wait()
  complete = [int(n) for n in os.listdir(ckpt_dir) if n.isdigit()]
  assert any(".orbax-checkpoint-tmp" in n for n in os.listdir(ckpt_dir))

  # The newest complete checkpoint is the one a resumed run starts from.
  newest = max(complete)
  state = train_loop.train_and_evaluate(_config(newest + 1), workdir)
  assert int(state.step) == newest + 1 and _all_finite((state.params, state.batch_stats))
  assert [r["step"] for r in _strict_records(workdir)] == list(range(1, newest + 2))


@pytest.mark.parametrize("key, value, match", [
    ("num_workers", -1, r"config.num_workers must be 0 .* got -1"),
    ("data.synthetic_length", 0, r"config.data.synthetic_length must be positive, got 0"),
    ("data.synthetic_val_length", -2, r"config.data.synthetic_val_length must be positive"),
    ("keep_checkpoint_every_steps", -1,
     r"config.keep_checkpoint_every_steps must be 0 or a multiple of "
     r"config.checkpoint_every_steps \(1\), got -1"),
])
def test_bad_config_fields_are_named_before_anything_runs(tmp_path, key, value, match):
  with pytest.raises(ValueError, match=match):
    train_loop.train_and_evaluate(_config(1, **{key: value}), str(tmp_path))
  assert not os.listdir(tmp_path)  # refused before the workdir was touched


def test_train_py_says_a_diverged_run_in_one_line(tmp_path, monkeypatch, capsys):
  import train  # the entry point; its flags are parsed here as on its command line
  message = ("non-finite parameters or BatchNorm statistics after the update at step 1; stopping "
             "without saving: no checkpoint has been saved; start again with a lower "
             "config.learning_rate or config.grad_clip_norm set")
  def diverge(config, workdir):
    raise FloatingPointError(message)
  monkeypatch.setattr(train.train_loop, "train_and_evaluate", diverge)
  train.flags.FLAGS(["train.py", f"--workdir={tmp_path}", "--config=configs/synthetic.py"])
  handler = absl_logging.get_absl_handler()
  filters = list(handler.filters)  # main installs logs.quiet_libraries' filter on it
  try:
    with pytest.raises(SystemExit) as exited:
      train.main(["train.py"])
  finally:
    train.flags.FLAGS.unparse_flags()
    handler.filters = filters
  assert exited.value.code == 2
  assert capsys.readouterr().err.strip() == f"train.py: error: {message}"
