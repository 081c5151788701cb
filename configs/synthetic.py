"""Procedural synthetic stereo, sized to show learning on a 2-core CPU.

  python train.py --config=configs/synthetic.py --workdir=runs/synthetic

The smallest input the model takes (256x256 crops), batch 1 and D = 32 keep a step as cheap as
the model allows. Pairs are rendered on the fly (256x320, disparities below 32), every one new,
and 4 val pairs are evaluated at full resolution every 100 steps. At batch 1 the per-step loss
is noisy; means over 50 steps and the evaluations show the learning (a measured run:
docs/training.md, "The synthetic default").
"""

from configs import default


def get_config():
  """Returns the synthetic ConfigDict."""
  config = default.get_config()
  config.data.synthetic_height = 256
  config.data.synthetic_width = 320
  config.data.synthetic_max_disp = 32
  config.data.synthetic_val_length = 8
  config.eval_split = "val"
  config.max_disp = 32
  config.crop_size = (256, 256)
  config.batch_size = 1
  config.num_train_steps = 400
  config.log_every_steps = 5
  config.eval_every_steps = 100
  config.num_eval_images = 4
  config.num_eval_images_to_log = 2
  config.checkpoint_every_steps = 50
  return config
