"""End-to-end tests of srh_jax/train/loop.py on tests/tiny_training.py's config (256x256, batch 1,
D = 16).

The compiled train step is shared by every run of this module (train.loop builds it once per
setup) and, through the session's persistent compilation cache, with tests/test_train_faults.py,
so the cost is one compilation plus a handful of steps.
"""

import json
import os
import shutil
import signal
import subprocess
import sys

import jax
import numpy as np
import pytest

from configs import default
from srh_jax.checkpoints import formats
from srh_jax.data import pipeline
from srh_jax.data import synthetic
from srh_jax.models import srhnet
from srh_jax.train import loop as train_loop
from srh_jax.train import step as train_step
import tiny_training

NUM_STEPS = 4


def _tiny_config(num_samples):
  return tiny_training.config({
      "data.synthetic_length": num_samples,
      "data.synthetic_val_length": 1,
      # Without the view-dependent photometry the two pairs are learnt within the few steps here.
      "data.synthetic_photometry": False,
      "num_train_steps": NUM_STEPS,
      "checkpoint_every_steps": 2,
      "eval_every_steps": 0,  # only at the end
      "num_eval_images": 1,
      "num_eval_images_to_log": 1,
      "extra_eval_splits": ("val_ood",)})


def _records(workdir, name="metrics.jsonl"):
  with open(os.path.join(workdir, name)) as f:
    return [json.loads(line) for line in f]


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
  """An uninterrupted run of NUM_STEPS steps over two synthetic pairs (two distinct batches)."""
  workdir = str(tmp_path_factory.mktemp("reference"))
  config = _tiny_config(num_samples=2)
  state = train_loop.train_and_evaluate(config, workdir)
  return config, workdir, state


def test_loss_goes_down_and_everything_is_logged(reference_run):
  _, workdir, state = reference_run
  records = _records(workdir)
  assert [r["step"] for r in records] == list(range(1, NUM_STEPS + 1))
  assert {"loss", "loss_d1", "loss_d2", "epe", "learning_rate", "steps_per_sec"} <= set(records[0])
  for r in records:  # the total is the weighted sum of the two partial losses
    np.testing.assert_allclose(r["loss"], 0.4 * r["loss_d1"] + 1.2 * r["loss_d2"], rtol=1e-5)
  # Each epoch of two steps sees both pairs once: compare the same data before and after.
  first = records[0]["loss"] + records[1]["loss"]
  last = records[-2]["loss"] + records[-1]["loss"]
  assert last < 0.8 * first, [r["loss"] for r in records]
  assert int(state.step) == NUM_STEPS
  saved = os.listdir(os.path.join(workdir, "checkpoints"))
  assert sorted(int(n) for n in saved if n.isdigit()) == [2, 4]
  evaluations = _records(workdir, "eval_metrics.jsonl")
  assert [(r["step"], r["split"]) for r in evaluations] == [(NUM_STEPS, "val"),
                                                             (NUM_STEPS, "val_ood")]
  assert all(np.isfinite(r["epe"]) for r in evaluations)
  events = os.listdir(os.path.join(workdir, "tensorboard"))
  assert any(name.startswith("events.out.tfevents") for name in events)


def test_interrupted_and_resumed_run_continues_exactly(reference_run, tmp_path, monkeypatch):
  config, reference_dir, _ = reference_run
  reference = {r["step"]: r["loss"] for r in _records(reference_dir)}
  # What an interrupted run leaves behind: the reference run's checkpoint of step 2.
  shutil.copytree(os.path.join(reference_dir, "checkpoints", "2"),
                  os.path.join(tmp_path, "checkpoints", "2"))

  # SIGINT arrives while step 3 is prepared: the run finishes step 3, saves it and stops.
  place = train_loop.sharding.shard_batch
  def interrupt_once(batch, mesh):
    monkeypatch.setattr(train_loop.sharding, "shard_batch", place)
    os.kill(os.getpid(), signal.SIGINT)
    return place(batch, mesh)
  monkeypatch.setattr(train_loop.sharding, "shard_batch", interrupt_once)
  with pytest.raises(train_loop.Interrupted) as stopped:
    train_loop.train_and_evaluate(config, str(tmp_path))
  assert stopped.value.signum == signal.SIGINT and stopped.value.exit_code == 130
  assert stopped.value.step == 3 and int(stopped.value.state.step) == 3
  assert formats.Checkpointer(os.path.join(tmp_path, "checkpoints")).latest_step() == 3

  state = train_loop.train_and_evaluate(config, str(tmp_path))
  assert int(state.step) == NUM_STEPS
  resumed = _records(tmp_path)
  assert [r["step"] for r in resumed] == [3, 4]
  # The same batches through the same state: the losses are those of the uninterrupted run.
  for r in resumed:
    np.testing.assert_allclose(r["loss"], reference[r["step"]], rtol=1e-5)


