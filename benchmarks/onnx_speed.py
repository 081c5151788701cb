"""The ONNX export in onnxruntime against `srh_jax.predict` (jit, XLA's and oneDNN's convolutions).

For each max_disp: random weights (`formats.random_variables`) exported with
`export.onnx_model` at --size, one random uint8 pair; the seconds of one pair, uint8 in and
disparity out (standardisation, padding and crop included on both sides), fastest of
--repeats runs after a warm-up run; and the largest difference of the ONNX disparity from
predict's with XLA's convolutions. Needs the onnx extra. Prints a table and writes it to --out.

  PYTHONPATH=. python benchmarks/onnx_speed.py --size 256x512 --max_disps 64,192
"""

import argparse
import os
import time

import numpy as np
import onnxruntime

from benchmarks import common
from srh_jax.checkpoints import formats
from srh_jax.export import stablehlo
from srh_jax import inference
from srh_jax.ops import conv


def fastest(fn, repeats):
  """Seconds of the fastest of `repeats` calls of fn() after one warm-up call, and its result."""
  result = fn()
  walls = []
  for _ in range(repeats):
    start = time.perf_counter()
    fn()
    walls.append(time.perf_counter() - start)
  return min(walls), result


def rows_for(max_disp, height, width, repeats, backends):
  """The table rows of one max_disp: onnxruntime, then predict on each backend."""
  variables = formats.random_variables(0)
  rng = np.random.default_rng(0)
  left = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
  right = np.roll(left, -8, axis=1)
  start = time.perf_counter()
  model = stablehlo.onnx_model(variables, height, width, max_disp, regression="streaming")
  convert_s = time.perf_counter() - start
  options = onnxruntime.SessionOptions()
  options.log_severity_level = 3
  session = onnxruntime.InferenceSession(model.SerializeToString(), options,
                                         providers=["CPUExecutionProvider"])
  onnx_s, onnx_disp = fastest(lambda: session.run(None, {"left": left, "right": right})[0],
                              repeats)
  rows = [("onnxruntime", max_disp, onnx_s, 1.0, f"converted in {convert_s:.0f} s")]
  for backend in backends:
    try:
      conv.resolve_conv_backend(backend)
    except ValueError as e:
      rows.append((f"predict, {backend}", max_disp, None, None, str(e)))
      continue
    seconds, disp = fastest(lambda b=backend: inference.predict(
        variables, left, right, max_disp=max_disp, regression="streaming", conv_backend=b),
                            repeats)
    rows.append((f"predict, {backend}", max_disp, seconds, seconds / onnx_s,
                 f"max abs diff from onnxruntime {np.abs(disp - onnx_disp).max():.1e} px"))
  return rows


def table(rows, height, width, repeats):
  """The Markdown table of `rows`, under a line naming the machine, the load and versions."""
  m = common.machine()
  lines = [f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {m['cpu']}, {m['cores']} "
           f"cores, load (1 min) {os.getloadavg()[0]:.1f}, jax {m['jax']}, onnxruntime "
           f"{onnxruntime.__version__}; {height}x{width}, fastest of {repeats} after a warm-up",
           "", "| runtime | max_disp | s per pair | x onnxruntime's time | note |",
           "|---|---|---|---|---|"]
  for name, max_disp, seconds, ratio, note in rows:
    s = "" if seconds is None else f"{seconds:.3f}"
    r = "" if ratio is None else f"{ratio:.2f}"
    lines.append(f"| {name} | {max_disp} | {s} | {r} | {note} |")
  return "\n".join(lines) + "\n"


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--size", type=common.parse_size, default="256x512")
  parser.add_argument("--max_disps", type=common.csv(int), default="64,192")
  parser.add_argument("--backends", type=common.csv(str), default="xla,onednn")
  parser.add_argument("--repeats", type=int, default=3)
  parser.add_argument("--out", default="benchmarks/results/onnx_speed.md")
  args = parser.parse_args()
  height, width = args.size
  rows = []
  for max_disp in args.max_disps:
    rows += rows_for(max_disp, height, width, args.repeats, args.backends)
  text = table(rows, height, width, args.repeats)
  print(text)
  with open(args.out, "w") as f:
    f.write(text)


if __name__ == "__main__":
  main()
