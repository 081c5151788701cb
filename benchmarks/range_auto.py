"""`--max_disp auto` and `--scale auto` on procedural pairs rendered at several disparity ranges.

  PYTHONPATH=. python benchmarks/range_auto.py [--checkpoint=WEIGHTS] [--ranges=48,96,160] \
      [--pairs=2] [--height=368] [--width=640] [--out=benchmarks/results/range_auto.md]

Each pair is `synthetic.generate` (photometry off; the first --pairs indices of the train
style at seed 1 and of the out-of-style at seed 3) rendered with disparities in
[0, range). Every pair runs four ways with the same weights (default: the shipped ones, trained
at max_disp 64): at the weights' range (srh-predict's default), at the full true range
(4 * ceil(range / 4): the reference the other rows are measured against), at `max_disp="auto"`
(`geometry.estimate_max_disp`, at least the weights' range) and at `max_disp="auto",
scale="auto"` (downscaled to the weights' range where the found range is over
`inference.AUTO_SCALE_SLACK` times it). The table gives, per range and way, the mean max_disp
used, the share of pixels whose true disparity lies beyond it, the EPE (px, all pixels) and the
seconds per pair on this machine (compilation excluded: each max_disp and size is run once
before it is timed). Prints the table and writes --out.
"""

import argparse
import math
import os
import time

import numpy as np

from benchmarks import common
from srh_jax.checkpoints import formats
from srh_jax.checkpoints import pretrained
from srh_jax.data import synthetic
from srh_jax import inference

WAYS = ("weights' range", "full range", "auto", "auto + scale auto")


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--checkpoint", default=str(pretrained.WEIGHTS))
  parser.add_argument("--ranges", type=common.csv(int), default="48,96,160")
  parser.add_argument("--pairs", type=int, default=2, help="pairs per style and range")
  parser.add_argument("--height", type=int, default=368)
  parser.add_argument("--width", type=int, default=640)
  parser.add_argument("--out", default="benchmarks/results/range_auto.md")
  args = parser.parse_args(argv)
  variables, model_config = formats.load_variables(args.checkpoint)
  trained = model_config["max_disp"]
  options = dict(formats.model_options(model_config), regression="streaming",
                 trained_max_disp=trained)
  rows = []
  for top in args.ranges:
    results = {way: [] for way in WAYS}
    for style, seed in (("train", 1), ("out_of_style", 3)):
      for index in range(args.pairs):
        pair = synthetic.generate(seed, index, args.height, args.width, top, style=style,
                                  photometry_effects=False)
        left, right, gt = pair["left"], pair["right"], pair["disparity"]
        full = 4 * math.ceil(top / 4)
        settings = {WAYS[0]: (trained, 1.0), WAYS[1]: (full, 1.0), WAYS[2]: ("auto", 1.0),
                    WAYS[3]: ("auto", "auto")}
        for way, (max_disp, scale) in settings.items():
          used, scales = inference.choose_range(left[None], right[None], max_disp, scale, trained)
          inference.predict(variables, left, right, max_disp=used, scale=scales, **options)
          start = time.perf_counter()
          disparity = inference.predict(variables, left, right, max_disp=max_disp, scale=scale,
                                        **options)
          seconds = time.perf_counter() - start
          results[way].append((used, scales[0], float(np.mean(gt > used)),
                               float(np.abs(disparity - gt).mean()), seconds))
    for way in WAYS:
      used, scale, beyond, epe, seconds = np.mean(results[way], axis=0)
      rows.append(f"| {top} | {way} | {used:.0f} | {scale:.2f} | {100 * beyond:.1f} | {epe:.2f} "
                  f"| {seconds:.1f} |")
      print(rows[-1], flush=True)
  machine = common.machine()
  table = "\n".join([
      common.report_header("benchmarks/range_auto.py", argv), "",
      f"{2 * args.pairs} procedural pairs per range, {args.width}x{args.height}, photometry "
      f"off, {os.path.relpath(args.checkpoint)} (trained at max_disp {trained}); "
      f"{machine['cpu']}, {machine['cores']} cores, load average "
      f"{common.load_average()[0]:.1f} at the end (a training run shares the CPU)", "",
      "| true range (px) | max_disp | mean max_disp | mean scale | gt beyond max_disp (%) | "
      "EPE (px) | s / pair |",
      "|---:|---|---:|---:|---:|---:|---:|", *rows, ""])
  with open(args.out, "w") as f:
    f.write(table + "\n")
  print(table)


if __name__ == "__main__":
  main()
