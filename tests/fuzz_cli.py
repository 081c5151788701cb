"""Bad invocations of srh-predict and bad training configs: is each a one-line error?

Each predict case runs `cli.console_main(argv)` in this process on small files written to a
temporary folder; the model (random weights and the prediction) is replaced by stubs that
record that they were reached, so a check that comes after the model's work shows, and the
cases run in seconds. Each config case runs `train.loop.train_and_evaluate` with the training
programs replaced by a stub likewise; train.py prints the ValueError or OSError it raises as one
line with exit status 2 (a subprocess test in tests/test_cli_errors.py checks that).

Outcomes: "one_line_error" (non-zero exit, one line naming the problem, the model not reached),
"traceback" (an exception escaped), "model_reached" (the error, if any, came after the model's
work began), "exit_0" (no error: a silent loss for a bad case, the expected outcome for a valid
one, listed separately).

Run:
  .venv/bin/python -m tests.fuzz_cli
"""

import contextlib
import io as stdio
import os
import tempfile
import unittest.mock

import cv2
import numpy as np

from configs import synthetic
from srh_jax.checkpoints import formats
from srh_jax import cli
from srh_jax import inference
from srh_jax.train import loop as train_loop
from srh_jax.train import step as train_step

OUTCOMES = ("one_line_error", "traceback", "model_reached", "exit_0")
_CALIB = "cam0=[700 0 40; 0 700 30; 0 0 1]\ndoffs=0\nbaseline=100\nndisp=16\n"


class ModelReached(Exception):
  """Raised by the stubs of the model's work."""


def _write(path, data):
  os.makedirs(os.path.dirname(path), exist_ok=True)
  with open(path, "wb") as f:
    f.write(data)


def _png(h=60, w=80, seed=0, dtype=np.uint8):
  top = 256 if dtype == np.uint8 else 65536
  image = np.random.default_rng(seed).integers(0, top, (h, w, 3)).astype(dtype)
  return cv2.imencode(".png", image)[1].tobytes()


