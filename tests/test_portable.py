"""srh_jax/checkpoints/portable.py: the rounding against hand-computed bits, and a tiny run
packed, unpacked into a new workdir and resumed on the batch it would have drawn next."""

import json
import os

import jax
import numpy as np
import pytest

from srh_jax.checkpoints import formats
from srh_jax.checkpoints import portable
from srh_jax.train import loop as train_loop
import tiny_training


def _bits(x):
  return np.asarray(x, np.float32).view(np.uint32)


@pytest.mark.parametrize("keep,value,expected", [
    (3, 1.0, 0x3F800000),                   # exact
    (3, 1.0 + 2.0 ** -17, 0x3F800000),      # below half of the last kept bit (2^-15): down
    (3, 1.0 + 2.0 ** -16, 0x3F800100),      # half: away from zero, 1 + 2^-15
    (3, -(1.0 + 3 * 2.0 ** -17), 0xBF800100),  # sign kept, magnitude rounded up
    (2, 1.0 + 2.0 ** -8, 0x3F810000),       # bfloat16: half of 2^-7 rounds up
    (2, 1.0 + 2.0 ** -9, 0x3F800000),
    (2, np.float32(np.nextafter(np.float32(2), np.float32(0))), 0x40000000),  # carries into the exponent
    (4, np.pi, int(_bits(np.pi)[()])),      # all four bytes: the value itself
])
def test_rounding_keeps_the_top_bytes_rounded_to_nearest(keep, value, expected):
  planes = portable.round_float32(np.array([value], np.float32), keep)
  assert planes.shape == (keep, 1) and planes.dtype == np.uint8
  assert int(_bits(portable.unround_float32(planes, (1,)))[0]) == expected


def test_rounding_error_is_within_half_the_last_kept_bit():
  values = np.random.default_rng(0).normal(scale=0.05, size=(64, 3, 3)).astype(np.float32)
  for keep, bits in ((3, 15), (2, 7)):
    back = portable.unround_float32(portable.round_float32(values, keep), values.shape)
    assert back.shape == values.shape
    assert np.all(np.abs(back - values) <= np.abs(values) * 2.0 ** -(bits + 1))


@pytest.fixture(scope="module")
def packed(tmp_path_factory):
  """A 2-step run of tiny_training's config (log and checkpoint every step), packed."""
  root = tmp_path_factory.mktemp("portable")
  config = tiny_training.config({"data.synthetic_photometry": False, "num_train_steps": 2})
  workdir = str(root / "run")
  state = train_loop.train_and_evaluate(config, workdir)
  path = str(root / "state.npz")
  assert portable.save(workdir, path) == 2
  return config, workdir, state, path


def test_restored_state_is_the_run_s_rounded(packed, tmp_path):
  config, workdir, state, path = packed
  assert portable.restore(path, str(tmp_path)) == 2
  ckpt = formats.Checkpointer(os.path.join(tmp_path, "checkpoints"))
  abstract = jax.eval_shape(lambda: state)
  restored, saved_config, data_state = ckpt.restore(abstract)
  ckpt.close()
  assert int(restored.step) == 2 and saved_config["max_disp"] == config.max_disp
  relative = lambda a, b: np.max(np.abs(np.asarray(a) - np.asarray(b)) /
                                 (np.abs(np.asarray(b)) + 1e-30))
  for a, b in zip(jax.tree.leaves(restored.params), jax.tree.leaves(state.params)):
    assert relative(a, b) <= 2.0 ** -16
  adam = restored.opt_state[0]
  original = state.opt_state[0]
  assert int(adam.count) == int(original.count) == 2
  assert all(not np.any(np.asarray(m)) for m in jax.tree.leaves(adam.mu))  # not kept
  for a, b in zip(jax.tree.leaves(adam.nu), jax.tree.leaves(original.nu)):
    assert relative(a, b) <= 2.0 ** -8
  # The logs came along, and the data position is the run's.
  with open(os.path.join(workdir, "metrics.jsonl")) as f, \
       open(os.path.join(tmp_path, "metrics.jsonl")) as g:
    assert f.read() == g.read()
  ckpt = formats.Checkpointer(os.path.join(workdir, "checkpoints"))
  _, _, original_data = ckpt.restore(abstract)
  ckpt.close()
  assert data_state == original_data


def test_resumed_run_draws_the_next_batch(packed, tmp_path):
  """Step 3 of the unpacked run and of the original, both resumed from step 2: the same batch
  through nearly the same parameters, so nearly the same loss (Adam's first moment and the
  rounding change only the update after it)."""
  config, workdir, _, path = packed
  portable.restore(path, str(tmp_path))
  longer = tiny_training.config({"data.synthetic_photometry": False, "num_train_steps": 3})
  train_loop.train_and_evaluate(longer, str(tmp_path))
  train_loop.train_and_evaluate(longer, workdir)
  last = lambda d: json.loads(open(os.path.join(d, "metrics.jsonl")).read().splitlines()[-1])
  ours, theirs = last(tmp_path), last(workdir)
  assert ours["step"] == theirs["step"] == 3
  np.testing.assert_allclose(ours["loss"], theirs["loss"], rtol=1e-3)
  assert config.num_train_steps == 2


def test_restore_leaves_a_workdir_with_checkpoints_alone(packed):
  _, workdir, _, path = packed
  before = sorted(os.listdir(os.path.join(workdir, "checkpoints")))
  with pytest.raises(FileExistsError, match="holds checkpoints already"):
    portable.restore(path, workdir)
  assert sorted(os.listdir(os.path.join(workdir, "checkpoints"))) == before


def test_a_file_of_another_kind_is_named(tmp_path):
  path = str(tmp_path / "weights.npz")
  np.savez(path, kernel=np.zeros(3))
  with pytest.raises(ValueError, match="weights.npz is not a portable training state"):
    portable.restore(path, str(tmp_path / "new"))
