"""Packages a training run's weights as a weights file (`srh_jax.checkpoints.pretrained`'s format).

  python -m srh_jax.checkpoints.package --checkpoint RUN_WORKDIR [--out FILE.npz] [--note TEXT]
  python -m srh_jax.checkpoints.package --checkpoint RUN/checkpoints/4000 \
      --checkpoint RUN/checkpoints/4250 ... [--out FILE.npz]

With several --checkpoint, the file holds their mean, parameter by parameter and BatchNorm
statistic by statistic (checkpoint averaging: the mean of a run's checkpoints along its last
steps at one learning rate sits nearer the centre of the region they wander in than any one of
them). The default --out is the file the package ships
(srh_jax/checkpoints/weights/srhnet_synthetic.npz); the provenance records the checkpoints,
their steps, the packaging time and the (last) run's config.
"""

import argparse
import datetime
import os

import jax
import numpy as np

from srh_jax.checkpoints import formats
from srh_jax.checkpoints import pretrained


def average_variables(paths):
  """The mean of the variables of several checkpoints of one model.

  Args:
    paths: checkpoints `formats.load_variables` reads (at least one): training checkpoints,
      variables checkpoints or weights files.

  Returns:
    (variables {"params", "batch_stats"}: float32 means, accumulated in float64, model_config).

  Raises:
    ValueError: the checkpoints belong to different models (model fields or variable shapes).
  """
  if not paths:
    raise ValueError("average_variables: no checkpoints given")
  first, model_config = formats.load_variables(paths[0])
  shapes = jax.tree.map(np.shape, first)
  total = jax.tree.map(lambda a: np.asarray(a, np.float64), first)
  for path in paths[1:]:
    variables, other_config = formats.load_variables(path)
    if other_config != model_config:
      raise ValueError(f"{path}: model fields {other_config}, but {paths[0]} has {model_config}; "
                       "only checkpoints of one model can be averaged")
    if jax.tree.map(np.shape, variables) != shapes:
      raise ValueError(f"{path}: its variables' names or shapes differ from {paths[0]}'s; only "
                       "checkpoints of one model can be averaged")
    total = jax.tree.map(lambda t, a: t + np.asarray(a, np.float64), total, variables)
  return jax.tree.map(lambda t: (t / len(paths)).astype(np.float32), total), model_config


def main(argv=None):
  """Packages a training run's variables (or the mean of several checkpoints') as a weights file."""
  parser = argparse.ArgumentParser(description="Package a training checkpoint's weights.")
  parser.add_argument("--checkpoint", required=True, action="append",
                      help="a training workdir (its latest step) or one step's folder; given "
                           "several times, their mean is packaged")
  parser.add_argument("--out", default=str(pretrained.WEIGHTS), help="the .npz file to write")
  parser.add_argument("--note", default="", help="free text kept in the provenance")
  args = parser.parse_args(argv)
  variables, model_config = average_variables(args.checkpoint)
  steps = [formats.training_step(path) for path in args.checkpoint]
  provenance = {
      "checkpoint": os.path.abspath(args.checkpoint[-1]),
      "step": steps[-1],
      "packaged": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
      "config": formats.load_config(args.checkpoint[-1]),
      "note": args.note,
  }
  if len(args.checkpoint) > 1:
    provenance["averaged"] = [{"checkpoint": os.path.abspath(path), "step": step}
                              for path, step in zip(args.checkpoint, steps)]
  pretrained.save(args.out, variables, model_config, provenance)
  averaged = f", the mean of steps {steps}" if len(steps) > 1 else ""
  print(f"wrote {args.out} ({os.path.getsize(args.out) / 2**20:.1f} MiB), step "
        f"{provenance['step']}{averaged}")


if __name__ == "__main__":
  main()
