"""Latency and peak memory of srh-predict, StereoSGBM and the release on one CPU at common sizes.

  PYTHONPATH=. python benchmarks/latency.py [--sizes=480x640,720x1280,1080x1920] \
      [--checkpoint=WEIGHTS] [--release_dir=SRHNET] [--out=benchmarks/results/latency.md]

Each size gets a procedural pair (`synthetic.generate`, train style, photometry on) whose
disparities span [0, width / 8), about what a rig with a 10-12 cm baseline sees at a few
metres, written as PNGs twice (pairs a and b, so that the second runs compiled). Each way runs
in a fresh process, as a user would run it:

- `srh-predict` at its defaults (the weights' max_disp, scale 1), `--npy`;
- `srh-predict --max_disp auto --scale auto` (the range from the matches, downscaled to the
  weights' range where it is over 1.5x that);
- StereoSGBM (`srh_jax.evaluation.baselines.sgbm`, max_disp the pair's true range);
- with --release_dir, the authors' PyTorch release (`benchmarks/vs_release.py`'s worker, random
  weights: time does not depend on them) on the image padded to a multiple of 16, as its
  test_img.py pads, at the max_disp srh-predict's defaults use, float32, 2 threads.

Seconds per pair: srh-predict's own report of the second pair (reading the images, the range
and the network; compilation is in the first), SGBM's second call and the release's second
forward pass (the network alone: no image reading). Peak RSS: the process's (`os.wait4`'s
ru_maxrss, or the release worker's own getrusage), compilation included. The table goes to
stdout and --out.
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
from benchmarks import vs_release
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
  parser.add_argument("--release_dir", help="checkout of hongzhidu/SRHNet (models/SHRNet.py)")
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
      default_max_disp = None
      ways = {"srh-predict": cli, "srh-predict --max_disp auto --scale auto":
              cli + ["--max_disp", "auto", "--scale", "auto"]}
      for way, command in ways.items():
        out, rss, wall = _run(command, env)
        last = [line for line in out.splitlines() if line.startswith("b: ")][-1]
        seconds = float(re.search(r"([\d.]+) s$", last).group(1))
        max_disp = re.search(r"max_disp (\d+)", last).group(1)
        default_max_disp = default_max_disp or int(max_disp)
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
      if args.release_dir:
        config = {"release_dir": os.path.abspath(args.release_dir), "mode": "eval",
                  "threads": 2, "warmup": 1, "runs": 1, "max_disp": default_max_disp,
                  "height": -(-height // 16) * 16, "width": -(-width // 16) * 16}
        result = vs_release.measure("release", config, timeout=1800)
        if "error" in result:
          raise RuntimeError(f"the release at {width}x{height}: {result['error']}")
        rows.append(f"| {width}x{height} | release (PyTorch, {config['width']}x"
                    f"{config['height']}) | {default_max_disp} | {result['wall_s']:.2f} | "
                    f"{result['peak_rss_bytes'] / common.GIB:.2f} | - |")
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
