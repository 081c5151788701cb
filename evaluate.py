"""Evaluates a checkpoint at full resolution on the dataset and split of a config.

  python evaluate.py --checkpoint=runs/sceneflow --output_dir=out/sceneflow_test
  python evaluate.py --checkpoint=converted/kitti --config=configs/kitti2015.py \
      --config.data.root=/data/kitti2015 --output_dir=out/kitti [--save_predictions]
  python evaluate.py --baseline=sgbm --config=configs/pretrain.py --config.eval_split=val_ood \
      --output_dir=out/sgbm_val_ood

--checkpoint takes what srh-predict takes: a training workdir (or its checkpoints or step
folder), a variables checkpoint (converted release weights) or a released .pth file. The
config defaults to the one saved with a training checkpoint; --config replaces it (needed
for the other two), and configs/checkpoint.py:PATH loads the saved one for flags to edit.
--baseline=sgbm scores OpenCV's StereoSGBM (srh_jax/evaluation/baselines.py) instead of a checkpoint,
through the same protocol (it needs --config).
Writes OUT/metrics.json, OUT/per_image.csv and, with --save_predictions, OUT/predictions/ (PFM
and colour-mapped PNG). The test-time disparity range is config.eval_max_disp (default:
max_disp). A network is also scored for reliability (--noreliability to skip; one more network
pass per pair): the sparsification curve of its confidence (EPE against the fraction of least
confident pixels removed, its area and the oracle's; OUT/sparsification.png) and the EPE of the
pixels the left-right check at --lr_threshold keeps and drops.
"""

from absl import app
from absl import flags
from ml_collections import config_flags

from srh_jax.evaluation import loop as eval_loop
from srh_jax import logs

_CHECKPOINT = flags.DEFINE_string(
    "checkpoint", None, "A training workdir (or its checkpoints or step folder), a variables "
    "checkpoint, a weights file or a released .pth file.")
_BASELINE = flags.DEFINE_enum("baseline", None, ["sgbm"],
                              "Score a classical method instead of a checkpoint.")
_OUTPUT_DIR = flags.DEFINE_string("output_dir", None, "Folder for the results.", required=True)
_SAVE_PREDICTIONS = flags.DEFINE_bool("save_predictions", False,
                                      "Write each prediction as PFM and colour-mapped PNG.")
_NUM_IMAGES = flags.DEFINE_integer("num_images", -1,
                                   "Evaluate this many evenly spaced images (-1: all).")
_RELIABILITY = flags.DEFINE_bool("reliability", True, "Score a network's confidence and "
                                 "left-right check too (one more network pass per pair).")
_LR_THRESHOLD = flags.DEFINE_float("lr_threshold", 1.0, "Left-right check threshold, px.")
config_flags.DEFINE_config_file(
    "config", None, "Configuration file (default: the config saved with the training checkpoint).",
    lock_config=True)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
  logs.quiet_libraries(__file__)
  if (_CHECKPOINT.value is None) == (_BASELINE.value is None):
    raise app.UsageError("pass either --checkpoint or --baseline")
  if _BASELINE.value and flags.FLAGS.config is None:
    raise app.UsageError("--baseline needs --config (the dataset and split to score)")
  config = flags.FLAGS.config or eval_loop.saved_config(_CHECKPOINT.value)
  summary = eval_loop.evaluate_checkpoint(config, _CHECKPOINT.value, _OUTPUT_DIR.value,
                                         baseline=_BASELINE.value, num_images=_NUM_IMAGES.value,
                                         save_predictions=_SAVE_PREDICTIONS.value,
                                         reliability=_RELIABILITY.value and not _BASELINE.value,
                                         lr_threshold=_LR_THRESHOLD.value)
  print(", ".join(f"{k} {summary[k]:.4g}" for k in ("epe", "bad1", "bad2", "bad3", "d1")),
        f"({summary['num_images']} images, {summary['protocol']['aggregate']})")
  if "sparsification" in summary:
    sparse, lr = summary["sparsification"], summary["lr_check"]
    print(f"sparsification AUC {sparse['auc']:.4g} px (oracle {sparse['oracle_auc']:.4g}), EPE "
          f"of the 50 % most confident / all {sparse['epe_ratio_at_50']:.3f}; left-right check "
          f"at {_LR_THRESHOLD.value:g} px drops {lr['dropped']:.1f} %: EPE kept "
          f"{lr['epe_kept']:.4g}, dropped {lr['epe_dropped']:.4g} px")


if __name__ == "__main__":
  app.run(main)
