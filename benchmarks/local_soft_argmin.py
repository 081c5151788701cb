"""A test-time probe: the soft-argmin over a window around each pixel's most probable disparity.

  PYTHONPATH=. python benchmarks/local_soft_argmin.py [--checkpoint=WEIGHTS] [--split=val_ood] \
      [--num_images=16] [--radii=1,2,4,8] [--out=benchmarks/results/local_soft_argmin.md]

The release regresses d = sum_k k p_k over the whole distribution p_k, k = 0 .. D. Where p has
two modes (a foreground and a background edge), that mean lies between them, far from both.
The windowed form takes k* = argmax_k p_k and d = sum_{|k - k*| <= r} k p_k / sum_{|k - k*| <= r}
p_k. This script scores both on the same pairs with the same weights (default: the shipped
ones): it runs the network with regression="volume" and, for each radius, replaces
`regression.volume` for that pass only. Pooled over the valid pixels with gt < max_disp of the
split's first --num_images pairs of configs/pretrain.py's data. Prints a table and appends it to
--out. Evaluation only: training still regresses over the whole distribution.
"""

import argparse
import contextlib
import datetime
import os

import jax.numpy as jnp
import numpy as np

from benchmarks import common
from configs import pretrain
from srh_jax import checkpoints
from srh_jax import inference
from srh_jax import metrics
from srh_jax import pretrained
from srh_jax.data import datasets
from srh_jax.models import regression


def windowed(radius):
  """`regression.volume` with the soft-argmin restricted to |k - argmax_k p_k| <= radius."""
  def volume(costs, max_disp, height, width):
    prob = jnp.exp(regression.log_prob(costs, max_disp, height, width))
    k = jnp.arange(max_disp + 1, dtype=costs.dtype)[None, :, None, None]
    window = (jnp.abs(k - jnp.argmax(prob, 1)[:, None]) <= radius).astype(prob.dtype)
    return jnp.sum(prob * window * k, 1) / jnp.sum(prob * window, 1)
  return volume


@contextlib.contextmanager
def regression_volume(fn):
  original = regression.volume
  regression.volume = fn
  inference._jitted_apply.cache_clear()
  try:
    yield
  finally:
    regression.volume = original
    inference._jitted_apply.cache_clear()


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--checkpoint", default=str(pretrained.WEIGHTS),
                      help="weights file, training workdir or step folder (default: shipped)")
  parser.add_argument("--split", default="val_ood")
  parser.add_argument("--num_images", type=int, default=16)
  parser.add_argument("--radii", type=common.csv(int), default="1,2,4,8",
                      help="comma-separated window radii (px)")
  parser.add_argument("--out", default="benchmarks/results/local_soft_argmin.md")
  args = parser.parse_args(argv)
  config = pretrain.get_config()
  config.data.synthetic_val_length = args.num_images  # pair i is the same at any length
  dataset = datasets.build(config.data, args.split)
  samples = [dataset[i] for i in range(args.num_images)]
  variables, model_config = checkpoints.load_variables(args.checkpoint)
  options = dict(checkpoints.model_options(model_config), regression="volume")
  gt = np.stack([s["disparity"] for s in samples])
  valid = np.stack([s["valid"] for s in samples])

  rows = []
  for radius in [None] + args.radii:
    with regression_volume(regression.volume if radius is None else windowed(radius)):
      pred = np.stack([inference.predict(variables, s["left"], s["right"],
                                         max_disp=config.max_disp, **options) for s in samples])
    m = metrics.compute(pred, gt, valid, max_disp=config.max_disp)
    name = "whole distribution (release)" if radius is None else f"window +-{radius}"
    rows.append(f"| {name} | {m['epe']:.3f} | {m['bad1']:.1f} | {m['bad2']:.1f} | "
                f"{m['bad3']:.1f} |")
    print(rows[-1], flush=True)
  table = "\n".join([
      f"### {args.split}, first {args.num_images} pairs, {os.path.relpath(args.checkpoint)} "
      f"({datetime.date.today().isoformat()})", "",
      "| soft-argmin | EPE (px) | bad-1 (%) | bad-2 (%) | bad-3 (%) |",
      "|---|---:|---:|---:|---:|", *rows, ""])
  with open(args.out, "a") as f:
    f.write(table + "\n")
  print(table)


if __name__ == "__main__":
  main()
