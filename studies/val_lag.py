"""Why validation lags training: one checkpoint, the same pairs, scored as training and as evaluation.

  PYTHONPATH=. python studies/val_lag.py --checkpoint=RUN_WORKDIR [--num_images=16] \
      [--out=studies/results/val_lag.md]

Training reports the EPE of its own batch: a random crop of a training pair, BatchNorm in
training mode (the crop's own statistics at batch 1), the last head. Evaluation scores whole
frames of another split with the running statistics. This script moves from one to the other a
factor at a time, on the same pairs and the same checkpoint:

- split: "train" pairs (indices from the end of the epoch, which a run of a few thousand steps
  has hardly drawn) against the evaluation split;
- view: the training crop (crop_size, a seeded random window of each frame) against the whole
  frame, and the whole frame's prediction scored on the crop's window only (same pixels as the
  crop, with the frame's context);
- statistics: per-image (training mode) against running (evaluation mode).

Each cell is the mean over pairs of the per-pair EPE (pixels with valid gt < max_disp), with its
standard error, and the pooled bad-2; differences between cells are paired (same pairs).
"""

import argparse

import jax
import ml_collections
import numpy as np

from benchmarks import common
from srh_jax.checkpoints import formats
from srh_jax.data import datasets
from srh_jax.data import transforms
from srh_jax.models import srhnet


def _predictors(model, variables):
  """{"per-image", "running"}: fn(left, right) on standardised (1, H, W, 3) -> (H, W)."""
  train = jax.jit(lambda l, r: model.apply(variables, l, r, train=True,
                                           mutable=["batch_stats"])[0][-1])
  running = jax.jit(lambda l, r: model.apply(variables, l, r))
  return {"per-image": lambda l, r: np.asarray(train(l, r))[0],
          "running": lambda l, r: np.asarray(running(l, r))[0]}


def _crop_window(shape, crop_size, rng):
  h, w = shape
  top, left = rng.integers(0, h - crop_size[0] + 1), rng.integers(0, w - crop_size[1] + 1)
  return slice(top, top + crop_size[0]), slice(left, left + crop_size[1])


def _cells(predictors, dataset, indices, crop_size, max_disp, seed):
  """{(view, statistics): list of (epe, bad2 count, pixel count) per pair}."""
  rng = np.random.default_rng(seed)
  cells = {}
  for index in indices:
    sample = dataset[int(index)]
    window = _crop_window(sample["disparity"].shape, crop_size, rng)
    left, right = (transforms.standardize(sample[k][None]) for k in ("left", "right"))
    mask = sample["valid"] & (sample["disparity"] < max_disp)
    for stats, predict in predictors.items():
      full = predict(left, right)
      crop = predict(left[:, window[0], window[1]], right[:, window[0], window[1]])
      views = {"crop": (crop, window), "frame": (full, (slice(None), slice(None))),
               "frame on crop window": (full[window], window)}
      for view, (prediction, pixels) in views.items():
        gt, valid = sample["disparity"][pixels], mask[pixels]
        error = np.abs(prediction - gt)[valid]
        cells.setdefault((view, stats), []).append(
            (float(error.mean()), int(np.sum(error > 2)), int(error.size)))
  return cells


def _row(split, view, stats, records):
  epes = np.array([r[0] for r in records])
  bad2 = 100 * sum(r[1] for r in records) / sum(r[2] for r in records)
  sem = epes.std(ddof=1) / np.sqrt(len(epes)) if len(epes) > 1 else float("nan")
  return f"| {split} | {view} | {stats} | {epes.mean():.2f} +- {sem:.2f} | {bad2:.1f} |"


def _paired(split, view, running, per_image):
  """The row of the paired difference running - per-image over the same pairs."""
  diff = np.array([a[0] - b[0] for a, b in zip(running, per_image)])
  sem = diff.std(ddof=1) / np.sqrt(len(diff)) if len(diff) > 1 else float("nan")
  return (f"| {split} | {view} | running - per-image, paired | {diff.mean():+.2f} +- {sem:.2f} "
          f"({np.sum(diff > 0)} of {len(diff)} pairs worse) | |")


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--checkpoint", required=True, help="a training workdir")
  parser.add_argument("--split", default="", help="evaluation split (default: the run's eval_split)")
  parser.add_argument("--num_images", type=int, default=16)
  parser.add_argument("--out", default="")
  args = parser.parse_args(argv)

  config = ml_collections.ConfigDict(formats.load_config(args.checkpoint))
  variables, _ = formats.load_variables(args.checkpoint)
  step = formats.training_step(args.checkpoint)
  model = srhnet.SRHNet(max_disp=config.max_disp,
                        **{**config.model, "batch_norm": "running"})
  predictors = _predictors(model, variables)
  eval_split = args.split or config.eval_split
  lines = [common.report_header("studies/val_lag.py", argv), "",
           f"checkpoint step {step}, {config.data.name}, {args.num_images} pairs a split, crop "
           f"{tuple(config.crop_size)}, max_disp {config.max_disp}; EPE: mean over pairs +- "
           "standard error; bad-2 pooled", "",
           "| split | view | BatchNorm statistics | EPE (px) | bad-2 (%) |",
           "|---|---|---|---:|---:|"]
  print("\n".join(lines), flush=True)
  for split in ("train", eval_split):
    dataset = datasets.build(config.data, split)
    n = min(args.num_images, len(dataset))
    indices = np.arange(len(dataset) - n, len(dataset)) if split == "train" else np.arange(n)
    cells = _cells(predictors, dataset, indices, tuple(config.crop_size), config.max_disp,
                   seed=config.seed + 7)
    for (view, stats), records in cells.items():
      lines.append(_row(split, view, stats, records))
      print(lines[-1], flush=True)
    for view in ("crop", "frame"):
      lines.append(_paired(split, view, cells[(view, "running")], cells[(view, "per-image")]))
      print(lines[-1], flush=True)
  common.append_report(args.out, lines)


if __name__ == "__main__":
  main()
