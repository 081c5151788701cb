"""The training input pipeline: grain shuffle, repeat, augment in worker processes, batch.

`make_train_iterator` returns grain's DataLoader iterator, whose `get_state()` / `set_state()`
capture the position exactly: every sample's augmentation is seeded from (seed, position in the
shuffled stream), so a run restored from a checkpoint sees the same next batch. The state is
small (JSON bytes); store it next to the model checkpoint (e.g. orbax's `grain.checkpoint` handler
or as raw bytes). grain refuses a state saved with a different `num_workers`, so resume with the
same number of workers.

Evaluation needs no pipeline: iterate the dataset directly and standardise each image with
`transforms.standardize`, the same function inference uses, e.g.
  for sample in dataset:
    left, right = transforms.standardize(sample["left"]), transforms.standardize(sample["right"])

Example:
  train = datasets.build(config.data, "train")
  it = pipeline.make_train_iterator(train, batch_size=4, crop_size=(256, 576), seed=0,
                                    augment=config.data.augment, num_workers=8, max_disp=192)
  batch = next(it)              # {"left": (4, 256, 576, 3) float32, ...}
  state = it.get_state()        # ... later: pipeline.restore(it, state, train)
"""

import json

from absl import logging
import grain
import numpy as np

from srh_jax.data import transforms


class TrainTransform(grain.transforms.RandomMap):
  """Augments, crops and standardises one sample (runs in the worker processes).

  Args:
    crop_size: (h, w) of the output.
    augment: mapping with the fields of the config's `data.augment` (configs/default.py).
    max_disp: pixels with ground truth >= max_disp are marked invalid (None keeps them).
  """

  def __init__(self, crop_size, augment, max_disp):
    self.crop_size = tuple(int(v) for v in crop_size)
    # A plain dict pickles cheaply into the workers.
    self.augment = augment.to_dict() if hasattr(augment, "to_dict") else dict(augment)
    self.max_disp = max_disp

  def random_map(self, element, rng):
    """Maps a dataset sample to a training example.

    Args:
      element: sample dict with "left", "right" uint8 (H, W, 3), "disparity" float32 (H, W),
        "valid" bool (H, W) (other keys are dropped).
      rng: np.random.Generator that grain seeds per sample.

    Returns:
      {"left", "right": float32 (h, w, 3) standardised; "disparity": float32 (h, w), 0 where
      invalid; "valid": bool (h, w), ground truth present, finite, in [0, max_disp)}.
    """
    sample = transforms.augment(element, self.crop_size, rng, self.augment)
    disparity = sample["disparity"]
    valid = sample["valid"] & np.isfinite(disparity) & (disparity >= 0)
    if self.max_disp is not None:
      valid &= disparity < self.max_disp
    return {
        "left": transforms.standardize(sample["left"]),
        "right": transforms.standardize(sample["right"]),
        "disparity": np.where(valid, disparity, 0).astype(np.float32),
        "valid": valid,
    }


def make_train_iterator(dataset,
                        *,
                        batch_size,
                        crop_size,
                        seed,
                        augment,
                        num_workers=0,
                        max_disp=None,
                        shard_options=None,
                        prefetch_per_worker=2,
                        read_threads=2):
  """An endless iterator of shuffled, augmented training batches.

  Every epoch is a fresh permutation of the dataset (seeded); incomplete final batches are
  dropped, so every batch has batch_size examples.

  Args:
    dataset: a sequence of samples (len / [i]), e.g. from `datasets.build`.
    batch_size: examples per batch (per process when sharded).
    crop_size: (h, w) of every example.
    seed: int in [0, 2**32): shuffling and augmentation seed.
    augment: ConfigDict / mapping with the fields of the config's `data.augment` (configs/default.py).
    num_workers: worker processes for loading and augmentation; 0 runs in this process.
    max_disp: ground truth >= max_disp is marked invalid (None: no limit).
    shard_options: grain.sharding.ShardOptions for multi-process training (e.g.
      grain.sharding.ShardByJaxProcess(drop_remainder=True)): each process reads every
      shard_count-th element of the one-process stream (offset shard_index); default: none.
    prefetch_per_worker: batches each worker prepares ahead.
    read_threads: threads per process reading samples (dataset[i]) ahead of the augmentation.

  Returns:
    grain DataLoader iterator yielding {"left", "right": float32 (B, h, w, 3) standardised,
    "disparity": float32 (B, h, w), "valid": bool (B, h, w)}, with get_state() / set_state().
  """
  if len(dataset) == 0:
    raise ValueError("make_train_iterator: the dataset is empty")
  if batch_size <= 0:
    raise ValueError(f"make_train_iterator: batch_size must be positive, got {batch_size}")
  shard_options = shard_options or grain.sharding.NoSharding()
  # The sampler stays global (one process's shuffled stream) and the loader takes every
  # shard_count-th element of it: process p then loads the rows that one process would put
  # at p, p + P, ... (the same records and augmentation seeds). Sharding the sampler as well
  # would shuffle each process's own slice of the records instead.
  sampler = grain.samplers.IndexSampler(num_records=len(dataset),
                                        shuffle=True,
                                        num_epochs=None,
                                        seed=int(seed))
  loader = grain.DataLoader(
      data_source=dataset,
      sampler=sampler,
      operations=[
          TrainTransform(crop_size, augment, max_disp),
          grain.transforms.Batch(batch_size=batch_size, drop_remainder=True)
      ],
      worker_count=num_workers,
      worker_buffer_size=prefetch_per_worker,
      shard_options=shard_options,
      # grain's default (16 threads, 500 samples ahead) would hold hundreds of full-size pairs.
      read_options=grain.ReadOptions(num_threads=read_threads, prefetch_buffer_size=2 * batch_size),
  )
  return iter(loader)


def restore(iterator, state, dataset):
  """Sets `iterator` (of `make_train_iterator` over `dataset`) to `state`, its get_state().

  A state names the data it was saved with (grain compares `repr(dataset)`). Where that is not
  `dataset`, because the generator's options or the files changed between a checkpoint and its
  resume, the iterator goes on at the saved position of the same sample order over the new data
  and a warning names both. Another sample order (number of samples, seed) or worker count is
  still refused, by grain.
  """
  fields = json.loads(state) if isinstance(state, (bytes, str)) else None
  if isinstance(fields, dict) and fields.get("data_source", repr(dataset)) != repr(dataset):
    logging.warning("The checkpoint's data iterator was saved on %s; training goes on at its "
                    "position of the same sample order on %s", fields["data_source"],
                    repr(dataset))
    fields["data_source"] = repr(dataset)
    state = json.dumps(fields, indent=4).encode()
  iterator.set_state(state)
