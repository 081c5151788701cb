"""Tests of srh_jax/evaluation/loop.py: metrics.json and per_image.csv against metrics recomputed here
from the saved predictions, at full resolution on images that need padding."""

import csv
import json
import os

import cv2
import jax
import numpy as np
import optax
import pytest

from configs import synthetic as synthetic_config
from srh_jax.checkpoints import formats
from srh_jax.data import datasets
from srh_jax.data import readers
from srh_jax.evaluation import loop as eval_loop
from srh_jax.models import srhnet
from srh_jax.train import step as train_step

MAX_DISP = 16
HEIGHT, WIDTH = 250, 260  # padded to 256 x 272 by predict


def _random_variables():
  """Random variables of the right structure (no init compile); running variances positive."""
  image = jax.ShapeDtypeStruct((1, 256, 256, 3), np.float32)
  abstract = jax.eval_shape(srhnet.SRHNet(max_disp=MAX_DISP).init, jax.random.key(0), image, image)
  rng = np.random.default_rng(0)
  fill = lambda path, a: (np.ones(a.shape, np.float32) if path[-1].key == "var" else
                          0.05 * rng.standard_normal(a.shape, np.float32))
  return jax.tree_util.tree_map_with_path(fill, abstract)


@pytest.fixture(scope="module")
def evaluation(tmp_path_factory):
  root = tmp_path_factory.mktemp("eval")
  variables = _random_variables()
  state = train_step.TrainState(step=np.int32(7), params=variables["params"],
                               batch_stats=variables["batch_stats"],
                               opt_state=optax.sgd(0.1).init(variables["params"]))
  config = synthetic_config.get_config()
  config.max_disp = MAX_DISP
  config.data.synthetic_max_disp = 24  # some ground truth beyond max_disp, excluded by the mask
  config.data.synthetic_height, config.data.synthetic_width = HEIGHT, WIDTH
  config.data.synthetic_val_length = 2
  config.eval_split = "val"
  ckpt = formats.Checkpointer(root / "run" / "checkpoints")
  ckpt.save(7, state, config, {})
  ckpt.close()
  summary = eval_loop.evaluate_checkpoint(config, str(root / "run"), str(root / "out"),
                                         save_predictions=True, progress=False, reliability=True)
  return config, root / "out", summary


def _expected_metrics(error, gt):
  return {"epe": error.mean(), "bad1": 100 * np.mean(error > 1), "bad2": 100 * np.mean(error > 2),
          "bad3": 100 * np.mean(error > 3),
          "d1": 100 * np.mean((error > 3) & (error > 0.05 * gt))}


