"""Throughput of the data path: synthetic generator, file reading, and the training pipeline.

Prints a markdown table of stereo pairs per second. The generator row runs on one core (OpenCV
limited to one thread); pipeline rows use synthetic pairs (so no dataset is needed) with the given
worker counts and augmentations, timed after a warm-up that covers worker start-up.

Run:
  python benchmarks/data_throughput.py                      # 256x512, as the issue asks
  python benchmarks/data_throughput.py --height=256 --width=576 --workers=0,2,4
"""

import gc
import os
import tempfile
import time

from absl import app
from absl import flags
import cv2

from srh_jax.data import datasets
from srh_jax.data import io
from srh_jax.data import pipeline
from srh_jax.data import synthetic
from srh_jax.data import transforms

_HEIGHT = flags.DEFINE_integer("height", 256, "Pair height.")
_WIDTH = flags.DEFINE_integer("width", 512, "Pair width.")
_MAX_DISP = flags.DEFINE_integer("max_disp", 192, "Disparity range of the synthetic pairs.")
_PAIRS = flags.DEFINE_integer("pairs", 40, "Pairs timed per generator / reader row.")
_BATCHES = flags.DEFINE_integer("batches", 10, "Batches timed per pipeline row (after warm-up).")
_BATCH_SIZE = flags.DEFINE_integer("batch_size", 4, "Pipeline batch size.")
_WORKERS = flags.DEFINE_list("workers", ["0", "1", "2"], "Pipeline worker counts to time.")


def _time_pairs(fn, count):
  """(pairs per second of wall time, CPU ms per pair in this process) for count calls of fn(i)."""
  fn(0)
  wall, cpu = time.perf_counter(), time.process_time()
  for i in range(count):
    fn(i)
  wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
  return count / wall, 1000 * cpu / count


def _reader_row(height, width, count):
  """Reads Scene Flow style PNG + PFM pairs written to a temporary folder."""
  sample = synthetic.generate(0, 0, height, width, _MAX_DISP.value)
  with tempfile.TemporaryDirectory() as root:
    for sub in ("left", "right"):
      os.makedirs(os.path.join(root, sub))
    os.makedirs(os.path.join(root, "disparity"))
    for i in range(count):
      cv2.imwrite(os.path.join(root, "left", f"{i:04d}.png"), sample["left"][..., ::-1])
      cv2.imwrite(os.path.join(root, "right", f"{i:04d}.png"), sample["right"][..., ::-1])
      io.write_pfm(os.path.join(root, "disparity", f"{i:04d}.pfm"), sample["disparity"])
    config = datasets.default_data_config()
    config.name, config.root = "folder", root
    dataset = datasets.build(config, "train")
    return _time_pairs(lambda i: dataset[i % len(dataset)], count)


def _pipeline_row(dataset, augment, workers):
  it = pipeline.make_train_iterator(dataset,
                                    batch_size=_BATCH_SIZE.value,
                                    crop_size=(_HEIGHT.value, _WIDTH.value),
                                    seed=0,
                                    augment=augment,
                                    num_workers=workers,
                                    max_disp=_MAX_DISP.value)
  for _ in range(max(2, workers)):
    next(it)
  wall, cpu = time.perf_counter(), time.process_time()
  for _ in range(_BATCHES.value):
    next(it)
  pairs = _BATCHES.value * _BATCH_SIZE.value
  wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
  # Closing the workers here rather than at interpreter exit keeps grain's shutdown quiet.
  del it
  gc.collect()
  return pairs / wall, 1000 * cpu / pairs


def main(argv):
  del argv
  height, width = _HEIGHT.value, _WIDTH.value
  rows = []
  cv2.setNumThreads(1)
  rate, cpu = _time_pairs(lambda i: synthetic.generate(0, i, height, width, _MAX_DISP.value),
                          _PAIRS.value)
  rows.append(("synthetic.generate, 1 core", rate, f"{cpu:.1f} CPU ms/pair"))
  rate, cpu = _time_pairs(
      lambda i: synthetic.generate(0, i, height, width, _MAX_DISP.value, integer_disparity=True),
      _PAIRS.value)
  rows.append(("synthetic.generate integer_disparity, 1 core", rate, f"{cpu:.1f} CPU ms/pair"))
  rate, cpu = _reader_row(height, width, _PAIRS.value)
  rows.append(("read PNG pair + PFM (StereoDataset[i]), 1 core", rate, f"{cpu:.1f} CPU ms/pair"))

  dataset = synthetic.SyntheticDataset(seed=0,
                                       length=10_000,
                                       height=height,
                                       width=width,
                                       max_disp=_MAX_DISP.value)
  release = transforms.default_augment_config()
  strong = transforms.default_augment_config()
  strong.update(photometric=True, occlusion=True, scaling=True)
  for augment_name, augment in (("crop only", release), ("all augmentations", strong)):
    for workers in (int(w) for w in _WORKERS.value):
      rate, cpu = _pipeline_row(dataset, augment, workers)
      notes = f"batch {_BATCH_SIZE.value}, {os.cpu_count()} CPUs"
      if workers == 0:
        notes += f", {cpu:.1f} CPU ms/pair"
      rows.append((f"pipeline on synthetic, {augment_name}, {workers} workers", rate, notes))

  print(f"\nData throughput at {height}x{width} (max_disp {_MAX_DISP.value}); load average "
        f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs (wall rates fall on a busy machine)\n")
  print("| what | pairs/s | notes |")
  print("|---|---:|---|")
  for name, rate, notes in rows:
    print(f"| {name} | {rate:.1f} | {notes} |")


if __name__ == "__main__":
  app.run(main)
