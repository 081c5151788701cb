"""The config saved with a training checkpoint, for flags to edit (evaluate.py's default).

  python evaluate.py --checkpoint=runs/sceneflow --output_dir=out \
      --config=configs/checkpoint.py:runs/sceneflow --config.data.root=/data/SceneFlow

evaluate.py without --config evaluates on this config unchanged; this file is for changing
some of it (the data root on another machine, eval_max_disp, ...).
"""

from srh_jax.evaluation import loop as eval_loop


def get_config(checkpoint):
  """Returns the ConfigDict saved with the training checkpoint `checkpoint`."""
  return eval_loop.saved_config(checkpoint)
