"""Test-time options of `srh_jax.predict` on procedural validation pairs: window and scale.

  PYTHONPATH=. python benchmarks/test_time.py [--checkpoint=WEIGHTS] [--config=pretrain] \
      [--split=val_ood] [--num_images=16] [--radii=0,4] [--scales=1,1.5,1+1.5] \
      [--out=benchmarks/results/test_time.md]

Radius 0 is the release's soft-argmin d = sum_k k p_k over the whole distribution p_k,
k = 0 .. D (regression="volume"). Radius r > 0 is regression="window": the soft-argmin over
|k - argmax_k p_k| <= r (`regression.window`, whose radius is `regression.WINDOW_RADIUS`; for
this script's other radii that constant is replaced for the pass). Scale s is
`predict(..., scale=s)`: the pair resized by s, the range D * s, the disparity resized back
and divided by s; s1+s2
is `scale=(s1, s2)`, each pixel from the factor whose distribution is narrowest. Every
(scale, radius) pair is scored on the same pairs with the same weights (default: the shipped
ones), pooled over the valid pixels with gt < D of the split's first --num_images pairs of
configs/CONFIG.py's data (pretrain's val draws the plain train style, campaign's val the
real-scale scene options), with the seconds per pair on this machine. Prints a table and
appends it to --out.
"""

import argparse
import contextlib
import datetime
import importlib
import os
import time

import numpy as np

from benchmarks import common
from srh_jax.checkpoints import formats
from srh_jax.checkpoints import pretrained
from srh_jax.data import datasets
from srh_jax.evaluation import metrics
from srh_jax import inference
from srh_jax.models import regression


@contextlib.contextmanager
def window_radius(radius):
  """`regression.WINDOW_RADIUS` set to radius for the passes inside the block (the model reads
  it when it is traced, so the compiled passes are dropped on the way in and out)."""
  original = regression.WINDOW_RADIUS
  regression.WINDOW_RADIUS = radius
  inference._jitted_apply.cache_clear()
  try:
    yield
  finally:
    regression.WINDOW_RADIUS = original
    inference._jitted_apply.cache_clear()


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--checkpoint", default=str(pretrained.WEIGHTS),
                      help="weights file, training workdir or step folder (default: shipped)")
  parser.add_argument("--config", default="pretrain", choices=("pretrain", "campaign"),
                      help="the configs/ module whose data splits are scored")
  parser.add_argument("--split", default="val_ood")
  parser.add_argument("--num_images", type=int, default=16)
  parser.add_argument("--radii", type=common.csv(int), default="0,4",
                      help="comma-separated window radii (px; 0: the whole distribution)")
  parser.add_argument("--scales", type=common.csv(lambda v: tuple(map(float, v.split("+")))),
                      default="1,1.5,1+1.5",
                      help="comma-separated test-time scales; s1+s2: several, picked per pixel")
  parser.add_argument("--out", default="benchmarks/results/test_time.md")
  args = parser.parse_args(argv)
  config = importlib.import_module(f"configs.{args.config}").get_config()
  config.data.synthetic_val_length = args.num_images  # pair i is the same at any length
  dataset = datasets.build(config.data, args.split)
  samples = [dataset[i] for i in range(args.num_images)]
  variables, model_config = formats.load_variables(args.checkpoint)
  gt = np.stack([s["disparity"] for s in samples])
  valid = np.stack([s["valid"] for s in samples])

  rows = []
  for scale in args.scales:
    for radius in args.radii:
      options = dict(formats.model_options(model_config),
                     regression="window" if radius else "volume")
      with window_radius(radius):
        inference.predict(variables, samples[0]["left"], samples[0]["right"],
                          max_disp=config.max_disp, scale=scale, **options)  # compiles
        start = time.perf_counter()
        pred = np.stack([inference.predict(variables, s["left"], s["right"],
                                           max_disp=config.max_disp, scale=scale, **options)
                         for s in samples])
        seconds = (time.perf_counter() - start) / len(samples)
      m = metrics.compute(pred, gt, valid, max_disp=config.max_disp)
      name = "whole (release)" if radius == 0 else f"+-{radius}"
      label = "+".join(f"{s:g}" for s in scale)
      rows.append(f"| {label} | {name} | {m['epe']:.3f} | {m['bad1']:.1f} | "
                  f"{m['bad2']:.1f} | {m['bad3']:.1f} | {seconds:.2f} |")
      print(rows[-1], flush=True)
  table = "\n".join([
      f"### {args.split} of configs/{args.config}.py, first {args.num_images} pairs, "
      f"{os.path.relpath(args.checkpoint)} "
      f"({datetime.date.today().isoformat()})", "",
      "| scale | window | EPE (px) | bad-1 (%) | bad-2 (%) | bad-3 (%) | s / pair |",
      "|---:|---|---:|---:|---:|---:|---:|", *rows, ""])
  with open(args.out, "a") as f:
    f.write(table + "\n")
  print(table)


if __name__ == "__main__":
  main()
