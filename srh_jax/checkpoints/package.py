"""Packages a training run's weights as a weights file (`srh_jax.checkpoints.pretrained`'s format).

  python -m srh_jax.checkpoints.package --checkpoint RUN_WORKDIR [--out FILE.npz] [--note TEXT]

The default --out is the file the package ships (srh_jax/checkpoints/weights/srhnet_synthetic.npz); the
provenance records the checkpoint, its step, the packaging time and the run's config.
"""

import argparse
import datetime
import os

from srh_jax.checkpoints import formats
from srh_jax.checkpoints import pretrained


def main(argv=None):
  """Packages a training run's variables as a weights file."""
  parser = argparse.ArgumentParser(description="Package a training checkpoint's weights.")
  parser.add_argument("--checkpoint", required=True,
                      help="a training workdir (its latest step) or one step's folder")
  parser.add_argument("--out", default=str(pretrained.WEIGHTS), help="the .npz file to write")
  parser.add_argument("--note", default="", help="free text kept in the provenance")
  args = parser.parse_args(argv)
  variables, model_config = formats.load_variables(args.checkpoint)
  config = formats.load_config(args.checkpoint)
  provenance = {
      "checkpoint": os.path.abspath(args.checkpoint),
      "step": formats.training_step(args.checkpoint),
      "packaged": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
      "config": config,
      "note": args.note,
  }
  pretrained.save(args.out, variables, model_config, provenance)
  print(f"wrote {args.out} ({os.path.getsize(args.out) / 2**20:.1f} MiB), step "
        f"{provenance['step']}")


if __name__ == "__main__":
  main()
