"""Tests for srh_jax.evaluation.metrics against hand-computed values."""

import numpy as np
import pytest

from srh_jax.evaluation import metrics

# Errors on the valid pixels: 0, 1.5, 3.5, 40, 4 (the last one > 3 px but < 5% of gt = 100).
PRED = np.array([[1.0, 2.0, 3.0, 10.0, 96.0, 0.0]])
GT = np.array([[1.0, 3.5, 6.5, 50.0, 100.0, 7.0]])
VALID = np.array([[True, True, True, True, True, False]])
NOCC = np.array([[True, True, False, True, True, True]])


def test_compute_all_and_noc():
  out = metrics.compute(PRED, GT, VALID, nocc=NOCC)
  expected = {
      "epe": 49 / 5,
      "bad1": 80.0,
      "bad2": 60.0,
      "bad3": 60.0,
      "d1": 40.0,
      # Non-occluded: errors 0, 1.5, 40, 4.
      "noc/epe": 45.5 / 4,
      "noc/bad1": 75.0,
      "noc/bad2": 50.0,
      "noc/bad3": 50.0,
      "noc/d1": 25.0,
  }
  assert out.keys() == expected.keys()
  for key, value in expected.items():
    assert out[key] == pytest.approx(value), key


def test_compute_max_disp_and_thresholds_are_strict():
  out = metrics.compute(PRED, GT, VALID, max_disp=60)  # drops gt = 100
  assert out == pytest.approx({"epe": 45 / 4, "bad1": 75.0, "bad2": 50.0, "bad3": 50.0, "d1": 50.0})
  # An error of exactly 1, 2 or 3 px is not "bad"; D1 needs > 3 px.
  out = metrics.compute([[2.0, 5.0, 7.0]], [[1.0, 3.0, 4.0]], np.ones((1, 3), bool))
  assert out["bad1"] == pytest.approx(200 / 3) and out["bad2"] == pytest.approx(100 / 3)
  assert out["bad3"] == 0.0 and out["d1"] == 0.0


def test_compute_empty_mask_and_shape_errors():
  out = metrics.compute(PRED, GT, np.zeros_like(VALID))
  assert all(np.isnan(v) for v in out.values())
  with pytest.raises(ValueError, match="same shape"):
    metrics.compute(PRED, GT[:, :3], VALID)


def test_accumulator_pooled_vs_mean_over_images():
  acc = metrics.Accumulator()
  acc.update(PRED, GT, VALID, nocc=NOCC, name="a")
  acc.update(np.array([[5.0]]),
             np.array([[5.0]]),
             np.array([[True]]),
             nocc=np.array([[True]]),
             name="b")
  pooled, mean = acc.pooled(), acc.mean_over_images()
  # Pooled: six valid pixels with errors 0, 1.5, 3.5, 40, 4, 0.
  assert pooled["epe"] == pytest.approx(49 / 6)
  assert pooled["bad1"] == pytest.approx(400 / 6)
  assert pooled["d1"] == pytest.approx(200 / 6)
  assert pooled["noc/epe"] == pytest.approx(45.5 / 5)
  # Mean over images: (image a + image b) / 2.
  assert mean["epe"] == pytest.approx((49 / 5 + 0) / 2)
  assert mean["bad1"] == pytest.approx(40.0)
  assert mean["noc/d1"] == pytest.approx(12.5)
  assert [r["name"] for r in acc.records] == ["a", "b"]
  assert acc.records[0]["pixels"] == 5 and acc.records[0]["noc/pixels"] == 4
  assert acc.records[0]["bad2"] == pytest.approx(60.0)


def test_accumulator_batch_and_images_without_pixels():
  acc = metrics.Accumulator(max_disp=60)
  pred = np.stack([PRED, PRED])
  gt = np.stack([GT, np.full_like(GT, 100.0)])  # the second image has no gt below 60
  acc.update(pred, gt, np.stack([VALID, VALID]), name=["x", "y"])
  assert len(acc) == 2
  assert np.isnan(acc.records[1]["epe"])
  # The image without pixels counts in neither aggregate.
  assert acc.mean_over_images()["epe"] == pytest.approx(45 / 4)
  assert acc.pooled()["epe"] == pytest.approx(45 / 4)
  with pytest.raises(ValueError, match="2 images but 1 names"):
    acc.update(pred, gt, np.stack([VALID, VALID]), name=["z"])


def test_sparsification_and_its_area_by_hand():
  error = [4.0, 1.0, 3.0, 0.0, 2.0]
  confidence = [0.1, 0.9, 0.2, 0.8, 0.5]
  fractions = (0.0, 0.2, 0.4, 0.6, 0.8)
  # Least confident first: errors 4, 3, 2, 0, 1 go; the kept pixels' means follow.
  curve = metrics.sparsification(error, confidence, fractions)
  np.testing.assert_allclose(curve, [2.0, 1.5, 1.0, 0.5, 1.0])
  assert metrics.area_under(curve, fractions) == pytest.approx(0.2 * (1.75 + 1.25 + 0.75 + 0.75))
  oracle = metrics.sparsification(error, -np.asarray(error), fractions)
  np.testing.assert_allclose(oracle, [2.0, 1.5, 1.0, 0.5, 0.0])
  assert metrics.area_under(oracle, fractions) == pytest.approx(0.8)
  assert np.isnan(metrics.sparsification([], [], fractions)).all()
  with pytest.raises(ValueError, match="differ in size: 5 vs 4"):
    metrics.sparsification(error, confidence[:4])


def test_accumulator_reliability_pools_the_valid_pixels_of_all_images():
  # Errors 0 .. 9 over two images, ranked perfectly (confidence 9 - error); removing the k
  # largest leaves mean (9 - k) / 2. An invalid pixel with a huge error counts nowhere.
  gt = np.full((1, 6), 20.0)
  valid = np.array([[True] * 5 + [False]])
  acc = metrics.Accumulator(max_disp=64)
  for errors in ([0, 3, 5, 6, 9], [1, 2, 4, 7, 8]):
    error = np.array([errors + [50]], float)
    acc.update(gt + error, gt, valid, confidence=np.where(valid, 9 - error, -100),
               lr_consistent=error < 7)
  out = acc.reliability()
  curve = (9 - np.arange(10)) / 2
  np.testing.assert_allclose(out["sparsification"]["epe"], curve)
  np.testing.assert_allclose(out["sparsification"]["oracle_epe"], curve)
  assert out["sparsification"]["auc"] == pytest.approx(0.1 * (4.25 + 0.25) * 9 / 2)
  assert out["sparsification"]["epe_ratio_at_50"] == pytest.approx(2 / 4.5)
  assert out["lr_check"] == pytest.approx({"epe_kept": 3.0, "epe_dropped": 8.0, "dropped": 30.0,
                                           "epe_ratio": 8 / 3})
  assert metrics.Accumulator().reliability() == {}
  with pytest.raises(ValueError, match=r"confidence has shape \(2,\), expected .* \(1, 6\)"):
    acc.update(gt, gt, valid, confidence=np.ones(2))
