"""Evaluation at full resolution: metrics over a dataset split, per-image records, predictions.

  python evaluate.py --config=configs/sceneflow.py --checkpoint=runs/sceneflow --output_dir=out

Each image is run as `srh_jax.predict` runs it (standardised, zero-padded at the top and left to
the model's grid, cropped back). Metrics follow srh_jax/evaluation/metrics.py: the "all" mask is
valid & gt < max_disp, the "noc/" mask adds non-occluded where the dataset has occlusion masks;
aggregates are both pooled over pixels and averaged over images, and metrics.json says which one
its top-level numbers are (config.eval_aggregate).
"""

import csv
import json
import os

from absl import logging
import jax
import ml_collections
import numpy as np
import tqdm

from srh_jax.checkpoints import formats
from srh_jax.data import datasets
from srh_jax.data import readers
from srh_jax.evaluation import baselines
from srh_jax.evaluation import metrics
from srh_jax import inference
from srh_jax.models import srhnet
from srh_jax.train import run_log
from srh_jax import visualize

AGGREGATES = ("pooled", "mean_over_images")


def check_model_config(config):
  """Raises ValueError naming the config field unless `SRHNet(max_disp=config.max_disp,
  **config.model)` and the test-time range `eval_max_disp(config)` can run."""
  srhnet.check_max_disp(config.max_disp, "config.max_disp")
  if config.eval_max_disp > 0:
    srhnet.check_max_disp(config.eval_max_disp, "config.eval_max_disp")
  eval_scale(config)
  unknown = sorted(set(config.model) - set(srhnet.OPTION_FIELDS))
  if unknown:
    raise ValueError(f"config.model has unknown fields {unknown}: it holds SRHNet's fields "
                     f"{srhnet.OPTION_FIELDS} (max_disp is config.max_disp)")
  srhnet.SRHNet(**config.model).check_fields("config.model")


def check_aggregate(aggregate):
  """Raises ValueError unless `aggregate` (config.eval_aggregate) is one of `AGGREGATES`."""
  if aggregate not in AGGREGATES:
    raise ValueError(f"config.eval_aggregate must be one of {AGGREGATES}, got {aggregate!r}")


def eval_max_disp(config):
  """The disparity range at test time: config.eval_max_disp, or config.max_disp if not > 0."""
  return config.eval_max_disp if config.eval_max_disp > 0 else config.max_disp


def eval_scale(config):
  """The test-time resize factors (`srh_jax.predict`'s scale) as a tuple: config.eval_scale
  (a number or a sequence), (1,) in configs saved before it existed; ValueError naming the
  field unless each is a finite number above 0."""
  return inference.check_scale(config.get("eval_scale", 1.0), "config.eval_scale (the "
                               "test-time resize factors, (1,): the release's protocol)")


def image_indices(num_available, num_images):
  """Which images to evaluate: all if num_images < 0 (or too many), else evenly spaced ones."""
  if num_images < 0 or num_images >= num_available:
    return list(range(num_available))
  return sorted(set(np.linspace(0, num_available - 1, num_images).round().astype(int).tolist()))


def network_predictor(variables, model_options, max_disp, reliability=False, lr_threshold=1.0,
                      scale=1.0):
  """predict(left, right) -> (H, W) disparity of the network, as `srh_jax.predict` runs it
  (at the test-time scale `scale`); with reliability, `inference.predict_with_checks`'s dict
  (disparity, confidence and the left-right check at lr_threshold px)."""
  if reliability:
    return lambda left, right: inference.predict_with_checks(
        variables, left, right, lr_threshold=lr_threshold, max_disp=max_disp, scale=scale,
        **model_options)
  return lambda left, right: inference.predict(variables, left, right, max_disp=max_disp,
                                               scale=scale, **model_options)


