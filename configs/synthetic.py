"""The embedded default: procedural synthetic stereo, sized to show learning on a 2-core CPU.

  python train.py --config=configs/synthetic.py --workdir=/tmp/srh_synthetic

The smallest input the model takes (256x256 crops), batch 1 and D = 32 keep a step as cheap as
the model allows, which on a 2-core CPU is still tens of seconds (the backward pass dominates).
Pairs are rendered on the fly (256x320, disparities below 32), every one new, and
evaluated at full resolution on the synthetic val split; at batch 1 the loss is noisy over the
first tens of steps. To see the optimisation work within minutes on a CPU, overfit one pair:

  python train.py --config=configs/synthetic.py --workdir=/tmp/srh_overfit \
      --config.data.synthetic_length=1 --config.data.synthetic_width=256 \
      --config.num_train_steps=8 --config.log_every_steps=1 --config.num_eval_images=0
"""

from configs import default


def get_config():
  """Returns the synthetic ConfigDict."""
  config = default.get_config()
  config.data.name = "synthetic"
  config.data.synthetic_height = 256
  config.data.synthetic_width = 320
  config.data.synthetic_max_disp = 32
  config.data.synthetic_val_length = 8
  config.train_split = "train"
  config.eval_split = "val"
  config.max_disp = 32
  config.crop_size = (256, 256)
  config.batch_size = 1
  config.num_train_steps = 200
  config.learning_rate = 1e-3
  config.log_every_steps = 5
  config.eval_every_steps = 50
  config.num_eval_images = 4
  config.num_eval_images_to_log = 2
  config.checkpoint_every_steps = 25
  return config
