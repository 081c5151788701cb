"""KITTI 2015 fine-tuning from a Scene Flow checkpoint (config.init_checkpoint, set on the
command line): 800 epochs, lr 1e-3, 1e-4 after epoch 400; the rest is configs/default.py's.

  python train.py --config=configs/kitti2015.py --workdir=runs/kitti2015 \
      --config.data.root=/data/kitti2015 --config.init_checkpoint=runs/sceneflow/checkpoints

Trains on the 180 training pairs outside the 20-image validation split (`folders.KITTI2015_VAL`,
fixed so that runs compare) and evaluates on those 20 (D1 pooled over pixels, the KITTI
convention).
"""

from configs import default


def get_config():
  """Returns the KITTI 2015 fine-tuning ConfigDict."""
  config = default.get_config()
  config.data.name = "kitti2015"
  config.eval_split = "val"
  config.num_epochs = 800
  config.lr_drop_epochs = (400,)
  config.eval_every_steps = 6000
  config.num_eval_images = -1
  config.checkpoint_every_steps = 6000
  return config
