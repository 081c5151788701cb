"""A prediction on a held-out procedural pair beside StereoSGBM's, as the README's figure.

  PYTHONPATH=. python studies/prediction_figure.py [--checkpoint=WEIGHTS] [--split=val_ood] \
      [--index=0] [--out=docs/shipped_example.png]

The network (by default the weights shipped with the package, evaluated with the model fields
they record) and `baselines.sgbm` on pair --index of configs/pretrain.py's --split, at that
config's max_disp; each row gives the method's disparity, its EPE and bad-2 over the pair's
valid pixels with gt < max_disp (`metrics.compute`), and its error map. Prints the figures too.
"""

import argparse

from configs import pretrain
from srh_jax.checkpoints import formats
from srh_jax.checkpoints import pretrained
from srh_jax.data import datasets
from srh_jax.evaluation import baselines
from srh_jax.evaluation import metrics
from srh_jax import inference
from srh_jax import visualize


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--checkpoint", default=str(pretrained.WEIGHTS),
                      help="weights file, training workdir or step folder (default: shipped)")
  parser.add_argument("--split", default="val_ood")
  parser.add_argument("--index", type=int, default=0)
  parser.add_argument("--out", default="docs/shipped_example.png")
  args = parser.parse_args(argv)
  config = pretrain.get_config()
  sample = datasets.build(config.data, args.split)[args.index]
  variables, model_config = formats.load_variables(args.checkpoint)
  left, right, gt, valid = sample["left"], sample["right"], sample["disparity"], sample["valid"]
  methods = {
      "SRH-Net": inference.predict(variables, left, right, max_disp=config.max_disp,
                                   **formats.model_options(model_config)),
      "StereoSGBM": baselines.sgbm(left, right, max_disp=config.max_disp),
  }
  rows = {}
  for name, disparity in methods.items():
    scores = metrics.compute(disparity, gt, valid, max_disp=config.max_disp)
    rows[name] = (disparity, f"EPE {scores['epe']:.2f} px, bad-2 {scores['bad2']:.1f} %")
    print(f"{name}: {rows[name][1]}")
  visualize.comparison_figure(
      args.out, left, gt, valid, rows, config.max_disp,
      title=f"{config.data.name}/{args.split} pair {args.index} ({sample['name']})")
  print(f"wrote {args.out}")


if __name__ == "__main__":
  main()
