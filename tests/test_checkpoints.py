"""Tests of srh_jax/checkpoints/formats.py: round trips, retention, exact data-iterator resumption, and
one loader of variables for every format (training, variables, .pth)."""

import os

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest

from configs import default
from srh_jax.checkpoints import formats
from srh_jax.checkpoints import pytorch
from srh_jax.data import pipeline
from srh_jax.data import synthetic
from srh_jax.train import step as train_step


def _state(value):
  params = {"conv": {"kernel": jnp.full((3, 3), value, jnp.float32)}}
  tx = optax.adam(1e-3)
  return train_step.TrainState(step=jnp.asarray(int(value), jnp.int32), params=params,
                              batch_stats={"bn": {"mean": jnp.arange(4.0) * value}},
                              opt_state=tx.init(params))


def _config():
  return ml_collections.ConfigDict({"seed": 3, "crop_size": (32, 48)})


def test_state_config_and_data_state_round_trip(tmp_path):
  ckpt = formats.Checkpointer(tmp_path / "checkpoints", keep=3)
  state = _state(2.0)
  ckpt.save(2, state, _config(), b"\x00grain\xff")
  ckpt.wait()
  abstract = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=a.sharding),
                          _state(0.0))
  restored, config, data_state = ckpt.restore(abstract)
  ckpt.close()
  assert jax.tree.structure(restored) == jax.tree.structure(state)
  for a, b in zip(jax.tree.leaves(restored), jax.tree.leaves(state)):
    np.testing.assert_array_equal(a, b)
  assert config == {"seed": 3, "crop_size": [32, 48]}
  assert data_state == b"\x00grain\xff"


def test_keeps_only_the_last_n(tmp_path):
  ckpt = formats.Checkpointer(tmp_path, keep=2)
  for step in (1, 2, 3):
    ckpt.save(step, _state(float(step)), _config(), {"position": step})
  ckpt.close()
  assert sorted(int(n) for n in os.listdir(tmp_path) if n.isdigit()) == [2, 3]


def test_keeps_the_last_n_and_every_multiple_of_keep_every(tmp_path):
  ckpt = formats.Checkpointer(tmp_path, keep=2, keep_every=4)
  for step in range(1, 11):
    ckpt.save(step, _state(float(step)), _config(), {"position": step})
  ckpt.close()
  assert sorted(int(n) for n in os.listdir(tmp_path) if n.isdigit()) == [4, 8, 9, 10]


def test_keep_below_one_names_the_config_field(tmp_path):
  with pytest.raises(ValueError, match="keep_checkpoints"):
    formats.Checkpointer(tmp_path, keep=0)


@pytest.mark.parametrize("which", ["workdir", "checkpoints", "step"])
def test_load_variables_accepts_workdir_checkpoints_or_step_folder(tmp_path, which):
  ckpt = formats.Checkpointer(tmp_path / "checkpoints", keep=3)
  ckpt.save(1, _state(1.0), _config(), {})
  ckpt.save(5, _state(5.0), _config(), {})
  ckpt.close()
  path = {"workdir": tmp_path, "checkpoints": tmp_path / "checkpoints",
          "step": tmp_path / "checkpoints" / "1"}[which]
  variables, model_config = formats.load_variables(str(path))
  value = 1.0 if which == "step" else 5.0
  assert formats.training_step(str(path)) == int(value)
  assert model_config == {}  # _config() records neither max_disp nor model.aggregation
  np.testing.assert_array_equal(variables["params"]["conv"]["kernel"], np.full((3, 3), value))
  np.testing.assert_array_equal(variables["batch_stats"]["bn"]["mean"], np.arange(4.0) * value)


def test_load_variables_of_a_missing_path_is_a_clear_error(tmp_path):
  with pytest.raises(FileNotFoundError, match="does not exist"):
    formats.load_variables(str(tmp_path / "nowhere"))
  with pytest.raises(FileNotFoundError, match="neither a variables checkpoint .* nor a training"):
    formats.load_variables(tmp_path)
  with pytest.raises(FileNotFoundError, match="does not exist"):
    formats.training_step(str(tmp_path / "nowhere"))


def test_a_file_that_is_no_pytorch_checkpoint_is_named(tmp_path):
  pytest.importorskip("torch")
  (tmp_path / "model.pth").write_bytes(b"")
  with pytest.raises(ValueError, match="model.pth: not a readable PyTorch checkpoint"):
    formats.load_variables(tmp_path / "model.pth")