def evaluate(predict, dataset, *, max_disp, num_images=-1, on_prediction=None, progress=True):
  """Predicts every selected image of `dataset` and accumulates the metrics.

  Args:
    predict: (left, right) uint8 (H, W, 3) images -> (H, W) float32 disparity: the network
      (`network_predictor`) or a baseline (`srh_jax.evaluation.baselines`); or a dict with "disparity"
      and optional "confidence" and "lr_consistent" (`metrics.Accumulator.reliability`).
    dataset: sequence of samples ("left", "right", "disparity", "valid", optional "nocc", "name").
    max_disp: disparity range at test time; also the metrics' gt < max_disp mask.
    num_images: how many images (evenly spaced over the split); -1 for all.
    on_prediction: optional callback(position, sample, prediction as `predict` returns it).
    progress: show a progress bar.

  Returns:
    metrics.Accumulator holding one record per image.
  """
  accumulator = metrics.Accumulator(max_disp=max_disp)
  indices = image_indices(len(dataset), num_images)
  for position, index in enumerate(tqdm.tqdm(indices, unit="image", disable=not progress)):
    sample = dataset[index]
    prediction = predict(sample["left"], sample["right"])
    given = prediction if isinstance(prediction, dict) else {"disparity": prediction}
    accumulator.update(given["disparity"], sample["disparity"], sample["valid"],
                       nocc=sample.get("nocc"), name=sample["name"],
                       confidence=given.get("confidence"),
                       lr_consistent=given.get("lr_consistent"))
    if on_prediction is not None:
      on_prediction(position, sample, prediction)
  return accumulator


def summarize(accumulator, *, dataset, split, max_disp, aggregate="pooled"):
  """The content of metrics.json.

  Args:
    accumulator: metrics.Accumulator after `evaluate`.
    dataset, split: names, recorded as given.
    max_disp: the test-time disparity range.
    aggregate: "pooled" or "mean_over_images": which aggregate the top-level numbers are.

  Returns:
    dict: "dataset", "split", "num_images", "max_disp", the metrics ("epe", "bad1", "bad2",
    "bad3", "d1", and "noc/..." where occlusion masks exist) of `aggregate`, both aggregates under
    "pooled" and "mean_over_images", "sparsification" and "lr_check" where the predictions had
    them (`metrics.Accumulator.reliability`), and "protocol" describing masks and aggregation.
  """
  check_aggregate(aggregate)
  both = {"pooled": accumulator.pooled(), "mean_over_images": accumulator.mean_over_images()}
  summary = {"dataset": dataset, "split": split, "num_images": len(accumulator),
             "max_disp": int(max_disp)}
  summary.update(both[aggregate])
  summary.update(both)
  summary.update(accumulator.reliability())
  summary["protocol"] = {
      "mask": f"all: valid ground truth with gt < {max_disp}; noc/: also non-occluded (only "
              "where the dataset has occlusion masks)",
      "aggregate": (f"top-level metrics are {aggregate}: " +
                    ("pooled over all pixels of all images" if aggregate == "pooled" else
                     "computed per image, then averaged over images")),
      "units": "epe in px; bad1, bad2, bad3 (error > 1, 2, 3 px) and d1 (> 3 px and > 5% of gt) "
               "in percent",
      "resolution": "full; images zero-padded at top and left to multiples of 16 (>= 256), "
                    "prediction cropped back",
  }
  return summary


def _file_stem(name):
  """A sample name as a flat file name."""
  return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def write_per_image_csv(path, records):
  """Writes the per-image records (name, metrics, pixel counts) as CSV."""
  fields = ["name"] + sorted({k for r in records for k in r} - {"name"})
  with open(path, "w", newline="") as f:
    writer = csv.DictWriter(f, fieldnames=fields)
    writer.writeheader()
    writer.writerows(records)


