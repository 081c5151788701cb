"""Tests of srh_jax.evaluation.baselines: hole filling by hand, SGBM on a pair with a known shift."""

import json
import subprocess
import sys

import numpy as np
import pytest

from configs import synthetic
from srh_jax.data import datasets
from srh_jax.evaluation import baselines


def test_fill_invalid_takes_the_smaller_neighbour():
  disparity = np.array([[9, 5, 7, 3, 8], [1, 2, 3, 4, 5], [4, 4, 4, 4, 4]], np.float32)
  valid = np.array([[0, 1, 0, 1, 0], [0, 0, 0, 0, 0], [1, 0, 0, 0, 0]], bool)
  filled = baselines.fill_invalid(disparity, valid)
  # Row 0: 9 (left of the first valid) -> 5; 7 between 5 and 3 -> 3; 8 right of the last -> 3.
  np.testing.assert_array_equal(filled[0], [5, 5, 3, 3, 3])
  np.testing.assert_array_equal(filled[1], [0, 0, 0, 0, 0])  # no valid pixel in the row
  np.testing.assert_array_equal(filled[2], [4, 4, 4, 4, 4])


def test_sgbm_recovers_a_constant_shift():
  rng = np.random.default_rng(0)
  shift = 11
  texture = rng.integers(0, 256, (60, 106, 3)).astype(np.uint8)
  texture = np.repeat(np.repeat(texture, 2, axis=0), 2, axis=1)[:, :200 + shift]
  # left(x) = texture(x) = right(x - shift): disparity `shift` everywhere.
  left, right = texture[:, :-shift], texture[:, shift:]
  disparity = baselines.sgbm(left, right, max_disp=32)
  assert disparity.shape == (120, 200) and disparity.dtype == np.float32
  interior = disparity[10:-10, 40:-10]
  assert np.mean(np.abs(interior - shift) < 0.5) > 0.95


def test_sgbm_rejects_mismatched_inputs():
  with pytest.raises(ValueError, match="uint8"):
    baselines.sgbm(np.zeros((8, 8), np.uint8), np.zeros((8, 9), np.uint8))


def test_evaluate_scores_sgbm_through_the_protocol(tmp_path):
  """evaluate.py --baseline=sgbm on two synthetic val_ood pairs: metrics.json is SGBM's EPE."""
  flags = ["--config=configs/synthetic.py", "--config.eval_split=val_ood",
           "--config.max_disp=32", "--config.data.synthetic_max_disp=32",
           "--config.data.synthetic_height=128", "--config.data.synthetic_width=160"]
  out = tmp_path / "sgbm"
  result = subprocess.run([sys.executable, "evaluate.py", "--baseline=sgbm", "--num_images=2",
                           f"--output_dir={out}", *flags], capture_output=True, text=True,
                          timeout=300)
  assert result.returncode == 0, result.stderr[-2000:]
  summary = json.loads((out / "metrics.json").read_text())
  assert summary["method"] == "baseline sgbm" and summary["num_images"] == 2
  # The same two pairs scored by hand: EPE pooled over valid pixels with gt < max_disp.
  config = synthetic.get_config()
  config.data.synthetic_max_disp, config.data.synthetic_height = 32, 128
  config.data.synthetic_width = 160
  dataset = datasets.build(config.data, "val_ood")
  errors = []
  for i in (0, len(dataset) - 1):
    sample = dataset[i]
    mask = sample["valid"] & (sample["disparity"] < 32)
    prediction = baselines.sgbm(sample["left"], sample["right"], max_disp=32)
    errors.append(np.abs(prediction - sample["disparity"])[mask])
  np.testing.assert_allclose(summary["epe"], np.concatenate(errors).mean(), rtol=1e-5)


def test_evaluate_needs_a_checkpoint_or_a_baseline(tmp_path):
  result = subprocess.run([sys.executable, "evaluate.py", f"--output_dir={tmp_path}"],
                          capture_output=True, text=True, timeout=120)
  assert result.returncode != 0 and "either --checkpoint or --baseline" in result.stderr
