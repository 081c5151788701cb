"""Bad srh-predict invocations and training configs end as one line, before the model runs.

The cases are tests/fuzz_cli.py's; the model is stubbed there, so these take seconds. Two
subprocesses check what a user sees from the real entry points: one line and exit status 2.
"""

import contextlib
import os
import subprocess
import sys

import numpy as np
import pytest

from tests import fuzz_cli
from srh_jax.data import readers

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def root(tmp_path_factory):
  folder = str(tmp_path_factory.mktemp("cli_inputs"))
  fuzz_cli.make_files(folder)
  return folder


def _run(argv, valid=False):
  with contextlib.ExitStack() as stack:
    for patch in fuzz_cli.predict_stubs(valid):
      stack.enter_context(patch)
    return fuzz_cli.run_predict_case(argv)


def test_every_bad_invocation_is_one_line_before_the_model(root):
  results = {name: _run(argv) for name, argv in fuzz_cli.predict_cases(root)
             if not name.startswith("valid")}
  wrong = {name: r for name, r in results.items() if r[0] != "one_line_error"}
  assert not wrong, wrong
  # Spot checks that the line names the problem.
  assert "L/a.jpg and " in results["two inputs, one stem"][1]
  assert "a.png would both write" in results["two inputs, one stem"][1]
  assert "nope.png does not exist" in results["missing left"][1]
  assert "--focal must be a finite number above 0, got 0.0" in results["--focal 0"][1]
  assert "--scale must be a finite number above 0 or a sequence of them, got (nan,)" in results["--scale nan"][1]
  assert "short.txt: cam0='[100]'" in results["calib cam0=[100]"][1]
  assert "corrupt cannot be read" in results["--checkpoint corrupt"][1]
  assert "out_file" in results["--out is a file"][1]


def test_images_one_pixel_high_or_wide_are_valid(root):
  cases = dict(fuzz_cli.predict_cases(root))
  for name, written in (("valid: 1 pixel high", ("h1.pfm", "h1_color.png")),
                        ("valid: 1 pixel wide", ("w1.npy", "w1_depth.pfm"))):
    outcome, message = _run(cases[name], valid=True)
    assert outcome == "exit_0", (name, message)
    for filename in written:
      assert os.path.isfile(os.path.join(root, "out", filename)), filename
  np.testing.assert_array_equal(readers.read_pfm(os.path.join(root, "out", "h1.pfm")),
                                np.zeros((1, 97), np.float32))


def test_every_bad_config_is_named_before_the_model(tmp_path):
  wrong = {}
  for name, changes in fuzz_cli.config_cases():
    outcome, message = fuzz_cli.run_config_case(changes, str(tmp_path / name))
    field = list(changes)[-1].split(".")[-1]  # the one the message names (root, not name)
    if outcome != "one_line_error" or field not in message:
      wrong[name] = (outcome, message)
  assert not wrong, wrong


@pytest.mark.parametrize("command, line", [
    (["-m", "srh_jax.cli", "missing_l.png", "missing_r.png", "--pfm", "--random_init", "0"],
     "srh-predict: error: missing_l.png does not exist"),
    (["train.py", "--workdir", "{tmp}", "--config.num_workers=-1"],
     "train.py: error: config.num_workers must be 0"),
])
def test_entry_points_print_one_line_and_exit_2(tmp_path, command, line):
  command = [c.replace("{tmp}", str(tmp_path / "w")) for c in command]
  result = subprocess.run([sys.executable, *command], cwd=ROOT, capture_output=True, text=True,
                          timeout=300, env={**os.environ, "PYTHONPATH": ROOT})
  assert result.returncode == 2, result.stderr[-2000:]
  assert "Traceback" not in result.stderr
  assert result.stderr.strip().splitlines()[-1].startswith(line), result.stderr[-2000:]