def test_non_finite_loss_stops_and_keeps_the_last_checkpoint(reference_run, tmp_path, monkeypatch):
  config, reference_dir, _ = reference_run
  shutil.copytree(os.path.join(reference_dir, "checkpoints", "4"),
                  os.path.join(tmp_path, "checkpoints", "4"))
  config = config.copy_and_resolve_references()
  config.num_train_steps = NUM_STEPS + 1
  place = train_loop.sharding.shard_batch
  corrupt = lambda batch, mesh: place({**batch, "left": batch["left"] * np.nan}, mesh)
  monkeypatch.setattr(train_loop.sharding, "shard_batch", corrupt)
  with pytest.raises(FloatingPointError, match=r"step 5.*step 4"):
    train_loop.train_and_evaluate(config, str(tmp_path))
  assert formats.Checkpointer(os.path.join(tmp_path, "checkpoints")).latest_step() == 4


def test_init_checkpoint_loads_the_variables_of_another_run(reference_run, tmp_path):
  _, reference_dir, final = reference_run
  mesh = train_loop.sharding.make_mesh()
  fresh = final.replace(params=jax.tree.map(np.zeros_like, final.params), step=np.int32(0))
  state = train_loop._init_from_checkpoint(fresh, reference_dir, mesh)  # latest: step 4
  for a, b in zip(jax.tree.leaves((state.params, state.batch_stats)),
                  jax.tree.leaves((final.params, final.batch_stats))):
    np.testing.assert_array_equal(a, b)
  assert int(state.step) == 0
  other = fresh.replace(params={"other_model": fresh.params})
  with pytest.raises(ValueError, match="init_checkpoint"):
    train_loop._init_from_checkpoint(other, reference_dir, mesh)
  # Converted release weights (a variables checkpoint) serve the same way.
  formats.save_variables(tmp_path / "converted",
                             {"params": final.params, "batch_stats": final.batch_stats},
                             {"max_disp": 16, "aggregation": "srh"})
  state = train_loop._init_from_checkpoint(fresh, str(tmp_path / "converted"), mesh)
  for a, b in zip(jax.tree.leaves(state.params), jax.tree.leaves(final.params)):
    np.testing.assert_array_equal(a, b)


def test_a_missing_init_checkpoint_is_named_before_any_model_work(tmp_path):
  config = _tiny_config(num_samples=1)
  config.init_checkpoint = str(tmp_path / "nowhere")
  with pytest.raises(FileNotFoundError, match="config.init_checkpoint .*nowhere.* does not exist"):
    train_loop.check_config(config)


@pytest.mark.parametrize("field, value, match", [
    ("loss_weights", (1.0,), "loss_weights"),
    ("crop_size", (240, 576), "crop_size"),
    ("max_disp", 30, "max_disp"),
    ("eval_aggregate", "median", "eval_aggregate"),
    ("distribution_loss_weight", -0.5, "config.distribution_loss_weight"),
    ("distribution_loss_scale", 0.0, "config.distribution_loss_scale"),
    ("eval_scale", (1.0, 0.0), r"config.eval_scale .* must be a finite number above 0 or a "
     r"sequence of them, got \(1.0, 0.0\)"),
])
def test_bad_config_names_the_field(field, value, match):
  config = _tiny_config(num_samples=1)
  config[field] = value
  with pytest.raises(ValueError, match=match):
    train_loop.check_config(config)


def test_bad_model_section_names_the_field():
  config = _tiny_config(num_samples=1)
  config.model.dtype = "float16"
  with pytest.raises(ValueError, match="config.model.dtype must be one of"):
    train_loop.check_config(config)
  config = _tiny_config(num_samples=1)
  config.eval_max_disp = 18
  with pytest.raises(ValueError, match="config.eval_max_disp must be a positive multiple of 4"):
    train_loop.check_config(config)
  config = _tiny_config(num_samples=1)
  config.model.regression = "window"
  with pytest.raises(ValueError, match="config.model.regression = 'window' is for evaluation"):
    train_loop.check_config(config)
  config = _tiny_config(num_samples=1)
  with config.unlocked():
    config.model.max_disp = 64
  with pytest.raises(ValueError, match=r"config.model has unknown fields \['max_disp'\]"):
    train_loop.check_config(config)


def test_programs_are_rebuilt_for_any_field_but_the_loop_s():
  # jax.jit compiles lazily: building Programs compiles nothing.
  mesh = train_loop.sharding.make_mesh()
  config = _tiny_config(num_samples=1)
  programs = train_step.make_programs(config, 10, mesh)
  loop = config.copy_and_resolve_references()
  loop.num_train_steps, loop.log_every_steps = 99, 7
  assert train_step.make_programs(loop, 10, mesh) is programs
  assert train_step.make_programs(config, 11, mesh) is not programs
  for edit in (lambda c: setattr(c, "adam_b2", 0.99), lambda c: setattr(c.model, "remat", "none"),
               lambda c: c.update({"new_knob": 1})):
    changed = config.copy_and_resolve_references()
    with changed.unlocked():
      edit(changed)
    assert train_step.make_programs(changed, 10, mesh) is not programs


