"""Throughput of the data path (synthetic generator, file reading, training pipeline) against the
training step, and a montage of synthetic pairs.

Prints and writes a markdown table of stereo pairs per second. Generator rows run on one core
(OpenCV limited to one thread) for each style of synthetic.py; pipeline rows use synthetic pairs
(so no dataset is needed) with the given worker counts and augmentations, timed after a warm-up
that covers worker start-up. The training step time to compare with is read from the speed
benchmark's result file (benchmarks/speed.py, batch 1 unless the file says otherwise), so the table
says how many pairs each step consumes per second of loading.

Run:
  python benchmarks/data_throughput.py                      # 256x512, max_disp 96
  python benchmarks/data_throughput.py --height=256 --width=576 --workers=0,2,4
  python benchmarks/data_throughput.py --montage=docs/synthetic_samples.png --pairs=0 --workers=
"""

import datetime
import gc
import json
import os
import sys
import tempfile
import time

from absl import app
from absl import flags
import cv2
import numpy as np

from configs import default
from srh_jax.data import datasets
from srh_jax.data import pipeline
from srh_jax.data import readers
from srh_jax.data import synthetic
from srh_jax import visualize

_HEIGHT = flags.DEFINE_integer("height", 256, "Pair height.")
_WIDTH = flags.DEFINE_integer("width", 512, "Pair width.")
_MAX_DISP = flags.DEFINE_integer("max_disp", 96, "Disparity range of the synthetic pairs.")
_PAIRS = flags.DEFINE_integer("pairs", 40, "Pairs timed per generator / reader row (0: none).")
_BATCHES = flags.DEFINE_integer("batches", 10, "Batches timed per pipeline row (after warm-up).")
_BATCH_SIZE = flags.DEFINE_integer("batch_size", 4, "Pipeline batch size.")
_WORKERS = flags.DEFINE_list("workers", ["0", "2"], "Pipeline worker counts to time.")
_STEP_RESULTS = flags.DEFINE_string(
    "step_results", "benchmarks/results/speed_train_streaming.json",
    "benchmarks/speed.py result file with the training step time to compare with ('' for none).")
_OUTPUT = flags.DEFINE_string("output", "benchmarks/results/data_throughput.md",
                              "Markdown file for the table ('' for none).")
_MONTAGE = flags.DEFINE_string(
    "montage", "", "PNG path for a montage of train and out-of-style pairs ('' for none).")
_MONTAGE_PAIRS = flags.DEFINE_integer("montage_pairs", 8, "Pairs per style in the montage.")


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
      readers.write_pfm(os.path.join(root, "disparity", f"{i:04d}.pfm"), sample["disparity"])
    config = default.get_config().data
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


def _step_rate(path):
  """(pairs per second the training step consumes, description) from a speed.py result file."""
  with open(path) as f:
    results = json.load(f)
  row = next(r for r in results["rows"] if r["mode"] == "train")
  batch = row.get("batch", 1)
  description = (f"training step {row['wall_s']:.1f} s for batch {batch} at {row['size']}, "
                 f"max_disp {row['max_disp']} ({path}, {results['date']})")
  return batch / row["wall_s"], description


def _montage(path, height, width, max_disp, pairs):
  """Writes rows of (left, right, colourised disparity): `pairs` train pairs, then out-of-style."""
  rows = []
  for style in synthetic.STYLES:
    for index in range(pairs):
      sample = synthetic.generate(0, index, height, width, max_disp, style=style)
      rows.append(
          np.concatenate([
              sample["left"], sample["right"],
              visualize.colorize_disparity(sample["disparity"], vmin=0, vmax=max_disp)
          ], 1))
  # Half size keeps the file small; the scenes are rendered at the benchmark's size.
  montage = cv2.resize(np.concatenate(rows, 0), None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
  visualize.write_png(path, montage)
  print(f"Wrote {path}: {pairs} train then {pairs} out-of-style pairs (left, right, disparity) "
        f"at {height}x{width}, shown at half size")


def main(argv):
  del argv
  height, width, max_disp = _HEIGHT.value, _WIDTH.value, _MAX_DISP.value
  cv2.setNumThreads(1)
  if _MONTAGE.value:
    _montage(_MONTAGE.value, height, width, max_disp, _MONTAGE_PAIRS.value)
  rows = []
  if _PAIRS.value > 0:
    for style in synthetic.STYLES:
      rate, cpu = _time_pairs(
          lambda i, s=style: synthetic.generate(0, i, height, width, max_disp, style=s),
          _PAIRS.value)
      rows.append((f"synthetic.generate style={style}, 1 core", rate, f"{cpu:.1f} CPU ms/pair"))
    rate, cpu = _time_pairs(
        lambda i: synthetic.generate(0, i, height, width, max_disp, integer_disparity=True,
                                     photometry_effects=False), _PAIRS.value)
    rows.append(("synthetic.generate integer, no photometry, 1 core", rate,
                 f"{cpu:.1f} CPU ms/pair"))
    rate, cpu = _reader_row(height, width, _PAIRS.value)
    rows.append(("read PNG pair + PFM (StereoDataset[i]), 1 core", rate, f"{cpu:.1f} CPU ms/pair"))

  dataset = synthetic.SyntheticDataset(seed=0,
                                       length=10_000,
                                       height=height,
                                       width=width,
                                       max_disp=max_disp)
  release = default.get_config().data.augment
  strong = default.get_config().data.augment
  strong.update(photometric=True, occlusion=True, scaling=True)
  for augment_name, augment in (("crop only", release), ("all augmentations", strong)):
    for workers in (int(w) for w in _WORKERS.value):
      rate, cpu = _pipeline_row(dataset, augment, workers)
      notes = f"batch {_BATCH_SIZE.value}, {os.cpu_count()} CPUs"
      if workers == 0:
        notes += f", {cpu:.1f} CPU ms/pair"
      rows.append((f"pipeline on synthetic, {augment_name}, {workers} workers", rate, notes))
  if not rows:
    return

  lines = [
      f"{datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC, "
      f"`python {' '.join(sys.argv)}`", "",
      f"Data throughput at {height}x{width} (max_disp {max_disp}); load average "
      f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs (wall rates fall on a busy machine).",
      ""
  ]
  step = None
  if _STEP_RESULTS.value:
    step, description = _step_rate(_STEP_RESULTS.value)
    lines += [f"Compared with the {description}: it consumes {step:.2f} pairs/s.", ""]
  lines += [
      "| what | pairs/s | x training step's need | notes |", "|---|---:|---:|---|"
  ]
  for name, rate, notes in rows:
    ratio = f"{rate / step:.0f}x" if step else ""
    lines.append(f"| {name} | {rate:.1f} | {ratio} | {notes} |")
  text = "\n".join(lines) + "\n"
  print("\n" + text)
  if _OUTPUT.value:
    with open(_OUTPUT.value, "w") as f:
      f.write(text)


if __name__ == "__main__":
  app.run(main)