def saved_config(checkpoint):
  """The config saved with a training checkpoint (a run's workdir, its checkpoints folder or
  one step's folder), as a ConfigDict; ValueError for a checkpoint that holds none."""
  try:
    return ml_collections.ConfigDict(formats.load_config(checkpoint))
  except FileNotFoundError as e:
    raise ValueError(f"{checkpoint} holds no saved config (only training checkpoints do: {e}); "
                     "pass one, e.g. --config=configs/kitti2015.py") from None


def evaluate_checkpoint(config, checkpoint, output_dir, *, baseline=None, num_images=-1,
                        save_predictions=False, progress=True, reliability=False,
                        lr_threshold=1.0):
  """Evaluates a checkpoint (or a baseline) on config.data / config.eval_split; writes the results.

  Writes output_dir/metrics.json (`summarize`), output_dir/per_image.csv and, with
  save_predictions, output_dir/predictions/<name>.pfm (float32 disparity) and <name>.png (colour
  map over [0, max_disp]); with reliability also output_dir/sparsification.png (the curve and the
  oracle's) and, saving predictions, <name>_confidence.pfm and <name>_lr.png (255: views agree).

  Args:
    config: ConfigDict of configs/default.py (data, eval_split, model, max_disp, eval_max_disp,
      eval_aggregate).
    checkpoint: any format of `formats.load_variables`: a training run's workdir, its
      checkpoints folder or one step's folder; a variables checkpoint (converted release
      weights); a weights file; a released .pth file (needs torch). None with `baseline`.
    baseline: instead of a network, score a classical method of `srh_jax.evaluation.baselines.METHODS`
      ("sgbm") through the same protocol.
    output_dir: where to write (created).
    num_images: -1 for the whole split, else that many evenly spaced images.
    save_predictions: also write each prediction.
    progress: show a progress bar.
    reliability: a network's confidence (sparsification) and left-right check too (one more
      network pass per pair).
    lr_threshold: the left-right check's threshold, px.

  Returns:
    the metrics.json dict.
  """
  check_model_config(config)
  max_disp = eval_max_disp(config)
  if baseline is not None:
    predict, method = baselines.predictor(baseline, max_disp), baselines.describe(baseline)
  else:
    variables, model_config = formats.load_variables(checkpoint)
    if model_config.get("aggregation", config.model.aggregation) != config.model.aggregation:
      raise ValueError(f"{checkpoint} holds an aggregation {model_config['aggregation']!r} model "
                       f"but config.model.aggregation is {config.model.aggregation!r}")
    try:
      step = formats.training_step(checkpoint)
    except FileNotFoundError:
      step = None  # a variables checkpoint, a weights file or a .pth file
    # The fields the weights record win (e.g. weights trained for per-image statistics).
    options = dict(config.model, **{f: v for f, v in model_config.items() if f != "max_disp"})
    predict = network_predictor(variables, options, max_disp, reliability, lr_threshold,
                                eval_scale(config))
    method = {"checkpoint": os.path.abspath(checkpoint), "checkpoint_step": step,
              "regression": options["regression"], "eval_scale": list(eval_scale(config))}
  dataset = datasets.build(config.data, config.eval_split)
  os.makedirs(output_dir, exist_ok=True)
  prediction_dir = os.path.join(output_dir, "predictions")
  if save_predictions:
    os.makedirs(prediction_dir, exist_ok=True)

  def save(position, sample, prediction):
    del position
    stem = os.path.join(prediction_dir, _file_stem(sample["name"]))
    if isinstance(prediction, dict):
      readers.write_pfm(stem + "_confidence.pfm", prediction["confidence"])
      visualize.write_mask(stem + "_lr.png", prediction["lr_consistent"])
      prediction = prediction["disparity"]
    readers.write_pfm(stem + ".pfm", prediction)
    visualize.write_png(stem + ".png", visualize.colorize_disparity(prediction, 0, max_disp))

  logging.info("Evaluating %s on %s/%s, max_disp %d", method, config.data.name,
               config.eval_split, max_disp)
  accumulator = evaluate(predict, dataset, max_disp=max_disp, num_images=num_images,
                         on_prediction=save if save_predictions else None, progress=progress)
  summary = summarize(accumulator, dataset=config.data.name, split=config.eval_split,
                      max_disp=max_disp, aggregate=config.eval_aggregate)
  summary.update(method)
  if "sparsification" in summary:
    curves = summary["sparsification"]
    visualize.plot_sparsification(
        os.path.join(output_dir, "sparsification.png"), curves["fractions"],
        {"confidence": curves["epe"], "oracle": curves["oracle_epe"]},
        title=f"{config.data.name}/{config.eval_split}: AUC {curves['auc']:.3f}, oracle "
        f"{curves['oracle_auc']:.3f}")
  with open(os.path.join(output_dir, "metrics.json"), "w") as f:
    json.dump(run_log.finite(summary), f, indent=2, allow_nan=False)
  write_per_image_csv(os.path.join(output_dir, "per_image.csv"), accumulator.records)
  return summary


