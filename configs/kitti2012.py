"""KITTI 2012 fine-tuning from a Scene Flow checkpoint: the KITTI 2015 recipe on KITTI 2012.

  python train.py --config=configs/kitti2012.py --workdir=runs/kitti2012 \
      --config.data.root=/data/kitti2012 --config.init_checkpoint=runs/sceneflow/checkpoints

Trains on the 180 training pairs outside the 14-image validation split (`folders.KITTI2012_VAL`,
fixed so that runs compare) and evaluates on those 14 (D1 pooled over pixels, the KITTI
convention).
"""

from configs import kitti2015


def get_config():
  """Returns the KITTI 2012 fine-tuning ConfigDict."""
  config = kitti2015.get_config()
  config.data.name = "kitti2012"
  return config
