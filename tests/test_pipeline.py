"""Tests for srh_jax.data.pipeline: batches, shuffling and exact resumption."""

import cv2
import numpy as np
import pytest

from configs import default
from srh_jax.data import datasets
from srh_jax.data import pipeline
from srh_jax.data import synthetic


class _IndexedDataset:
  """Sample i has constant disparity i, so batches reveal which samples they hold."""

  def __init__(self, length):
    self.length = length

  def __len__(self):
    return self.length

  def __getitem__(self, index):
    rng = np.random.default_rng(index)
    return {
        "left": rng.integers(0, 256, (20, 24, 3), dtype=np.uint8),
        "right": rng.integers(0, 256, (20, 24, 3), dtype=np.uint8),
        "disparity": np.full((20, 24), float(index), np.float32),
        "valid": np.ones((20, 24), bool),
        "name": str(index),
    }


def _all_augmentations():
  config = default.get_config().data.augment
  config.update(photometric=True, occlusion=True, scaling=True)
  return config


def _assert_batches_equal(a, b):
  assert a.keys() == b.keys()
  for key in a:
    np.testing.assert_array_equal(a[key], b[key])


def test_batch_shapes_dtypes_and_standardisation():
  dataset = synthetic.SyntheticDataset(seed=0, length=4, height=32, width=48, max_disp=16)
  it = pipeline.make_train_iterator(dataset,
                                    batch_size=2,
                                    crop_size=(24, 32),
                                    seed=1,
                                    augment=default.get_config().data.augment,
                                    num_workers=0,
                                    max_disp=8)
  batch = next(it)
  assert set(batch) == {"left", "right", "disparity", "valid"}
  assert batch["left"].shape == batch["right"].shape == (2, 24, 32, 3)
  assert batch["left"].dtype == np.float32 and batch["valid"].dtype == bool
  assert batch["disparity"].shape == batch["valid"].shape == (2, 24, 32)
  np.testing.assert_allclose(batch["left"].mean(axis=(1, 2)), 0, atol=1e-4)
  np.testing.assert_allclose(batch["right"].std(axis=(1, 2)), 1, atol=1e-3)
  # Ground truth at or beyond max_disp is invalid and zeroed.
  assert (batch["disparity"][batch["valid"]] < 8).all()
  assert (batch["disparity"][~batch["valid"]] == 0).all()


def test_every_epoch_is_a_new_permutation():
  it = pipeline.make_train_iterator(_IndexedDataset(6),
                                    batch_size=2,
                                    crop_size=(16, 16),
                                    seed=3,
                                    augment=default.get_config().data.augment,
                                    num_workers=0,
                                    max_disp=100)
  order = [int(i) for _ in range(6) for i in next(it)["disparity"][:, 0, 0]]
  assert sorted(order[:6]) == sorted(order[6:]) == list(range(6))
  assert order[:6] != order[6:]


@pytest.mark.parametrize("num_workers", [0, 1])
def test_restoring_the_state_gives_the_same_next_batches(num_workers):
  dataset = synthetic.SyntheticDataset(seed=0, length=5, height=32, width=48, max_disp=16)
  kwargs = dict(batch_size=2,
                crop_size=(24, 32),
                seed=7,
                augment=_all_augmentations(),
                num_workers=num_workers,
                max_disp=16)
  it = pipeline.make_train_iterator(dataset, **kwargs)
  for _ in range(3):  # past the first epoch boundary (5 samples)
    next(it)
  state = it.get_state()
  expected = [next(it) for _ in range(2)]
  resumed = pipeline.make_train_iterator(dataset, **kwargs)
  pipeline.restore(resumed, state, dataset)
  for want in expected:
    _assert_batches_equal(next(resumed), want)
  if num_workers == 0:
    # A fresh iterator starts elsewhere, so the check above is not vacuous.
    assert not np.array_equal(
        next(pipeline.make_train_iterator(dataset, **kwargs))["left"], expected[0]["left"])