def evaluate_and_log(config, variables, dataset, split, step, writer, workdir):
  """Evaluation during training: config.num_eval_images of one split, the scalars appended to
  workdir/eval_metrics.jsonl (with the split's name) and, with images, written to TensorBoard
  (under eval/ for config.eval_split, eval_<split>/ for the others).

  With several training processes every process evaluates the same images (the same figures)
  and only process 0 writes them: none of them waits for another's evaluation, in the next
  step's collectives or at exit, where JAX's shutdown barrier aborts all processes of a run
  after `jax.distributed.initialize`'s shutdown_timeout_seconds (5 minutes).

  Args:
    config: the training ConfigDict.
    variables: this process's copy of the model variables (numpy).
    dataset: the split's dataset.
    split: its name (config.eval_split or one of config.extra_eval_splits).
    step: the training step, for the records.
    writer: the tensorboardX writer (None off the chief process).
    workdir: the run's folder.

  Returns:
    the `summarize` dict.
  """
  max_disp = eval_max_disp(config)
  tag = "eval" if split == config.eval_split else f"eval_{split}"
  logged = {}

  def keep_images(i, sample, prediction):
    if i < config.num_eval_images_to_log:
      logged[i] = (sample, prediction)

  predict = network_predictor(variables, dict(config.model), max_disp,
                              scale=eval_scale(config))
  accumulator = evaluate(predict, dataset, max_disp=max_disp, num_images=config.num_eval_images,
                         on_prediction=keep_images, progress=False)
  summary = summarize(accumulator, dataset=config.data.name, split=split, max_disp=max_disp,
                      aggregate=config.eval_aggregate)
  if jax.process_index() == 0:
    scalars = {k: v for k, v in summary.items() if isinstance(v, float)}
    run_log.append(os.path.join(workdir, "eval_metrics.jsonl"),
                   {"step": step, "split": split, **scalars})
    for name, value in scalars.items():
      writer.add_scalar(f"{tag}/{name}", value, step)
    for i, (sample, prediction) in sorted(logged.items()):
      gt, valid = sample["disparity"], sample["valid"]
      writer.add_image(f"{tag}_{i}/disparity", visualize.colorize_disparity(prediction, 0, max_disp),
                       step, dataformats="HWC")
      writer.add_image(f"{tag}_{i}/ground_truth", visualize.colorize_disparity(
          np.where(valid, gt, np.nan), 0, max_disp), step, dataformats="HWC")
      writer.add_image(f"{tag}_{i}/error", visualize.colorize_error(prediction, gt, valid), step,
                       dataformats="HWC")
    writer.flush()
  logging.info("Evaluation at step %d on %d %s/%s images: %s", step, summary["num_images"],
               config.data.name, split,
               ", ".join(f"{k} {summary[k]:.4g}" for k in ("epe", "bad1", "bad2", "bad3", "d1")))
  return summary