def test_missing_dataset_root_names_the_config_field(tmp_path):
  config = _tiny_config(num_samples=1)
  config.data.name = "kitti2015"
  config.data.root = str(tmp_path / "nowhere")
  config.extra_eval_splits = ()  # val_ood is synthetic data's only
  with pytest.raises(FileNotFoundError, match="data.root"):
    train_loop.train_and_evaluate(config, str(tmp_path / "work"))


def test_learning_rate_drops_at_the_configured_epoch():
  config = _tiny_config(num_samples=1)
  config.lr_drop_epochs = (400,)
  schedule = train_step.create_learning_rate_schedule(config, steps_per_epoch=60)
  np.testing.assert_allclose([schedule(0), schedule(23_999), schedule(24_000)],
                             [2e-3, 2e-3, 2e-4], rtol=1e-6)


def test_distribution_loss_adds_its_weighted_kl_to_the_release_loss():
  model = srhnet.SRHNet(max_disp=16)
  variables = formats.random_variables(max_disp=16)  # any variables do
  dataset = synthetic.SyntheticDataset(seed=0, length=1, height=256, width=256, max_disp=16)
  batch = next(pipeline.make_train_iterator(
      dataset, batch_size=1, crop_size=(256, 256), seed=0,
      augment=default.get_config().data.augment, max_disp=16))

  def loss(weight):
    return jax.jit(lambda v: train_step.compute_loss(
        v["params"], v["batch_stats"], batch, model=model, max_disp=16, loss_weights=(0.4, 1.2),
        distribution_weight=weight, distribution_scale=2.0))(variables)

  release, (release_parts, _, _) = loss(0.0)
  total, (parts, _, _) = loss(0.5)
  assert set(release_parts) == {"loss_d1", "loss_d2"}
  assert set(parts) == {"loss_d1", "loss_d2", "kl_d1", "kl_d2"}
  # The KL of each head, from its distribution and a Laplacian target computed here.
  (_, log_probs), _ = jax.jit(lambda v: model.apply(
      v, batch["left"], batch["right"], train=True, log_prob=True,
      mutable=["batch_stats"]))(variables)
  gt, valid = np.asarray(batch["disparity"]), np.asarray(batch["valid"])
  mask = valid & (gt > 0) & (gt < 16)
  q = np.exp(-np.abs(np.arange(17)[None, :, None, None] - np.where(mask, gt, 0)[:, None]) / 2.0)
  q /= q.sum(1, keepdims=True)
  for name, lp in zip(("kl_d1", "kl_d2"), log_probs):
    kl = np.sum(q * (np.log(q) - np.asarray(lp, np.float64)), 1)
    np.testing.assert_allclose(float(parts[name]), kl[mask].mean(), rtol=1e-4)
  np.testing.assert_allclose(
      float(total), float(release) + 0.5 * (0.4 * float(parts["kl_d1"]) +
                                            1.2 * float(parts["kl_d2"])), rtol=1e-5)


_TWO_DEVICE_SCRIPT = """
import jax
import numpy as np
from configs import default
from srh_jax.checkpoints import formats
from srh_jax.data import pipeline, synthetic
from srh_jax.models import srhnet
from srh_jax.train import sharding
from srh_jax.train import step as train_step

assert len(jax.devices()) == 2, jax.devices()
model = srhnet.SRHNet(max_disp=16)
variables = formats.random_variables(max_disp=16)  # any variables do
dataset = synthetic.SyntheticDataset(seed=0, length=2, height=256, width=256, max_disp=16)
batch = next(pipeline.make_train_iterator(dataset, batch_size=2, crop_size=(256, 256), seed=0,
                                          augment=default.get_config().data.augment, max_disp=16))
losses = []
for devices in (jax.devices()[:1], jax.devices()):
  mesh = sharding.make_mesh(devices)
  loss_fn = jax.jit(lambda variables, batch: train_step.compute_loss(
      variables["params"], variables["batch_stats"], batch, model=model, max_disp=16,
      loss_weights=(0.4, 1.2))[0],
      in_shardings=(sharding.replicated(mesh), sharding.batch_sharding(mesh)))
  losses.append(float(loss_fn(variables, sharding.shard_batch(batch, mesh))))
print("LOSSES", *losses)
"""


def test_first_loss_on_two_devices_equals_one_device(tmp_path):
  env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  env["PYTHONPATH"] = os.pathsep.join([root, env.get("PYTHONPATH", "")])
  result = subprocess.run([sys.executable, "-c", _TWO_DEVICE_SCRIPT], cwd=root, env=env,
                          capture_output=True, text=True, timeout=600)
  assert result.returncode == 0, result.stderr[-3000:]
  one, two = map(float, result.stdout.split("LOSSES")[1].split())
  assert np.isfinite(one) and one > 0
  np.testing.assert_allclose(two, one, rtol=1e-5)
