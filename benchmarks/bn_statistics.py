"""Why validation lags training: a checkpoint scored with three kinds of BatchNorm statistics.

  PYTHONPATH=. python benchmarks/bn_statistics.py --checkpoint=RUN_WORKDIR [--split=val_ood] \
      [--num_images=16] [--batches=64] [--out=benchmarks/results/bn_statistics.md]

- running: the exponential moving averages stored in the checkpoint (what evaluation uses);
- precise: `srh_jax.bn_calibration.recalibrate` over --batches training crops of the run's own
  input pipeline (another seed), parameters frozen;
- per-image: each image normalised by its own batch statistics, as at batch 1 in training.

Prints a table (EPE and bad-2 pooled over pixels, gt < max_disp) and appends it to --out.
"""

import argparse
import datetime
import itertools
import sys

import jax
import ml_collections
import numpy as np

from srh_jax import bn_calibration
from srh_jax import checkpoints
from srh_jax import inference
from srh_jax import metrics
from srh_jax.data import datasets
from srh_jax.data import pipeline
from srh_jax.data import transforms
from srh_jax.models import srhnet


def _per_image_predictor(model, variables):
  """predict(left, right) with BatchNorm in training mode (each image's own statistics)."""
  apply = jax.jit(lambda v, l, r: model.apply(v, l, r, train=True, mutable=["batch_stats"])[0][-1])

  def predict(left, right):
    h, w = left.shape[:2]
    ph, pw = inference.padded_size(h, w)
    pad = ((0, 0), (ph - h, 0), (pw - w, 0), (0, 0))
    views = [np.pad(transforms.standardize(image[None]), pad) for image in (left, right)]
    return np.asarray(apply(variables, *views))[0, ph - h:, pw - w:]
  return predict


def _score(predict, dataset, num_images, max_disp):
  accumulator = metrics.Accumulator(max_disp=max_disp)
  for i in range(min(num_images, len(dataset))):
    sample = dataset[i]
    accumulator.update(predict(sample["left"], sample["right"]), sample["disparity"],
                       sample["valid"], nocc=sample.get("nocc"), name=sample["name"])
  return accumulator.pooled()


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--checkpoint", required=True, help="a training workdir")
  parser.add_argument("--split", default="val_ood")
  parser.add_argument("--num_images", type=int, default=16)
  parser.add_argument("--batches", type=int, default=64)
  parser.add_argument("--out", default="")
  args = parser.parse_args(argv)

  config = ml_collections.ConfigDict(checkpoints.load_config(args.checkpoint))
  variables, _ = checkpoints.load_variables(args.checkpoint)
  step = checkpoints.training_step(args.checkpoint)
  max_disp = config.max_disp
  model = srhnet.SRHNet(max_disp=max_disp, **config.model)
  dataset = datasets.build(config.data, args.split)
  crops = pipeline.make_train_iterator(
      datasets.build(config.data, config.train_split), batch_size=config.batch_size,
      crop_size=tuple(config.crop_size), seed=config.seed + 1000, augment=config.data.augment,
      max_disp=max_disp)
  batches = ((b["left"], b["right"]) for b in itertools.islice(crops, args.batches))
  precise = bn_calibration.recalibrate(model, variables, batches)

  predictors = {
      "running": lambda l, r: inference.predict(variables, l, r, max_disp=max_disp, **config.model),
      f"precise ({args.batches} crops)":
          lambda l, r: inference.predict(precise, l, r, max_disp=max_disp, **config.model),
      "per-image": _per_image_predictor(model, variables),
  }
  lines = [f"{datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC, "
           f"`{' '.join(['python', 'benchmarks/bn_statistics.py'] + (argv or sys.argv[1:]))}`",
           "", f"checkpoint step {step}, {config.data.name}/{args.split}, {args.num_images} "
           f"images, max_disp {max_disp}, pooled over pixels", "",
           "| BatchNorm statistics | EPE (px) | bad-2 (%) |", "|---|---:|---:|"]
  for name, predict in predictors.items():
    result = _score(predict, dataset, args.num_images, max_disp)
    lines.append(f"| {name} | {result['epe']:.3f} | {result['bad2']:.2f} |")
    print(lines[-1], flush=True)
  if args.out:
    with open(args.out, "a") as f:
      f.write("\n".join(lines) + "\n\n")


if __name__ == "__main__":
  main()
