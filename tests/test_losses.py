"""Tests of srh_jax/train/losses.py against hand-computed values."""

import numpy as np
import pytest

from srh_jax.train import losses


def test_smooth_l1_matches_the_piecewise_formula():
  x = np.array([-3.0, -1.0, -0.5, 0.0, 0.25, 1.0, 2.5])
  # 0.5 x^2 inside |x| < 1, |x| - 0.5 outside.
  expected = [2.5, 0.5, 0.125, 0.0, 0.03125, 0.5, 2.0]
  np.testing.assert_allclose(losses.smooth_l1(x), expected, rtol=1e-6)


def test_loss_mask_keeps_valid_pixels_strictly_inside_the_range():
  gt = np.array([[0.0, 0.5, 191.9, 192.0, 10.0]])
  valid = np.array([[True, True, True, True, False]])
  np.testing.assert_array_equal(losses.loss_mask(gt, valid, 192),
                                [[False, True, True, False, False]])


def test_disparity_loss_weights_the_masked_means_of_each_head():
  gt = np.array([[[2.0, 4.0, 0.0, 10.0]]])  # (1, 1, 4); pixel 2 (gt 0) and 3 (>= D) are masked
  valid = np.ones_like(gt, bool)
  d1 = np.array([[[2.5, 7.0, 50.0, 50.0]]])  # errors 0.5, 3 -> 0.125, 2.5 -> mean 1.3125
  d2 = np.array([[[2.0, 3.0, 50.0, 50.0]]])  # errors 0, 1 -> 0, 0.5 -> mean 0.25
  total, (l1, l2) = losses.disparity_loss((d1, d2), gt, valid, max_disp=8, weights=(0.4, 1.2))
  np.testing.assert_allclose([l1, l2], [1.3125, 0.25], rtol=1e-6)
  np.testing.assert_allclose(total, 0.4 * 1.3125 + 1.2 * 0.25, rtol=1e-6)


def test_empty_mask_gives_zero_loss_not_nan():
  gt = np.zeros((1, 2, 2))
  total, _ = losses.disparity_loss((gt + 1, gt + 1), gt, np.ones_like(gt, bool), max_disp=8,
                                   weights=(0.4, 1.2))
  assert float(total) == 0.0


def test_wrong_number_of_weights_names_the_config_field():
  gt = np.ones((1, 2, 2))
  with pytest.raises(ValueError, match="loss_weights"):
    losses.disparity_loss((gt,), gt, gt > 0, max_disp=8, weights=(0.4, 1.2))
  with pytest.raises(ValueError, match="loss_weights"):
    losses.distribution_loss((np.zeros((1, 9, 2, 2)),), gt, gt > 0, max_disp=8,
                             weights=(0.4, 1.2))


def test_end_point_error_is_the_mean_absolute_error_over_the_mask():
  gt = np.array([[[1.0, 2.0, 3.0]]])
  valid = np.array([[[True, True, False]]])
  pred = np.array([[[1.5, 4.0, 100.0]]])
  np.testing.assert_allclose(losses.end_point_error(pred, gt, valid, 192), 1.25, rtol=1e-6)


def test_unimodal_target_is_the_normalised_laplacian():
  gt = np.array([[[1.0, 0.5]]])  # (1, 1, 2)
  log_q = np.asarray(losses.unimodal_target(gt, 2, 1.0))  # (1, 3, 1, 2)
  # gt 1: weights e^-1, 1, e^-1; gt 0.5: e^-0.5, e^-0.5, e^-1.5.
  for col, w in ((0, [np.exp(-1), 1, np.exp(-1)]),
                 (1, [np.exp(-0.5), np.exp(-0.5), np.exp(-1.5)])):
    np.testing.assert_allclose(np.exp(log_q[0, :, 0, col]), np.array(w) / np.sum(w), rtol=1e-6)


def test_distribution_loss_is_the_kl_divergence_from_the_target():
  gt = np.array([[[1.0, 0.5, 0.0]]])  # pixel 2 (gt 0) is masked
  valid = np.ones_like(gt, bool)
  uniform = np.full((1, 3, 1, 3), np.log(1 / 3))
  w = np.array([np.exp(-1), 1, np.exp(-1)])
  q = w / w.sum()
  kl_0 = np.sum(q * np.log(q * 3))  # KL(q || uniform) at gt 1
  w = np.array([np.exp(-0.5), np.exp(-0.5), np.exp(-1.5)])
  q = w / w.sum()
  kl_1 = np.sum(q * np.log(q * 3))
  target = np.asarray(losses.unimodal_target(gt, 2, 1.0))
  total, (l1, l2) = losses.distribution_loss((uniform, target), gt, valid, max_disp=2,
                                             weights=(0.5, 2.0))
  np.testing.assert_allclose(l1, (kl_0 + kl_1) / 2, rtol=1e-5)
  np.testing.assert_allclose(l2, 0.0, atol=1e-6)  # the target itself
  np.testing.assert_allclose(total, 0.5 * (kl_0 + kl_1) / 2, rtol=1e-5)


def test_distribution_loss_ignores_invalid_ground_truth_values():
  gt = np.array([[[2.0, np.nan]]])
  valid = np.array([[[True, False]]])
  log_p = np.full((1, 5, 1, 2), np.log(1 / 5))
  total, _ = losses.distribution_loss((log_p,), gt, valid, max_disp=4, weights=(1.0,))
  assert np.isfinite(float(total)) and float(total) > 0
