"""Pretraining on procedural stereo for a 2-core CPU: the recipe behind the shipped weights.

  python train.py --config=configs/pretrain.py --workdir=$HOME/srh_runs/pretrain

Every pair is new (srh_jax.data.synthetic, style "train": bundled photographs and procedural
textures on receding ground planes, walls, slanted and curved objects, thin structures and
holes, with view-dependent photometry). The smallest crop the model takes (256x256) at D = 64
buys the most steps of a CPU budget; the recurrent weights are shared over disparity, so a
larger test-time max_disp runs too. Float32: bfloat16 pays off only on CPUs with AMX; on
CPUs without it a bfloat16 step is slower (docs/training.md, "The recipe"). Validation runs on the
in-style val split and on the out-of-style val_ood split (photographs, textures and layouts that training never sees), the
proxy for transfer to real cameras. The run resumes exactly from its workdir (keep it outside
the work tree); stop and restart it as often as needed.
"""

from configs import default

# Optimizer steps of the whole recipe, and the steps after which the learning rate drops
# tenfold (1e-3, 1e-4, 1e-5). The first drop comes where val_ood bad-2 stops improving at 1e-3
# (flat within 1.3 points over steps 2750-3500; docs/training.md, "The weights' history").
TRAIN_STEPS = 7000
LR_DROP_STEPS = (3750, 6000)
PAIRS = 100_000  # distinct training pairs (one epoch); more than the run draws


def get_config():
  """Returns the pretraining ConfigDict."""
  config = default.get_config()
  config.data.name = "synthetic"
  config.data.synthetic_length = PAIRS
  config.data.synthetic_val_length = 16
  config.data.synthetic_height = 288
  config.data.synthetic_width = 352
  config.data.synthetic_max_disp = 64
  config.max_disp = 64
  config.crop_size = (256, 256)
  config.batch_size = 1
  config.model.dtype = "float32"
  config.model.remat = "step"
  config.model.remat_features = False
  # At batch 1 each view's BatchNorm statistics are its own: evaluate (and ship) with them.
  # With running averages instead, val_ood EPE is 7.80 px against 6.05 (step 500, 16 pairs;
  # docs/training.md, "Per-image BatchNorm statistics").
  config.model.batch_norm = "per_image"
  config.train_split = "train"
  config.eval_split = "val_ood"
  config.extra_eval_splits = ("val",)
  config.num_train_steps = TRAIN_STEPS
  config.learning_rate = 1e-3
  config.lr_drop_epochs = tuple(step / PAIRS for step in LR_DROP_STEPS)
  config.lr_drop_factor = 0.1
  config.log_every_steps = 20
  config.eval_every_steps = 250
  config.num_eval_images = 16
  config.num_eval_images_to_log = 2
  config.checkpoint_every_steps = 50
  config.keep_checkpoints = 2
  return config
