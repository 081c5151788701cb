"""oneDNN's three convolutions on the recipe's shapes: forward, backward data, backward weights.

  PYTHONPATH=. python benchmarks/conv_gradients.py [--out=benchmarks/results/conv_gradients.md]

Each call jitted alone, fastest of 7 after a warm-up, float32, the feature extractor's shapes
at batch 2 (a view pair) and the sweep's at batch 1 (256x256 crops); GFLOP/s from 2 B H W Cin
Cout 9. Where backward weights runs far below the forward, its kernel is the limit of the
training step (docs/performance.md, "The recipe's training step").
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import common
from srh_jax.ops import onednn

# (B, H, W, Cin, Cout, dilation), 3x3 kernels, padding = dilation.
SHAPES = [(2, 64, 64, 320, 128, 1), (2, 64, 64, 128, 128, 1), (2, 64, 64, 128, 128, 2),
          (2, 64, 64, 64, 64, 1), (2, 128, 128, 32, 32, 1), (1, 64, 64, 96, 64, 1),
          (1, 32, 32, 96, 96, 1), (1, 16, 16, 128, 128, 1)]


def fastest(fn, *args, runs=7):
  fn(*args).block_until_ready()
  times = []
  for _ in range(runs):
    start = time.perf_counter()
    fn(*args).block_until_ready()
    times.append(time.perf_counter() - start)
  return min(times)


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--out", default="benchmarks/results/conv_gradients.md")
  args = parser.parse_args()
  rng = np.random.default_rng(0)
  cpu = common.machine()
  lines = [common.report_header("benchmarks/conv_gradients.py", None) +
           f"; {cpu['cpu']}, {cpu['cores']} cores, load {common.load_average()[0]:.1f}", "",
           "| B, H, W, Cin -> Cout, dilation | forward ms (GFLOP/s) | backward data ms | "
           "backward weights ms |", "|---|---:|---:|---:|"]
  for b, h, w, cin, cout, d in SHAPES:
    x = jnp.asarray(rng.random((b, h, w, cin)), jnp.float32)
    kernel = jnp.asarray(rng.random((3, 3, cin, cout)), jnp.float32)
    grad = jnp.asarray(rng.random((b, h, w, cout)), jnp.float32)
    gflop = 2 * b * h * w * cin * cout * 9 / 1e9
    cells = []
    for fn, operands in (
        (lambda x, k: onednn.conv(x, k, 1, d, d), (x, kernel)),
        (lambda g, k: onednn.conv_backward_data(g, k, x.shape, 1, d, d), (grad, kernel)),
        (lambda x, g: onednn.conv_backward_weights(x, g, kernel.shape, 1, d, d), (x, grad))):
      seconds = fastest(jax.jit(fn), *operands)
      cells.append(f"{seconds * 1e3:.2f} ({gflop / seconds:.0f})")
    lines.append(f"| {b}, {h}, {w}, {cin} -> {cout}, {d} | " + " | ".join(cells) + " |")
  print("\n".join(lines))
  common.append_report(args.out, lines)


if __name__ == "__main__":
  main()