def test_save_variables_never_removes_another_directory(tmp_path):
  (tmp_path / "keep.txt").write_text("user data")
  with pytest.raises(FileExistsError, match="not removing it"):
    formats.save_variables(tmp_path, {"params": {}, "batch_stats": {}}, {}, overwrite=True)
  assert (tmp_path / "keep.txt").exists()
  with pytest.raises(FileExistsError, match="--overwrite"):
    formats.save_variables(tmp_path, {"params": {}, "batch_stats": {}}, {})
  with pytest.raises(ValueError, match="unknown fields \\['regression'\\]"):
    formats.save_variables(tmp_path / "new", {"params": {}, "batch_stats": {}},
                               {"regression": "volume"})


def _variables(value):
  return {"params": {"conv": {"kernel": np.full((3, 3), value, np.float32)}},
          "batch_stats": {"bn": {"mean": np.arange(4.0, dtype=np.float32) * value}}}


def test_one_loader_for_training_and_variables_checkpoints(tmp_path):
  state = _state(3.0)
  config = ml_collections.ConfigDict({"max_disp": 64, "model": {"aggregation": "cnn3d"}})
  ckpt = formats.Checkpointer(tmp_path / "run" / "checkpoints")
  ckpt.save(3, state, config, {})
  ckpt.close()
  variables, model_config = formats.load_variables(tmp_path / "run")
  assert model_config == {"max_disp": 64, "aggregation": "cnn3d"}
  jax.tree.map(np.testing.assert_array_equal, variables,
               {"params": state.params, "batch_stats": state.batch_stats})

  formats.save_variables(tmp_path / "converted", _variables(2.0),
                             {"max_disp": 192, "aggregation": "srh"}, source="a test")
  variables, model_config = formats.load_variables(tmp_path / "converted")
  assert model_config == {"max_disp": 192, "aggregation": "srh"}
  jax.tree.map(np.testing.assert_array_equal, variables, _variables(2.0))
  with pytest.raises(FileNotFoundError, match="no checkpoint steps"):
    formats.training_step(tmp_path / "converted")


def test_a_pth_file_loads_as_its_conversion(tmp_path, capsys):
  torch = pytest.importorskip("torch")
  rng = np.random.default_rng(0)
  state_dict = {"module." + k: torch.from_numpy(rng.standard_normal(shape).astype(np.float32))
                for k, shape in pytorch.reference_shapes().items()
                if not k.endswith("num_batches_tracked")}
  torch.save({"epoch": 1, "state_dict": state_dict}, tmp_path / "release.pth")
  expected, _ = pytorch.convert_state_dict(state_dict)
  variables, model_config = formats.load_variables(tmp_path / "release.pth")
  assert model_config == {"max_disp": pytorch.RELEASE_MAX_DISP, "aggregation": "srh"}
  jax.tree.map(np.testing.assert_array_equal, variables, expected)
  # The command line writes the same variables as a variables checkpoint.
  formats.main([str(tmp_path / "release.pth"), str(tmp_path / "converted")])
  assert "dropped unused module conv_start" in capsys.readouterr().out
  variables, model_config = formats.load_variables(tmp_path / "converted")
  assert model_config["aggregation"] == "srh"
  assert "release.pth" in (tmp_path / "converted" / formats.MODEL_FILE).read_text()
  jax.tree.map(np.testing.assert_array_equal, variables, expected)


def test_restored_iterator_yields_the_batch_the_original_would_have(tmp_path):
  dataset = synthetic.SyntheticDataset(seed=0, length=5, height=48, width=64, max_disp=16)
  make = lambda: pipeline.make_train_iterator(
      dataset, batch_size=2, crop_size=(32, 48), seed=7,
      augment=default.get_config().data.augment, num_workers=0, max_disp=16)
  original = make()
  for _ in range(3):  # past the end of the first epoch (2 batches of 2 out of 5)
    next(original)
  ckpt = formats.Checkpointer(tmp_path, keep=1)
  ckpt.save(3, _state(0.0), _config(), original.get_state())
  ckpt.close()
  expected = next(original)

  _, data_state = formats.Checkpointer(tmp_path).restore(
      jax.eval_shape(lambda: _state(0.0)))[1:]
  resumed = make()
  resumed.set_state(data_state)
  batch = next(resumed)
  assert batch.keys() == expected.keys()
  for key in expected:
    np.testing.assert_array_equal(batch[key], expected[key])
  fresh = next(make())
  assert not np.array_equal(fresh["left"], expected["left"])
