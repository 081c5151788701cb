"""XLA's and oneDNN's convolutions on the SRH step's shapes (256x512 input), inside a scan.

For each 3x3 convolution shape of one SRH step at 256x512 (1/4 scale 64x128, 1/8 and 1/16):
the time of the forward, and of the forward with its two gradients ("grads": input and
kernel, from `jax.vjp`), on each
backend (`srh_jax.ops.conv.conv_backend`), for float32 and bfloat16. Each figure is the
fastest of --repeats runs of a 20-step scan whose steps depend on each other (so that XLA
cannot hoist the convolution), divided by 20.

  PYTHONPATH=. python benchmarks/conv_backends.py --dtypes float32,bfloat16
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import common
from srh_jax.ops import conv

# (h, w, Cin, Cout, stride) of the SRH step's convolutions at 256x512.
SHAPES = [(64, 128, 32, 64, 1), (64, 128, 32, 32, 1), (64, 128, 64, 32, 1), (64, 128, 32, 48, 2),
          (32, 64, 48, 96, 1), (32, 64, 48, 48, 1), (32, 64, 96, 48, 1), (32, 64, 48, 64, 2),
          (16, 32, 64, 128, 1), (16, 32, 64, 64, 1), (16, 32, 128, 64, 1), (64, 128, 32, 8, 1),
          (64, 128, 8, 1, 1)]
STEPS = 20


def seconds(backend, kind, x, kernel, stride, repeats):
  """Per-step seconds of `kind` ("forward" or "gradients") in a dependent scan."""
  def body(carry, _):
    with conv.conv_backend(backend):
      xs = x + carry.astype(x.dtype)
      if kind == "forward":
        y = conv.conv(xs, kernel, stride)
        return y[0, 0, 0, 0].astype(jnp.float32) * 1e-9, None
      y, vjp = jax.vjp(lambda a, k: conv.conv(a, k, stride), xs, kernel)
      dx, dk = vjp(y * 1e-3)  # a cotangent XLA cannot fold (a constant one it simplifies)
      return (dx[0, 0, 0, 0] + dk[0, 0, 0, 0]).astype(jnp.float32) * 1e-9, None

  fn = jax.jit(lambda: jax.lax.scan(body, jnp.float32(0), None, length=STEPS)[0])
  jax.block_until_ready(fn())
  walls = []
  for _ in range(repeats):
    start = time.perf_counter()
    jax.block_until_ready(fn())
    walls.append(time.perf_counter() - start)
  return min(walls) / STEPS


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--dtypes", type=common.csv(str), default="float32,bfloat16")
  parser.add_argument("--repeats", type=int, default=5)
  args = parser.parse_args()
  rng = np.random.default_rng(0)
  print(f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {common.machine()['cpu']}, "
        f"ms per convolution (fastest of {args.repeats} x {STEPS}-step scans)\n")
  print("| dtype | map | Cin -> Cout | stride | GFLOP | XLA fwd | oneDNN fwd | XLA grads | "
        "oneDNN grads | fwd speed-up | grads speed-up |\n|" + "---|" * 11)
  totals = {}
  for dtype in args.dtypes:
    for h, w, cin, cout, stride in SHAPES:
      x = jnp.asarray(rng.normal(size=(1, h, w, cin)), dtype)
      kernel = jnp.asarray(rng.normal(size=(3, 3, cin, cout)) * 0.1, dtype)
      t = {(b, k): seconds(b, k, x, kernel, stride, args.repeats)
           for b in ("xla", "onednn") for k in ("forward", "gradients")}
      for key, value in t.items():
        totals[(dtype,) + key] = totals.get((dtype,) + key, 0.0) + value
      gflop = 2 * h * w * 9 * cin * cout / stride ** 2 / 1e9
      print(f"| {dtype} | {h}x{w} | {cin} -> {cout} | {stride} | {gflop:.3f} | "
            f"{1e3 * t['xla', 'forward']:.3f} | {1e3 * t['onednn', 'forward']:.3f} | "
            f"{1e3 * t['xla', 'gradients']:.3f} | {1e3 * t['onednn', 'gradients']:.3f} | "
            f"{t['xla', 'forward'] / t['onednn', 'forward']:.2f}x | "
            f"{t['xla', 'gradients'] / t['onednn', 'gradients']:.2f}x |", flush=True)
  for dtype in args.dtypes:
    tot = lambda b, k: 1e3 * totals[(dtype, b, k)]
    print(f"| {dtype} | all | | | | {tot('xla', 'forward'):.2f} | {tot('onednn', 'forward'):.2f}"
          f" | {tot('xla', 'gradients'):.2f} | {tot('onednn', 'gradients'):.2f} | "
          f"{tot('xla', 'forward') / tot('onednn', 'forward'):.2f}x | "
          f"{tot('xla', 'gradients') / tot('onednn', 'gradients'):.2f}x |")


if __name__ == "__main__":
  main()