def test_a_state_saved_on_other_data_goes_on_at_its_position(caplog):
  """The generator's options changed between a checkpoint and its resume: the same positions
  of the sample order, drawn from the new data; a changed sample order is still refused."""
  old = synthetic.SyntheticDataset(seed=0, length=5, height=32, width=48, max_disp=16)
  new = synthetic.SyntheticDataset(seed=0, length=5, height=32, width=48, max_disp=16,
                                   small_objects=3)
  kwargs = dict(batch_size=1, crop_size=(32, 48), seed=7, augment=_all_augmentations(),
                num_workers=0, max_disp=16)
  it = pipeline.make_train_iterator(old, **kwargs)
  for _ in range(3):
    next(it)
  state = it.get_state()
  # Which records come next: the sample order's positions 3 and 4, i.e. these of the new data.
  order = pipeline.make_train_iterator(new, **kwargs)
  expected = [next(order) for _ in range(5)][3:]
  resumed = pipeline.make_train_iterator(new, **kwargs)
  with pytest.raises(ValueError, match="DataSource in checkpoint does not match"):
    resumed.set_state(state)  # grain's own check, which restore answers
  with caplog.at_level("WARNING"):
    pipeline.restore(resumed, state, new)
  assert "training goes on at its position" in caplog.text and "small_objects" in caplog.text
  for want in expected:
    _assert_batches_equal(next(resumed), want)
  reordered = pipeline.make_train_iterator(new, **{**kwargs, "seed": 8})
  with pytest.raises(ValueError, match="Sampler in checkpoint does not match"):
    pipeline.restore(reordered, state, new)


def test_augmentation_is_a_function_of_the_seed():
  dataset = synthetic.SyntheticDataset(seed=0, length=3, height=32, width=48, max_disp=16)
  kwargs = dict(batch_size=3,
                crop_size=(24, 32),
                augment=_all_augmentations(),
                num_workers=0,
                max_disp=16)
  a = next(pipeline.make_train_iterator(dataset, seed=5, **kwargs))
  b = next(pipeline.make_train_iterator(dataset, seed=5, **kwargs))
  c = next(pipeline.make_train_iterator(dataset, seed=6, **kwargs))
  _assert_batches_equal(a, b)
  assert not np.array_equal(a["left"], c["left"])


def test_empty_dataset_is_an_error():
  with pytest.raises(ValueError, match="dataset is empty"):
    pipeline.make_train_iterator([],
                                 batch_size=1,
                                 crop_size=(8, 8),
                                 seed=0,
                                 augment=default.get_config().data.augment)


def test_files_on_disk_through_the_pipeline(tmp_path):
  for sub in ("left", "right", "disparity"):
    (tmp_path / sub).mkdir()
  for i in range(3):
    image = np.random.default_rng(i).integers(0, 256, (12, 20, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "left" / f"{i}.png"), image)
    cv2.imwrite(str(tmp_path / "right" / f"{i}.png"), image)
    disparity = np.full((12, 20), 3.0, np.float32)
    disparity[0] = np.nan
    np.save(tmp_path / "disparity" / f"{i}.npy", disparity)
  config = default.get_config().data
  config.name, config.root = "folder", str(tmp_path)
  it = pipeline.make_train_iterator(datasets.build(config, "train"),
                                    batch_size=3,
                                    crop_size=(16, 24),
                                    seed=0,
                                    augment=config.augment,
                                    num_workers=0,
                                    max_disp=192)
  batch = next(it)
  assert batch["left"].shape == (3, 16, 24, 3)
  # 12x20 images padded to the 16x24 crop: only the 11x20 pixels with ground truth are valid.
  assert batch["valid"].sum(axis=(1, 2)).tolist() == [11 * 20] * 3
  np.testing.assert_array_equal(batch["disparity"][batch["valid"]], 3.0)
