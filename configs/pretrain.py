"""Pretraining on procedural stereo for a 2-core CPU: the recipe behind the shipped weights.

  python train.py --config=configs/pretrain.py --workdir=$HOME/srh_runs/pretrain

Every pair is new (srh_jax.data.synthetic, style "train": bundled photographs and procedural
textures on receding ground planes, walls, slanted and curved objects, thin structures and
holes, with view-dependent photometry). Crops of 256x384 at D = 96 keep a step within a few
seconds in bfloat16 on 2 cores while covering the disparities of real use; the recurrent
weights are shared over disparity, so a larger test-time max_disp runs too. Validation runs on
the out-of-style split (photographs, textures and layouts that training never sees), the proxy
for transfer to real cameras. The run resumes exactly from its workdir (keep it outside the
work tree); stop and restart it as often as needed.
"""

from configs import default

# Optimizer steps of the whole recipe, and the step after which the learning rate drops.
TRAIN_STEPS = 8000
LR_DROP_STEP = 6800
PAIRS = 100_000  # distinct training pairs (one epoch); more than the run draws


def get_config():
  """Returns the pretraining ConfigDict."""
  config = default.get_config()
  config.data.name = "synthetic"
  config.data.synthetic_length = PAIRS
  config.data.synthetic_val_length = 16
  config.data.synthetic_height = 320
  config.data.synthetic_width = 448
  config.data.synthetic_max_disp = 96
  config.max_disp = 96
  config.crop_size = (256, 384)
  config.batch_size = 1
  # bfloat16 compute with float32 parameters, optimizer state, soft-argmin and loss.
  config.model.dtype = "bfloat16"
  config.model.remat = "none"  # memory allows it at this size; no recomputation
  config.model.remat_features = False
  config.train_split = "train"
  config.eval_split = "val_ood"
  config.num_train_steps = TRAIN_STEPS
  config.learning_rate = 1e-3
  config.lr_drop_epochs = (LR_DROP_STEP / PAIRS,)
  config.lr_drop_factor = 0.1
  config.log_every_steps = 20
  config.eval_every_steps = 250
  config.num_eval_images = 16
  config.num_eval_images_to_log = 2
  config.checkpoint_every_steps = 50
  config.keep_checkpoints = 2
  return config
