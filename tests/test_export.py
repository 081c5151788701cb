"""Tests for srh_jax.export: the serialised function, reloaded, gives predict's disparity."""

import jax
import numpy as np
import pytest

from srh_jax.checkpoints import formats
from srh_jax.export import stablehlo
from srh_jax import inference

H, W, MAX_DISP = 200, 250, 16


def test_round_trip(tmp_path, capsys):
  variables = formats.random_variables(0)
  formats.save_variables(tmp_path / "ckpt", variables, {"max_disp": 192, "aggregation": "srh"})
  out = tmp_path / "srhnet.jax"
  stablehlo.main([str(out), "--checkpoint", str(tmp_path / "ckpt"), "--height", str(H), "--width",
               str(W), "--max_disp", str(MAX_DISP)])
  assert f"uint8 (B, {H}, {W}, 3) x 2 -> disparity (B, {H}, {W})" in capsys.readouterr().out

  # Only jax is needed to run the file.
  exported = jax.export.deserialize(out.read_bytes())
  rng = np.random.default_rng(0)
  left = rng.integers(0, 256, (1, H, W, 3), dtype=np.uint8)
  right = np.roll(left, -4, axis=2)
  disparity = np.asarray(exported.call(left, right))
  expected = inference.predict(variables, left, right, max_disp=MAX_DISP, regression="streaming")
  assert disparity.shape == (1, H, W)
  # predict standardises in numpy, the exported function in XLA: float32 rounding apart.
  np.testing.assert_allclose(disparity, expected, atol=1e-3)
  # The batch size is symbolic (another batch size would compile the function again).
  assert not isinstance(exported.in_avals[0].shape[0], int)
  assert exported.in_avals[0].shape[1:] == (H, W, 3)


def test_bad_max_disp(capsys):
  with pytest.raises(SystemExit):
    stablehlo.main(["out.jax", "--checkpoint", "none", "--height", "8", "--width", "8",
                 "--max_disp", "18"])
  assert "multiple of 4" in capsys.readouterr().err