def make_files(root):
  """Writes the inputs the cases refer to under `root`."""
  j = lambda *p: os.path.join(root, *p)
  jpeg = cv2.imencode(".jpg", np.full((60, 80, 3), 99, np.uint8))[1].tobytes()
  for side in ("L", "R"):
    _write(j(side, "a.png"), _png())
    _write(j(side, "a.jpg"), jpeg)  # the same stem as a.png
    _write(j("one", side, "p.png"), _png())
    _write(j("thin", side, "h1.png"), _png(h=1, w=97))
    _write(j("thin", side, "w1.png"), _png(h=83, w=1))
  _write(j("L2", "a.png"), _png())
  _write(j("R2", "b.png"), _png())
  os.makedirs(j("empty_l"))
  os.makedirs(j("empty_r"))
  _write(j("size", "l.png"), _png())
  _write(j("size", "r.png"), _png(w=72))
  _write(j("deep", "l.png"), _png(dtype=np.uint16))
  _write(j("bad", "text.png"), b"not an image")
  _write(j("bad", "cut.png"), _png()[:3000])
  _write(j("bad", "cut.jpg"), jpeg[:len(jpeg) * 2 // 3])
  _write(j("one", "L", "calib.txt"), _CALIB.encode())
  for name, text in (("binary.txt", "cam0=\xff\xfe\n"),
                     ("short.txt", _CALIB.replace("[700 0 40; 0 700 30; 0 0 1]", "[100]")),
                     ("nan.txt", _CALIB.replace("baseline=100", "baseline=nan")),
                     ("dup.txt", _CALIB + "baseline=5\n"),
                     ("zero.txt", _CALIB.replace("[700", "[0"))):
    _write(j("calib", name), text.encode("latin-1"))
  _write(j("out_file"), b"a file, not a folder")
  _write(j("corrupt", "checkpoints", "1", "state", "garbage"), b"{")
  _write(j("garbage.pth"), b"not a torch file")


def predict_cases(root):
  """(name, argv) of bad srh-predict invocations, and of valid ones (names start with 'valid')."""
  j = lambda *p: os.path.join(root, *p)
  pair = [j("one", "L", "p.png"), j("one", "R", "p.png")]
  run = ["--random_init", "0", "--max_disp", "16", "--out", j("out")]
  return [
      ("missing left", [j("nope.png"), pair[1], "--pfm", *run]),
      ("missing right", [pair[0], j("nope.png"), "--pfm", *run]),
      ("file and folder", [pair[0], j("R"), "--pfm", *run]),
      ("glob counts differ", [j("L", "*"), j("R", "*.png"), "--pfm", *run]),
      ("glob matches nothing", [j("L", "*.bmp"), j("R", "*.bmp"), "--pfm", *run]),
      ("folder lacks a right image", [j("L2"), j("R2"), "--pfm", *run]),
      ("empty folders", [j("empty_l"), j("empty_r"), "--pfm", *run]),
      ("text as image", [j("bad", "text.png"), pair[1], "--pfm", *run]),
      ("truncated PNG", [j("bad", "cut.png"), pair[1], "--pfm", *run]),
      ("truncated JPEG", [pair[0], j("bad", "cut.jpg"), "--pfm", *run]),
      ("16-bit image", [j("deep", "l.png"), pair[1], "--pfm", *run]),
      ("different sizes", [j("size", "l.png"), j("size", "r.png"), "--pfm", *run]),
      ("two inputs, one stem", [j("L"), j("R"), "--pfm", *run]),
      ("output is an input", [*pair, "--png", "--random_init", "0", "--max_disp", "16",
                              "--out", j("one", "L")]),
      ("--out is a file", [*pair, "--pfm", "--random_init", "0", "--out", j("out_file")]),
      ("--out under a file", [*pair, "--pfm", "--random_init", "0", "--out",
                              j("out_file", "sub")]),
      ("--focal 0", [*pair, "--depth", "--focal", "0", "--baseline", "100", *run]),
      ("--focal nan", [*pair, "--depth", "--focal", "nan", "--baseline", "100", *run]),
      ("--baseline -1", [*pair, "--ply", "--focal", "700", "--baseline", "-1", *run]),
      ("--doffs inf", [*pair, "--depth", "--focal", "7", "--baseline", "1", "--doffs", "inf",
                       *run]),
      ("--focal alone", [*pair, "--depth", "--focal", "700", *run]),
      ("--calib and --focal", [*pair, "--depth", "--calib", "auto", "--focal", "7",
                               "--baseline", "1", *run]),
      ("--depth without calibration", [*pair, "--depth", *run]),
      ("--calib missing", [*pair, "--depth", "--calib", j("nope.txt"), *run]),
      ("--calib auto, none there", [j("L", "a.png"), j("R", "a.png"), "--depth", "--calib",
                                    "auto", *run]),
      ("calib not UTF-8", [*pair, "--depth", "--calib", j("calib", "binary.txt"), *run]),
      ("calib cam0=[100]", [*pair, "--depth", "--calib", j("calib", "short.txt"), *run]),
      ("calib baseline=nan", [*pair, "--depth", "--calib", j("calib", "nan.txt"), *run]),
      ("calib duplicate key", [*pair, "--depth", "--calib", j("calib", "dup.txt"), *run]),
      ("calib focal 0", [*pair, "--ply", "--calib", j("calib", "zero.txt"), *run]),
      ("--max_disp 15", [*pair, "--pfm", "--random_init", "0", "--max_disp", "15"]),
      ("--scale 0", [*pair, "--pfm", "--random_init", "0", "--scale", "0"]),
      ("--scale nan", [*pair, "--pfm", "--random_init", "0", "--scale", "nan"]),
      ("--scale 1,abc", [*pair, "--pfm", "--random_init", "0", "--scale", "1,abc"]),
      ("--max_disp -4", [*pair, "--pfm", "--random_init", "0", "--max_disp", "-4"]),
      ("--png with max_disp 256", [*pair, "--png", "--random_init", "0", "--max_disp", "256",
                                   "--out", j("out")]),
      ("--checkpoint missing", [*pair, "--pfm", "--checkpoint", j("nowhere"), "--out", j("out")]),
      ("--checkpoint corrupt", [*pair, "--pfm", "--checkpoint", j("corrupt"), "--out", j("out")]),
      ("--checkpoint not torch", [*pair, "--pfm", "--checkpoint", j("garbage.pth"),
                                  "--out", j("out")]),
      ("no outputs", [*pair, *run]),
      ("--color_scale abc", [*pair, "--color", "--color_scale", "abc", *run]),
      ("valid: 1 pixel high", [j("thin", "L", "h1.png"), j("thin", "R", "h1.png"), "--pfm",
                               "--color", *run]),
      ("valid: 1 pixel wide", [j("thin", "L", "w1.png"), j("thin", "R", "w1.png"), "--npy",
                               "--depth", "--focal", "7", "--baseline", "1", *run]),
  ]


def _stub_predict(variables, left, right, **kwargs):
  del variables, right, kwargs
  raise ModelReached(f"the model ran on a {left.shape[1]}x{left.shape[0]} pair")


def run_predict_case(argv):
  """(outcome, stderr) of `cli.console_main(argv)` with the model stubbed.

  For a valid case the stub returns zeros, so the outputs are written and the run exits 0.
  """
  stderr = stdio.StringIO()
  with contextlib.redirect_stderr(stderr), contextlib.redirect_stdout(stdio.StringIO()):
    try:
      cli.console_main(argv)
    except SystemExit as e:
      if e.code:
        lines = stderr.getvalue().strip().splitlines()
        clear = lines and lines[-1].startswith("srh-predict: error: ")
        return ("one_line_error" if clear else "traceback"), stderr.getvalue()
      return "exit_0", stderr.getvalue()
    except ModelReached as e:
      return "model_reached", str(e)
    except Exception as e:  # pylint: disable=broad-except  (counting them is the point)
      return "traceback", f"{type(e).__name__}: {e}"
  return "exit_0", stderr.getvalue()


def predict_stubs(valid):
  """Patches replacing the weights and the model: zeros for valid cases, else ModelReached."""
  predict = ((lambda variables, left, right, **kw: np.zeros(left.shape[:2], np.float32))
             if valid else _stub_predict)
  return [unittest.mock.patch.object(inference, "predict", predict),
          unittest.mock.patch.object(formats, "random_variables", lambda seed, **kw: {})]


def config_cases():
  """(name, {config field: value}) of training configs that cannot run."""
  return [
      ("model.aggregation", {"model.aggregation": "transformer"}),
      ("loss_weights count", {"loss_weights": (1.0,)}),
      ("max_disp 15", {"max_disp": 15}),
      ("max_disp 0", {"max_disp": 0}),
      ("eval_max_disp 30", {"eval_max_disp": 30}),
      ("crop_size 250", {"crop_size": (250, 256)}),
      ("crop_size small", {"crop_size": (128, 128)}),
      ("crop_size 3-D", {"crop_size": (256, 256, 3)}),
      ("batch_size 0", {"batch_size": 0}),
      ("no steps", {"num_train_steps": 0, "num_epochs": 0}),
      ("log_every_steps 0", {"log_every_steps": 0}),
      ("checkpoint_every_steps 0", {"checkpoint_every_steps": 0}),
      ("keep_checkpoints 0", {"keep_checkpoints": 0}),
      ("eval_aggregate", {"eval_aggregate": "median"}),
      ("num_workers -1", {"num_workers": -1}),
      ("synthetic_length 0", {"data.synthetic_length": 0}),
      ("synthetic_val_length 0", {"data.synthetic_val_length": 0}),
      ("data.name", {"data.name": "imagenet"}),
      ("data.root empty", {"data.name": "kitti2015", "data.root": ""}),
      ("data.root missing", {"data.name": "kitti2015", "data.root": "/nonexistent/kitti"}),
      ("train_split", {"train_split": "everything"}),
      ("eval_split", {"eval_split": "val_ood_x"}),
      ("init_checkpoint missing", {"init_checkpoint": "/nonexistent/run"}),
      ("learning_rate 0", {"learning_rate": 0.0}),
      ("learning_rate nan", {"learning_rate": float("nan")}),
      ("model.dtype", {"model.dtype": "float17"}),
      ("model.conv_backend", {"model.conv_backend": "cuda"}),
      ("model.regression", {"model.regression": "median"}),
      ("model unknown field", {"model.depth": 3}),
  ]


def _tiny_config(changes):
  config = synthetic.get_config()
  config.max_disp = 16
  config.num_train_steps = 2
  config.progress_bar = False
  config.update_from_flattened_dict(changes)  # unknown leaf names are added, as a typo would be
  return config


def run_config_case(changes, workdir):
  """(outcome, message) of training with `changes`, the training programs stubbed."""
  def stub(*args, **kwargs):
    raise ModelReached("the training programs were built")

  with unittest.mock.patch.object(train_step, "make_programs", stub):
    try:
      train_loop.train_and_evaluate(_tiny_config(changes), workdir)
    except (ValueError, OSError) as e:
      return "one_line_error", str(e)
    except ModelReached as e:
      return "model_reached", str(e)
    except Exception as e:  # pylint: disable=broad-except
      return "traceback", f"{type(e).__name__}: {e}"
  return "exit_0", ""


def run_all():
  """{"predict": [(name, outcome, message)], "config": [...]} over every case."""
  results = {"predict": [], "config": []}
  with tempfile.TemporaryDirectory() as root:
    make_files(root)
    for name, argv in predict_cases(root):
      with contextlib.ExitStack() as stack:
        for patch in predict_stubs(valid=name.startswith("valid")):
          stack.enter_context(patch)
        outcome, message = run_predict_case(argv)
      results["predict"].append((name, outcome, message.strip().replace(root, "")))
    for name, changes in config_cases():
      outcome, message = run_config_case(changes, os.path.join(root, "workdir", name))
      results["config"].append((name, outcome, message.replace(root, "")))
  return results


def main():
  cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
  for kind, rows in run_all().items():
    bad = [r for r in rows if not r[0].startswith("valid")]
    counts = {k: sum(r[1] == k for r in bad) for k in OUTCOMES}
    print(f"{len(bad)} bad {kind} cases: " +
          " / ".join(f"{counts[k]} {k.replace('_', ' ')}" for k in OUTCOMES))
    for name, outcome, message in rows:
      print(f"  {outcome:15s} {name}: {message.splitlines()[-1] if message else ''}"[:200])


if __name__ == "__main__":
  main()
