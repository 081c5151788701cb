"""Tests of srh_jax.checkpoints.pretrained: the weights file format and the shipped weights' layout."""

import json
import zipfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from srh_jax.checkpoints import formats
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
