"""Tests of srh_jax.checkpoints.pretrained and .package: the weights file format, packaging (and
averaging) training checkpoints, and the shipped weights' layout."""

import json
import zipfile

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from srh_jax.checkpoints import formats
from srh_jax.checkpoints import package
from srh_jax.checkpoints import pretrained
from srh_jax.models import srhnet


def _variables():
  rng = np.random.default_rng(0)
  return {"params": {"a": {"kernel": rng.normal(size=(3, 3, 2, 4)).astype(np.float32)},
                     "b": {"bias": rng.normal(size=(4,)).astype(np.float32)}},
          "batch_stats": {"a": {"mean": rng.normal(size=(4,)).astype(np.float32),
                                "var": rng.uniform(size=(4,)).astype(np.float32)}}}


def test_round_trip(tmp_path):
  path = tmp_path / "w.npz"
  variables = _variables()
  pretrained.save(path, variables, {"max_disp": 64, "aggregation": "srh"}, {"step": 7})
  loaded, model_config = pretrained.load(path)
  assert model_config == {"max_disp": 64, "aggregation": "srh"}
  assert pretrained.info(path) == {"step": 7}
  jax.tree.map(np.testing.assert_array_equal, loaded, variables)
  # formats.load_variables reads the same file.
  again, again_config = formats.load_variables(path)
  jax.tree.map(np.testing.assert_array_equal, again, variables)
  assert again_config == model_config
  assert not list(tmp_path.glob("*.partial"))


def test_wrong_files_are_named(tmp_path):
  with pytest.raises(FileNotFoundError, match="missing.npz"):
    pretrained.load(tmp_path / "missing.npz")
  other = tmp_path / "other.npz"
  np.savez(other, meta=np.array(json.dumps({"format": "something else"})))
  with pytest.raises(ValueError, match="other.npz.*format"):
    pretrained.load(other)
  garbage = tmp_path / "garbage.npz"
  garbage.write_bytes(b"not a zip file")
  with pytest.raises(ValueError, match="garbage.npz"):
    pretrained.load(garbage)


def _training_checkpoints(directory, variables_by_step):
  """Training checkpoints of the given steps, as train.py's Checkpointer writes them."""
  ckpt = formats.Checkpointer(str(directory), keep=len(variables_by_step))
  config = ml_collections.ConfigDict({"max_disp": 64, "model": {"aggregation": "srh"}})
  for step, variables in variables_by_step.items():
    ckpt.save(step, {"step": np.int32(step), **variables}, config, b"position")
  ckpt.close()
  return [str(directory / str(step)) for step in variables_by_step]


def test_package_writes_a_checkpoint_or_the_mean_of_several(tmp_path):
  ones = jax.tree.map(np.ones_like, _variables())
  first, second, third = _variables(), jax.tree.map(lambda a: 2 * a, ones), \
      jax.tree.map(lambda a: 4 * a, ones)
  paths = _training_checkpoints(tmp_path / "run", {250: first, 500: second, 750: third})
  package.main(["--checkpoint", paths[0], "--out", str(tmp_path / "one.npz")])
  one, model_config = pretrained.load(tmp_path / "one.npz")
  jax.tree.map(np.testing.assert_array_equal, one, first)
  assert model_config == {"max_disp": 64, "aggregation": "srh"}
  assert pretrained.info(tmp_path / "one.npz")["step"] == 250
  assert "averaged" not in pretrained.info(tmp_path / "one.npz")
  package.main([*("--checkpoint", paths[1]), *("--checkpoint", paths[2]),
                "--out", str(tmp_path / "mean.npz")])
  mean, _ = pretrained.load(tmp_path / "mean.npz")
  jax.tree.map(lambda m: np.testing.assert_array_equal(m, np.full_like(m, 3.0)), mean)
  info = pretrained.info(tmp_path / "mean.npz")
  assert info["step"] == 750
  assert [a["step"] for a in info["averaged"]] == [500, 750]
  # Three checkpoints, one of them random: the elementwise mean, rounded once to float32.
  three, _ = package.average_variables(paths)
  expected = jax.tree.map(lambda a: ((a.astype(np.float64) + 6) / 3).astype(np.float32), first)
  jax.tree.map(np.testing.assert_array_equal, three, expected)


def test_averaging_refuses_checkpoints_of_different_models(tmp_path):
  variables = _variables()
  pretrained.save(tmp_path / "a.npz", variables, {"max_disp": 64, "aggregation": "srh"}, {})
  pretrained.save(tmp_path / "b.npz", variables, {"max_disp": 192, "aggregation": "srh"}, {})
  with pytest.raises(ValueError, match=r"b.npz: model fields .*192.* only checkpoints of one"):
    package.average_variables([str(tmp_path / "a.npz"), str(tmp_path / "b.npz")])
  wider = jax.tree.map(lambda a: np.concatenate([a, a], axis=-1), variables)
  pretrained.save(tmp_path / "c.npz", wider, {"max_disp": 64, "aggregation": "srh"}, {})
  with pytest.raises(ValueError, match=r"c.npz: its variables' names or shapes differ"):
    package.average_variables([str(tmp_path / "a.npz"), str(tmp_path / "c.npz")])


@pytest.mark.skipif(not pretrained.WEIGHTS.exists(), reason="no shipped weights in this checkout")
def test_shipped_weights_fit_the_model():
  assert zipfile.is_zipfile(pretrained.WEIGHTS)
  variables, model_config = pretrained.load()
  model = srhnet.SRHNet(max_disp=model_config["max_disp"], aggregation=model_config["aggregation"])
  x = jax.ShapeDtypeStruct((1, 256, 256, 3), jnp.float32)
  expected = jax.eval_shape(lambda l, r: model.init(jax.random.key(0), l, r), x, x)
  shapes = lambda tree: jax.tree.map(lambda a: (tuple(a.shape), str(a.dtype)), tree)
  assert shapes(variables) == shapes(dict(expected))
  assert all(np.isfinite(a).all() for a in jax.tree.leaves(variables))
  assert pretrained.info()["step"] > 0
