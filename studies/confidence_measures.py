"""Which confidence measure ranks errors best: sparsification of EPE on held-out pairs.

  PYTHONPATH=. python studies/confidence_measures.py --checkpoint=RUN_WORKDIR \
      [--split=val_ood] [--num_images=16] [--out=studies/results/confidence_measures.md]

For each measure of `regression.CONFIDENCE_MEASURES` (one forward pass gives all three), and a
random confidence for reference: the sparsification curve of EPE (pixels removed least
confident first, fractions 0 .. 0.9), its area (lower is better) beside the oracle's (largest
errors removed first), and the EPE of the 50 % most confident pixels over the EPE of all. Also
the left-right check at --lr_threshold (`inference.right_disparity`, `geometry.lr_consistency`):
the EPE of the pixels it keeps and drops. Pooled over the valid pixels with gt < max_disp of
the split's first --num_images pairs, at the checkpoint's training max_disp. Prints a table and
appends it to --out; --figure writes the first pair's disparity, the best measure's confidence
and the left-right mask side by side (`visualize.reliability_figure`).
"""

import argparse
import os
import sys

import ml_collections
import numpy as np

from benchmarks import common
from srh_jax.checkpoints import formats
from srh_jax.data import datasets
from srh_jax.evaluation import metrics
from srh_jax import geometry
from srh_jax import inference
from srh_jax.models import regression
from srh_jax import visualize


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--checkpoint", required=True,
                      help="a training workdir, its checkpoints folder or one step's folder "
                      "(read only)")
  parser.add_argument("--split", default="val_ood")
  parser.add_argument("--num_images", type=int, default=16)
  parser.add_argument("--lr_threshold", type=float, default=1.0)
  parser.add_argument("--out", default="studies/results/confidence_measures.md")
  parser.add_argument("--figure", default="", help="PNG of the first pair (docs/...)")
  args = parser.parse_args(argv)

  # The newest step, named explicitly: a running training may save (and delete) meanwhile.
  step = formats.training_step(args.checkpoint)
  step_dir = next(d for d in (args.checkpoint, os.path.join(args.checkpoint, str(step)),
                              os.path.join(args.checkpoint, "checkpoints", str(step)))
                  if os.path.basename(os.path.normpath(d)) == str(step) and os.path.isdir(d))
  config = ml_collections.ConfigDict(formats.load_config(step_dir))
  variables, _ = formats.load_variables(step_dir)
  max_disp = config.max_disp
  # One compiled function serves both views (the right one is the mirrored pair).
  options = dict(max_disp=max_disp, confidence="all", **config.model)
  dataset = datasets.build(config.data, args.split)
  names = regression.CONFIDENCE_MEASURES + ("random (reference)",)
  accumulators = {name: metrics.Accumulator(max_disp=max_disp) for name in names}
  rng = np.random.default_rng(0)
  first = None
  num_images = min(args.num_images, len(dataset))
  for i in range(num_images):
    sample = dataset[i]
    left, right = sample["left"], sample["right"]
    disparity, measures = inference.predict(variables, left, right, **options)
    measures["random (reference)"] = rng.random(disparity.shape)
    d_right, _ = inference.right_disparity(variables, left, right, **options)
    agree = geometry.lr_consistency(disparity, d_right, args.lr_threshold)
    if first is None:
      first = (sample["name"], left, disparity, measures, agree)
    for name in names:
      accumulators[name].update(disparity, sample["disparity"], sample["valid"],
                                confidence=measures[name], lr_consistent=agree)
    print(f"{i + 1}/{num_images} {sample['name']}", file=sys.stderr, flush=True)

  epe = accumulators[names[0]].pooled()["epe"]
  lr = accumulators[names[0]].reliability()["lr_check"]
  lines = [common.report_header("studies/confidence_measures.py", argv),
           "", f"checkpoint step {step}, {config.data.name}/{args.split}, {num_images} pairs, "
           f"max_disp {max_disp}, pooled over valid pixels with gt < {max_disp}; EPE of all "
           f"pixels {epe:.3f} px", "",
           "| confidence | sparsification AUC (px) | oracle AUC (px) | AUC / oracle | "
           "EPE of the 50 % most confident / EPE of all |", "|---|---:|---:|---:|---:|"]
  for name in names:
    sparse = accumulators[name].reliability()["sparsification"]
    lines.append(f"| {name} | {sparse['auc']:.3f} | {sparse['oracle_auc']:.3f} | "
                 f"{sparse['auc'] / sparse['oracle_auc']:.2f} | {sparse['epe_ratio_at_50']:.3f} |")
  lines += ["", f"Left-right check (threshold {args.lr_threshold:g} px): {lr['dropped']:.1f} % of "
            f"the pixels dropped; EPE kept {lr['epe_kept']:.3f} px, dropped "
            f"{lr['epe_dropped']:.3f} px, dropped / kept {lr['epe_ratio']:.2f}"]
  best = min(regression.CONFIDENCE_MEASURES,
             key=lambda name: accumulators[name].reliability()["sparsification"]["auc"])
  lines += ["", f"Lowest AUC: {best}"]
  print("\n".join(lines), flush=True)
  if args.figure:
    name, left, disparity, measures, agree = first
    visualize.reliability_figure(
        args.figure, left, disparity, measures[best], agree, max_disp,
        title=f"{config.data.name}/{args.split} {name}, checkpoint step {step}: confidence "
        f"'{best}', left-right check at {args.lr_threshold:g} px")
  common.append_report(args.out, lines)


if __name__ == "__main__":
  main()
