"""Multi-process training: train.py as two processes on 127.0.0.1 against one process.

The input: process p of P, loading B / P rows, gets exactly the rows p, p + P, ... of what one
process loading B rows gets. The config fields of `jax.distributed.initialize`, checked before
anything runs. Then end to end, tests/tiny_training.py's config at global batch 2 (XLA's
convolutions, no rematerialisation, and the stacked-ConvGRU aggregator: what is tested here, the
processes' rows, mesh, checkpoints and BatchNorm averages, is the same for every aggregator, and its
train.py run costs 62 % of SRH's CPU time): two processes with one CPU device and one row of every
batch each (gloo between them), killed once the checkpoint of step 1 is complete and restarted in
both processes, resume at their newest complete checkpoint and train as one process with batch 2
does, to float32 reduction order. (A resume that restarted the data, rather than continuing it,
gives losses 10 % or more apart; the exact restoration of the whole train state is
tests/test_train.py's, through the same Checkpointer.) The processes share the session's persistent
compilation cache, so that the restarted ones do not compile again.
"""

import os
import signal
import socket
import subprocess
import time

import grain
import jax
import ml_collections
import numpy as np
import pytest

from configs import default
from srh_jax.checkpoints import formats
from srh_jax.data import pipeline
from srh_jax.data import synthetic
from srh_jax.train import run_log
from srh_jax.train import sharding
import tiny_training

NUM_STEPS = 3
# The changes to tiny_training.FIELDS passed to train.py. XLA's convolutions in both runs:
# "auto" would take oneDNN in the one-device run only.
CHANGES = {"data.synthetic_length": 4, "batch_size": 2, "learning_rate": 1e-4,
           "num_train_steps": NUM_STEPS, "keep_checkpoints": NUM_STEPS,
           "model.conv_backend": "xla", "model.remat": "none", "model.remat_features": False,
           "model.aggregation": "stacked_gru", "loss_weights": "(1.0,)"}
TIMEOUT = 900  # seconds for one run: compiling the step on two loaded cores takes minutes


def test_each_process_loads_its_rows_of_the_one_process_batches():
  dataset = synthetic.SyntheticDataset(seed=0, length=4, height=256, width=256, max_disp=16)
  def batches(batch_size, shard_options, count=4):  # 4 batches of 2: two epochs
    iterator = pipeline.make_train_iterator(
        dataset, batch_size=batch_size, crop_size=(256, 256), seed=0,
        augment=default.get_config().data.augment, max_disp=16, shard_options=shard_options)
    return [next(iterator) for _ in range(count)]
  one = batches(2, None)
  # What train.loop's ShardByJaxProcess is in process p of 2.
  per_process = [batches(1, grain.sharding.ShardOptions(p, 2, drop_remainder=True))
                 for p in range(2)]
  for step, batch in enumerate(one):
    for p in range(2):
      for key, value in batch.items():
        np.testing.assert_array_equal(per_process[p][step][key][0], value[p],
                                      err_msg=f"batch {step}, process {p}, {key}")


def _distributed_config(**fields):
  config = ml_collections.ConfigDict({"distributed": True, "coordinator_address": "",
                                      "num_processes": -1, "process_id": -1})
  config.update(fields)
  return config


@pytest.mark.parametrize("fields, match", [
    ({"distributed": False, "num_processes": 2},
     r"config.num_processes set but config.distributed is False"),
    ({"coordinator_address": "127.0.0.1"}, r"config.coordinator_address = '127.0.0.1' must be "
                                           r"'host:port'"),
    ({"num_processes": 0}, r"config.num_processes must be at least 1 .* got 0"),
    ({"num_processes": 2, "process_id": 2},
     r"config.process_id = 2 is out of range: expected 0 .. 1"),
    ({"process_id": -3}, r"config.process_id = -3 is out of range"),
])
def test_distributed_fields_are_checked_naming_the_field(fields, match):
  with pytest.raises(ValueError, match=match):
    sharding.initialize_distributed(_distributed_config(**fields))


def test_checkpoint_of_two_processes_refuses_a_one_process_resume(tmp_path, monkeypatch):
  ckpt = formats.Checkpointer(str(tmp_path))
  # As if a second process had passed its own data state to the same save.
  monkeypatch.setattr(sharding, "gather_bytes", lambda data: [data, data])
  state = {"w": np.zeros(3, np.float32)}
  ckpt.save(1, state, ml_collections.ConfigDict({"seed": 0}), b"position")
  ckpt.wait()
  abstract = {"w": jax.ShapeDtypeStruct((3,), np.float32)}
  with pytest.raises(ValueError, match=r"written by 2 training processes but this run has 1; "
                     r"resume with config.num_processes = 2"):
    ckpt.restore(abstract)
  ckpt.close()


def _free_port():
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def _start(workdir, log, process_id=None, port=None):
  """train.py as the README writes it: one process, or process `process_id` of two."""
  if process_id is None:
    return tiny_training.start_train_py(workdir, log, CHANGES)
  flags = ["--config.distributed=True", f"--config.coordinator_address=127.0.0.1:{port}",
           "--config.num_processes=2", f"--config.process_id={process_id}"]
  return tiny_training.start_train_py(workdir, log, CHANGES, flags)


def _start_pair(workdir, logs):
  port = _free_port()
  return [_start(workdir, logs[p], p, port) for p in range(2)]


