"""Trains SRH-Net: a thin entry point around `srh_jax.train.loop.train_and_evaluate`.

  python train.py --config=configs/synthetic.py --workdir=/tmp/srh_synthetic
  python train.py --config=configs/sceneflow.py --workdir=runs/sceneflow \
      --config.data.root=/data/SceneFlow

With --config.distributed=True it is one of several processes (one per host; the launch
commands are in the README). Running again on the same workdir resumes from its latest
checkpoint. SIGINT or SIGTERM saves a checkpoint and exits with 128 + the signal's number
(130, 143), not 0. Other libraries' INFO logs (orbax, JAX) are off unless --verbosity=1 asks
for them.
"""

import sys

from absl import app
from absl import flags
from absl import logging
from ml_collections import config_flags

from srh_jax import logs
from srh_jax.train import loop as train_loop

_WORKDIR = flags.DEFINE_string("workdir", None, "Folder for checkpoints and logs.", required=True)
config_flags.DEFINE_config_file("config", "configs/synthetic.py", "Training configuration file.",
                                lock_config=True)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
  logs.quiet_libraries(__file__)
  try:
    train_loop.train_and_evaluate(flags.FLAGS.config, _WORKDIR.value)
  except train_loop.Interrupted as e:
    logging.warning("%s", e)
    sys.exit(e.exit_code)
  except (ValueError, OSError, FloatingPointError) as e:
    # A wrong config field, a missing or corrupt data file, a run that diverged: the message
    # names it and what to do, so it is one line (exit status 2, as for a wrong flag); the
    # traceback shows with --verbosity=1.
    logging.debug("Traceback of the error below", exc_info=True)
    print(f"train.py: error: {e}".replace("\n", " "), file=sys.stderr)
    sys.exit(2)


if __name__ == "__main__":
  app.run(main)
