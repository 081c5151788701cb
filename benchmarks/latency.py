"""Latency and peak memory of srh-predict and StereoSGBM on one CPU at common image sizes.

  PYTHONPATH=. python benchmarks/latency.py [--sizes=480x640,720x1280,1080x1920] \
      [--checkpoint=WEIGHTS] [--out=benchmarks/results/latency.md]

Each size gets a procedural pair (`synthetic.generate`, train style, photometry on) whose
disparities span [0, width / 8), about what a rig with a 10-12 cm baseline sees at a few
metres, written as PNGs twice (pairs a and b, so that the second runs compiled). Each way runs
in a fresh process, as a user would run it:

- `srh-predict` at its defaults (the weights' max_disp, scale 1), `--npy`;
- `srh-predict --max_disp auto --scale auto` (the range from the matches, downscaled to the
  weights' range where it is over 1.5x that);
- StereoSGBM (`srh_jax.evaluation.baselines.sgbm`, max_disp the pair's true range).

Seconds per pair: srh-predict's own report of the second pair (reading the images, the range
and the network; compilation is in the first), and SGBM's second call. Peak RSS: the process's
(`os.wait4`'s ru_maxrss), compilation included. The table goes to stdout and --out.
The authors' PyTorch release is not in this table (benchmarks/vs_release.py compares against
it at the model's level).
"""

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time

import cv2

from benchmarks import common
from srh_jax.checkpoints import pretrained
from srh_jax.data import synthetic

SGBM_SCRIPT = """
import sys, time, cv2
from srh_jax.evaluation import baselines
left, right = (cv2.cvtColor(cv2.imread(p), cv2.COLOR_BGR2RGB) for p in sys.argv[1:3])
times = []
for _ in range(2):
  start = time.perf_counter()
  baselines.sgbm(left, right, max_disp=int(sys.argv[3]))
  times.append(time.perf_counter() - start)
print(f"seconds {times[-1]:.3f}")
"""


def _run(command, env):
  """(stdout, peak RSS in bytes, wall seconds) of one fresh process; raises on failure."""
  start = time.perf_counter()
  process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env,
                             text=True)
  out = process.stdout.read()
  _, status, usage = os.wait4(process.pid, 0)
  process.returncode = os.waitstatus_to_exitcode(status)
  if process.returncode:
    raise RuntimeError(f"{' '.join(command)} failed ({process.returncode}):\n{out[-3000:]}")
  return out, usage.ru_maxrss * 1024, time.perf_counter() - start


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--sizes", type=common.csv(common.parse_size),
                      default="480x640,720x1280,1080x1920")
  parser.add_argument("--checkpoint", default=str(pretrained.WEIGHTS))
  parser.add_argument("--out", default="benchmarks/results/latency.md")
  args = parser.parse_args(argv)
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  env = {**os.environ, "PYTHONPATH": root + os.pathsep + os.environ.get("PYTHONPATH", "")}
  rows = []
  with tempfile.TemporaryDirectory() as tmp:
    for height, width in args.sizes:
      top = width // 8
      pair = synthetic.generate(1, 0, height, width, top)
      folder = os.path.join(tmp, f"{width}x{height}")
      for side in ("left", "right"):
        os.makedirs(os.path.join(folder, side))
        for name in ("a", "b"):
          cv2.imwrite(os.path.join(folder, side, name + ".png"),
                      cv2.cvtColor(pair[side], cv2.COLOR_RGB2BGR))
      cli = [sys.executable, "-m", "srh_jax.cli", os.path.join(folder, "left"),
             os.path.join(folder, "right"), "--checkpoint", args.checkpoint, "--npy", "--out",
             os.path.join(folder, "out")]
      ways = {"srh-predict": cli, "srh-predict --max_disp auto --scale auto":
              cli + ["--max_disp", "auto", "--scale", "auto"]}
      for way, command in ways.items():
        out, rss, wall = _run(command, env)
        last = [line for line in out.splitlines() if line.startswith("b: ")][-1]
        seconds = float(re.search(r"([\d.]+) s$", last).group(1))
        max_disp = re.search(r"max_disp (\d+)", last).group(1)
        rows.append(f"| {width}x{height} | {way} | {max_disp} | {seconds:.2f} | "
                    f"{rss / common.GIB:.2f} | {wall:.0f} |")
        print(rows[-1], flush=True)
      out, rss, wall = _run([sys.executable, "-c", SGBM_SCRIPT,
                             os.path.join(folder, "left", "a.png"),
                             os.path.join(folder, "right", "a.png"), str(top)], env)
      seconds = float(re.search(r"seconds ([\d.]+)", out).group(1))
      rows.append(f"| {width}x{height} | StereoSGBM | {-(-top // 16) * 16} | {seconds:.2f} | "
                  f"{rss / common.GIB:.2f} | {wall:.0f} |")
      print(rows[-1], flush=True)
  machine = common.machine()
  lines = [common.report_header("benchmarks/latency.py", argv), "",
           f"{machine['cpu']}, {machine['cores']} cores; load average "
           f"{common.load_average()[0]:.1f} at the end; procedural pairs with disparities in "
           "[0, width / 8)", "",
           "| size | way | max_disp | s / pair | peak RSS (GiB) | process wall s |",
           "|---|---|---:|---:|---:|---:|", *rows]
  print("\n".join(lines))
  common.append_report(args.out, lines)


if __name__ == "__main__":
  main()