def _finish(processes, logs):
  """Waits for the processes; fails with their logs unless every one exits with 0."""
  deadline = time.time() + TIMEOUT
  try:
    for process in processes:
      process.wait(timeout=max(1, deadline - time.time()))
  except subprocess.TimeoutExpired:
    pytest.fail("train.py timed out:\n" + "\n".join(tiny_training.tail(log) for log in logs))
  finally:
    for process in processes:
      if process.poll() is None:
        process.kill()
        process.wait()
  for process, log in zip(processes, logs):
    assert process.returncode == 0, tiny_training.tail(log)


def _records(workdir):
  return run_log.read(os.path.join(workdir, "metrics.jsonl"))


def _params(workdir):
  return formats.load_variables(workdir)[0]["params"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
  """One process (batch 2) and two processes (one row each), NUM_STEPS steps each; the
  two-process run is killed once its checkpoint of step 1 is complete, and restarted. Returns
  the two workdirs, the two-process logs and the newest complete checkpoint the restart found."""
  root = tmp_path_factory.mktemp("multihost")
  single, pair = str(root / "single"), str(root / "pair")
  logs = [str(root / f"pair_{p}.log") for p in range(2)]
  single_log = str(root / "single.log")
  reference = _start(single, single_log)
  processes = _start_pair(pair, logs)
  ckpt_dir = os.path.join(pair, "checkpoints")
  deadline = time.time() + TIMEOUT
  while not os.path.isdir(os.path.join(ckpt_dir, "1")):  # orbax renames it when complete
    if any(p.poll() is not None for p in processes) or time.time() > deadline:
      for p in processes + [reference]:
        p.kill()
      pytest.fail("the run ended or timed out before its checkpoint of step 1:\n" +
                  tiny_training.tail(logs[0]))
    time.sleep(0.01)
  # Process 1 dies; a scheduler then ends the job's other task (left alone, it would wait
  # for JAX's coordination service to notice the missing heartbeats, 100 s).
  processes[1].send_signal(signal.SIGKILL)
  processes[1].wait()
  processes[0].send_signal(signal.SIGKILL)
  processes[0].wait()
  complete = [int(n) for n in os.listdir(ckpt_dir) if n.isdigit()]
  assert complete and max(complete) < NUM_STEPS
  _finish(_start_pair(pair, logs) + [reference], logs + [single_log])
  return single, pair, logs, max(complete)


def test_killed_two_process_run_resumes_in_both_at_the_last_checkpoint(runs):
  _, pair, logs, newest = runs
  for log in logs:
    assert f"at step {newest}" in tiny_training.tail(log)  # "Resumed from ... at step N", in both
    # One mesh over both processes.
    assert "Training stacked_gru on 2 devices" in tiny_training.tail(log)
  assert [r["step"] for r in _records(pair)] == list(range(1, NUM_STEPS + 1))


def test_two_processes_train_as_one_with_the_same_global_batch(runs):
  single, pair, _, _ = runs
  one, two = _records(single), _records(pair)
  assert [r["step"] for r in one] == [r["step"] for r in two] == list(range(1, NUM_STEPS + 1))
  # Step 1: the same parameters on the same 2 examples (one row from each process, if the
  # shards are right); only the order of the sums differs.
  np.testing.assert_allclose(two[0]["loss"], one[0]["loss"], rtol=1e-6)
  # The gradients move with the order of float32 sums alone (for SRH's: by about 1 % of their
  # norm), and Adam's steps are about learning_rate * sign(gradient): the components whose
  # gradient is within that noise of 0 step the other way, and the runs drift apart from step 2
  # on (at learning rate 1e-4, measured on this machine: losses 4e-6 apart at step 2 and 7e-5 at
  # step 3; SRH's aggregator, 7e-4 at step 3).
  # The steps' losses, each of another batch, are 10% or more apart.
  for a, b in zip(one, two):
    np.testing.assert_allclose(b["loss"], a["loss"], rtol=3e-3, err_msg=f"step {a['step']}")
  assert len({round(r["loss"], 2) for r in one}) == NUM_STEPS  # not one batch repeated
  # The parameters: the same updates after step 1 up to that drift (measured: 0.04 of the two
  # updates' norm; SRH's aggregator, 0.18); updates from other batches would differ by about
  # their own norm.
  start = jax.tree.leaves(_params(os.path.join(single, "checkpoints", "1")))
  final_one, final_two = jax.tree.leaves(_params(single)), jax.tree.leaves(_params(pair))
  norm = lambda leaves: np.sqrt(sum(np.sum(np.square(x)) for x in leaves))
  moved = norm([a - s for a, s in zip(final_one, start)])
  apart = norm([b - a for a, b in zip(final_one, final_two)])
  assert apart < 0.5 * moved, (apart, moved)


def test_two_processes_update_the_batchnorm_averages_as_one(runs):
  """After step 1 (the same parameters and examples in both runs) the running averages are
  those of the global batch in both, to float32 reduction order: each device's statistics
  combined over the mesh, not averaged per device. Averaging per-device variances would miss
  the spread of the two rows' means (at the coarse pyramid branches, a large share)."""
  single, pair, _, _ = runs
  stats = lambda run: formats.load_variables(os.path.join(run, "checkpoints", "1"))[0][
      "batch_stats"]
  one, two = stats(single), stats(pair)
  paths = jax.tree_util.tree_flatten_with_path(one)[0]
  for (path, a), b in zip(paths, jax.tree.leaves(two)):
    np.testing.assert_allclose(b, a, rtol=2e-5, atol=1e-6, err_msg=jax.tree_util.keystr(path))
