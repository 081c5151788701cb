"""The training campaign: configs/pretrain.py's data and model, continued toward 30,000 steps.

  python train.py --config=configs/campaign.py --workdir=$HOME/srh_runs/campaign \
      --config.init_checkpoint=srh_jax/checkpoints/weights/srhnet_synthetic.npz

The campaign starts from the shipped weights of global step 5,000 (so its step s is global step
5,000 + s) with a fresh Adam at 1e-3, the paper's rate, for most of its length, then drops it
tenfold twice for sub-pixel precision. Its scenes carry the options that bring their structure
to the scale of real scenes' (docs/training.md, "Scenes at the scale of real ones"). The run outlives machines through its portable state,
campaign/state.npz (`srh_jax.checkpoints.portable`; campaign/README.md): the last checkpoint's
parameters, BatchNorm statistics, Adam's second moment, data-iterator position and logs in one
file of the repository.
"""

from configs import pretrain

TRAIN_STEPS = 25_000  # campaign steps, after the 5,000 of the shipped weights
LR_DROP_STEPS = (15_000, 22_000)  # 1e-3, then 1e-4, then 1e-5


def get_config():
  """Returns the campaign's ConfigDict."""
  config = pretrain.get_config()
  config.num_train_steps = TRAIN_STEPS
  config.lr_drop_epochs = tuple(step / pretrain.PAIRS for step in LR_DROP_STEPS)
  config.seed = 2  # a pair order that neither earlier run drew
  # Scenes at the scale of real ones (docs/training.md): many small and thin objects, relief
  # inside surfaces, layouts drawn at down to half size, occluding patches in one view.
  config.data.synthetic_small_objects = 20
  config.data.synthetic_relief = 0.5
  config.data.synthetic_scale_jitter = 0.5
  config.data.synthetic_occluders = 0.1
  # Model selection on both held-out splits: val_ood (config.eval_split) and val_detail, whose
  # structure and StereoSGBM scores are those of real scenes; val is the in-style check.
  config.extra_eval_splits = ("val", "val_detail")
  # A checkpoint every 50 steps; the evaluated ones (every 250) are kept for model selection
  # (51 MB each on disk, the workdir's only).
  config.checkpoint_every_steps = 50
  config.keep_checkpoints = 3
  config.keep_checkpoint_every_steps = 250
  return config