def test_metrics_json_matches_metrics_recomputed_from_saved_predictions(evaluation):
  config, out, summary = evaluation
  with open(out / "metrics.json") as f:
    written = json.load(f)
  assert written["dataset"] == "synthetic" and written["split"] == "val"
  assert written["num_images"] == 2 and written["max_disp"] == MAX_DISP
  assert written["checkpoint_step"] == 7
  assert "pooled" in written["protocol"]["aggregate"]
  samples = datasets.build(config.data, "val")
  errors, gts, per_image = [], [], []
  for sample in (samples[0], samples[1]):
    prediction = readers.read_pfm(out / "predictions" / f"{sample['name']}.pfm")
    assert prediction.shape == (HEIGHT, WIDTH)
    assert os.path.exists(out / "predictions" / f"{sample['name']}.png")
    gt = sample["disparity"]
    mask = sample["valid"] & (gt < MAX_DISP)
    assert 0 < mask.sum() < mask.size
    errors.append(np.abs(prediction - gt)[mask])
    gts.append(gt[mask])
    per_image.append(_expected_metrics(errors[-1], gts[-1]))
  pooled = _expected_metrics(np.concatenate(errors), np.concatenate(gts))
  for key, value in pooled.items():
    np.testing.assert_allclose(written[key], value, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(written["pooled"][key], value, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(written["mean_over_images"][key],
                               np.mean([m[key] for m in per_image]), rtol=1e-5, atol=1e-6)
  assert "noc/epe" in written
  assert summary == {**written, "checkpoint": summary["checkpoint"]}
  _check_reliability(config, out)

  with open(out / "per_image.csv") as f:
    rows = list(csv.DictReader(f))
  assert [r["name"] for r in rows] == [samples[0]["name"], samples[1]["name"]]
  for row, expected in zip(rows, per_image):
    for key, value in expected.items():
      np.testing.assert_allclose(float(row[key]), value, rtol=1e-5, atol=1e-6)


def test_image_indices_are_evenly_spaced_or_all():
  assert eval_loop.image_indices(10, -1) == list(range(10))
  assert eval_loop.image_indices(10, 3) == [0, 4, 9]  # round(4.5) = 4 (banker's rounding)
  assert eval_loop.image_indices(3, 5) == [0, 1, 2]


def test_unknown_aggregate_names_the_config_field():
  with pytest.raises(ValueError, match="eval_aggregate"):
    eval_loop.summarize(None, dataset="x", split="val", max_disp=16, aggregate="median")


def test_a_variables_checkpoint_scores_as_the_training_checkpoint_it_holds(evaluation):
  # The converted-release form of the same variables: the same metrics, no step.
  config, out, summary = evaluation
  formats.save_variables(out.parent / "converted", _random_variables(),
                             {"max_disp": 192, "aggregation": "srh"})
  converted = eval_loop.evaluate_checkpoint(config, str(out.parent / "converted"),
                                           str(out.parent / "out_converted"), progress=False,
                                           reliability=True)
  assert converted["checkpoint_step"] is None
  for key in ("epe", "bad1", "bad3", "d1", "noc/epe"):
    assert converted[key] == summary[key]
  assert converted["sparsification"] == summary["sparsification"]
  config = config.copy_and_resolve_references()
  config.model.aggregation = "cnn3d"
  with pytest.raises(ValueError, match="aggregation 'srh' model but config.model.aggregation"):
    eval_loop.evaluate_checkpoint(config, str(out.parent / "converted"), str(out.parent / "x"))


def test_the_saved_config_is_the_training_run_s(evaluation):
  config, out, _ = evaluation
  saved = eval_loop.saved_config(str(out.parent / "run"))
  assert saved.max_disp == MAX_DISP and saved.data.synthetic_width == WIDTH
  assert saved.model.to_dict() == config.model.to_dict()
  os.makedirs(out.parent / "empty", exist_ok=True)
  with pytest.raises(ValueError, match="holds no saved config .*--config="):
    eval_loop.saved_config(str(out.parent / "empty"))


def _check_reliability(config, out):
  """metrics.json's sparsification and left-right figures against the saved predictions."""
  with open(out / "metrics.json") as f:
    written = json.load(f)
  errors, confidences, agrees = [], [], []
  for sample in datasets.build(config.data, "val"):
    stem = out / "predictions" / sample["name"]
    gt = sample["disparity"]
    mask = sample["valid"] & (gt < MAX_DISP)
    errors.append(np.abs(readers.read_pfm(f"{stem}.pfm").astype(np.float64) - gt)[mask])
    confidences.append(readers.read_pfm(f"{stem}_confidence.pfm")[mask])
    agrees.append(cv2.imread(f"{stem}_lr.png", cv2.IMREAD_UNCHANGED)[mask] == 255)
  error, confidence, agree = (np.concatenate(x) for x in (errors, confidences, agrees))
  assert np.all((confidence > 0) & (confidence <= 1))
  # Drop the round(f N) least confident pixels (ties in pixel order, as documented): the
  # curve, and its trapezoid area.
  fractions = np.arange(10) / 10
  by_confidence = error[np.argsort(confidence, kind="stable")]
  curve = [by_confidence[round(f * error.size):].mean() for f in fractions]
  sparse = written["sparsification"]
  np.testing.assert_allclose(sparse["epe"], curve, rtol=1e-4)
  np.testing.assert_allclose(sparse["auc"], np.trapezoid(curve, fractions), rtol=1e-4)
  oracle = np.sort(error)[::-1]
  oracle_curve = [oracle[round(f * error.size):].mean() for f in fractions]
  np.testing.assert_allclose(sparse["oracle_auc"], np.trapezoid(oracle_curve, fractions),
                             rtol=1e-4)
  assert sparse["oracle_auc"] <= sparse["auc"]
  lr = written["lr_check"]
  assert 0 < agree.sum() < agree.size
  np.testing.assert_allclose([lr["epe_kept"], lr["epe_dropped"], lr["dropped"]],
                             [error[agree].mean(), error[~agree].mean(), 100 * np.mean(~agree)],
                             rtol=1e-4)
  assert os.path.getsize(out / "sparsification.png") > 0
