"""Tests for the ONNX export: the file, run in onnxruntime, gives `srh_jax.predict`'s disparity.

The conversion tests need the onnx extra (jax2onnx, onnxruntime) and skip without it, unless
SRH_REQUIRE_ONNX is set (CI sets it), where they fail instead.
"""

import importlib.util
import os

import numpy as np
import pytest

from srh_jax.checkpoints import formats
from srh_jax.checkpoints import pretrained
from srh_jax.data import synthetic
from srh_jax.export import onnx as onnx_export
from srh_jax.export import stablehlo
from srh_jax import inference

_MISSING = [name for name in ("jax2onnx", "onnx", "onnxruntime")
            if importlib.util.find_spec(name) is None]
if _MISSING and os.environ.get("SRH_REQUIRE_ONNX"):
  raise RuntimeError(f"SRH_REQUIRE_ONNX is set but {', '.join(_MISSING)} cannot be imported: "
                     "pip install -e '.[onnx]'")
needs_onnx = pytest.mark.skipif(bool(_MISSING), reason=f"not installed: {_MISSING}")

H, W, MAX_DISP = 64, 128, 16


def _float64_standardize(image):
  """The release's formula: float64 mean and std over (H, W) per channel."""
  image = image.astype(np.float64)
  centred = image - image.mean(axis=(-3, -2), keepdims=True)
  return centred / np.sqrt((centred ** 2).mean(axis=(-3, -2), keepdims=True))


def test_standardize_matches_float64():
  rng = np.random.default_rng(1)
  # A bright, low-contrast channel: the float32 mean's rounding is large against the spread.
  image = np.stack([rng.integers(0, 256, (H, W)), rng.integers(250, 256, (H, W)),
                    rng.integers(0, 2, (H, W))], -1).astype(np.uint8)
  got = np.asarray(onnx_export.standardize(image))
  assert got.dtype == np.float32
  np.testing.assert_allclose(got, _float64_standardize(image), rtol=1e-6, atol=1e-6)


def _random_pair():
  rng = np.random.default_rng(0)
  left = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
  return left, np.roll(left, -4, axis=1)


def _out_of_style_pair():
  """The top-left H x W of an out-of-style procedural pair (the validation split's style)."""
  sample = synthetic.SyntheticDataset(seed=3, length=1, height=256, width=256, max_disp=64,
                                      style="out_of_style")[0]
  return sample["left"][:H, :W], sample["right"][:H, :W]


# weights -> (loader of (variables, model_config), the pair, the bound on |ONNX - predict|
# in px). The shipped weights are the case (0.01 px); random weights amplify less, so
# the bound there is tighter.
CASES = {
    "random": (lambda: (formats.random_variables(0), {"max_disp": 192, "aggregation": "srh"}),
               _random_pair, 1e-3),
    "shipped": (pretrained.load, _out_of_style_pair, 1e-2),
}


@needs_onnx
@pytest.mark.parametrize("weights", sorted(CASES))
def test_onnx_matches_predict(tmp_path, capfd, weights):
  import onnx  # pylint: disable=import-outside-toplevel
  import onnxruntime  # pylint: disable=import-outside-toplevel
  if weights == "shipped" and not pretrained.WEIGHTS.exists():
    pytest.skip("no shipped weights in this checkout")
  load, pair, bound = CASES[weights]
  variables, model_config = load()
  formats.save_variables(tmp_path / "ckpt", variables, model_config)
  out = tmp_path / "srhnet.onnx"
  stablehlo.main([str(out), "--format", "onnx", "--checkpoint", str(tmp_path / "ckpt"),
               "--height", str(H), "--width", str(W), "--max_disp", str(MAX_DISP)])
  assert f"({H}, {W}, 3) -> disparity ({H}, {W})" in capfd.readouterr().out
  # The disparity sweep stays one loop (unrolled, the file would grow with max_disp).
  assert [node.op_type for node in onnx.load(out).graph.node].count("Loop") == 1

  # The file is valid and its shapes consistent by ONNX's own checks, strict mode.
  loaded = onnx.load(out)
  onnx.checker.check_model(loaded, full_check=True)
  onnx.shape_inference.infer_shapes(loaded, check_type=True, strict_mode=True)

  # Loading it logs no warning or error (onnxruntime writes its log to the stderr descriptor):
  # no "Removing initializer ... not used by any node", no "Error merging shape info".
  capfd.readouterr()
  options = onnxruntime.SessionOptions()
  options.log_severity_level = 1  # info and above
  session = onnxruntime.InferenceSession(str(out), options, providers=["CPUExecutionProvider"])
  log = capfd.readouterr().err
  assert "[I:onnxruntime" in log  # the log is captured at all
  assert not [line for line in log.splitlines() if "[W:onnxruntime" in line or
              "[E:onnxruntime" in line], log[:2000]
  assert [(i.name, i.shape, i.type) for i in session.get_inputs()] == [
      ("left", [H, W, 3], "tensor(uint8)"), ("right", [H, W, 3], "tensor(uint8)")]
  assert [(o.name, o.shape, o.type) for o in session.get_outputs()] == [
      ("disparity", [H, W], "tensor(float)")]

  left, right = pair()
  disparity, = session.run(None, {"left": left, "right": right})
  expected = inference.predict(variables, left, right, max_disp=MAX_DISP, regression="streaming",
                               **formats.model_options(model_config))
  # The two standardisations differ by float32 rounding only.
  np.testing.assert_allclose(disparity, expected, atol=bound)
  # The comparison tells pairs apart: the swapped pair's disparity is another.
  swapped, = session.run(None, {"left": right, "right": left})
  assert np.abs(swapped - expected).max() > 0.01


def test_too_large_for_onnx(capsys):
  with pytest.raises(SystemExit):
    stablehlo.main(["out.onnx", "--format", "onnx", "--checkpoint", "none", "--height", "4000",
                 "--width", "4000", "--max_disp", "16"])
  assert "--height x --width 4000x4000" in capsys.readouterr().err
