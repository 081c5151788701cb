"""XLA's and oneDNN's convolutions on the model's shapes, inside a scan.

For each 3x3 convolution shape of one SRH step at 256x512 (1/4 scale 64x128, 1/8 and 1/16;
`--shapes=step`), or each convolution shape of the feature extractor on a (--batch, --size)
input (`--shapes=features`, found by tracing it; "n" counts the layers of that shape): the
time of the forward, and of the forward with its two gradients ("grads": input and kernel,
from `jax.vjp`), on each backend (`srh_jax.ops.conv.conv_backend`), for float32 and
bfloat16. Each figure is the fastest of --repeats runs of a 20-step scan whose steps depend
on each other (so that XLA cannot hoist the convolution), divided by 20; the "all" rows sum
the shapes, each times its n.

  PYTHONPATH=. python benchmarks/conv_backends.py --dtypes float32,bfloat16
  PYTHONPATH=. python benchmarks/conv_backends.py --shapes=features --size=480x640 --batch=2
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import common
from srh_jax.ops import conv

# (h, w, Cin, Cout, stride) of the SRH step's 3x3 convolutions at 256x512.
STEP_SHAPES = [(64, 128, 32, 64, 1), (64, 128, 32, 32, 1), (64, 128, 64, 32, 1),
               (64, 128, 32, 48, 2), (32, 64, 48, 96, 1), (32, 64, 48, 48, 1),
               (32, 64, 96, 48, 1), (32, 64, 48, 64, 2), (16, 32, 64, 128, 1),
               (16, 32, 64, 64, 1), (16, 32, 128, 64, 1), (64, 128, 32, 8, 1),
               (64, 128, 8, 1, 1)]
STEPS = 20


def feature_shapes(batch, height, width):
  """{(B, h, w, Cin, Cout, k, stride, padding, dilation): count} of the feature extractor's
  convolutions on a (batch, height, width, 3) input, recorded from `conv.conv` while tracing."""
  from srh_jax.models import features
  found = {}
  original = conv.conv

  def record(x, kernel, stride=1, padding=1, dilation=1, add=None):
    key = (*x.shape, kernel.shape[-1], kernel.shape[0], stride, padding, dilation)
    found[key] = found.get(key, 0) + 1
    return original(x, kernel, stride, padding, dilation, add)

  model = features.FeatureExtractor()
  image = jax.ShapeDtypeStruct((batch, height, width, 3), jnp.float32)
  conv.conv = record
  try:
    jax.eval_shape(lambda x: model.init_with_output(jax.random.key(0), x), image)
  finally:
    conv.conv = original
  return found


def seconds(backend, kind, x, kernel, stride, padding, dilation, repeats):
  """Per-step seconds of `kind` ("forward" or "gradients") in a dependent scan."""
  c = lambda a, k: conv.conv(a, k, stride, padding, dilation)

  def body(carry, _):
    with conv.conv_backend(backend):
      xs = x + carry.astype(x.dtype)
      if kind == "forward":
        y = c(xs, kernel)
        return y[0, 0, 0, 0].astype(jnp.float32) * 1e-9, None
      y, vjp = jax.vjp(c, xs, kernel)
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
  parser.add_argument("--shapes", default="step", choices=("step", "features"))
  parser.add_argument("--size", type=common.parse_size, default=(256, 256),
                      help="the feature extractor's input, HxW (--shapes=features)")
  parser.add_argument("--batch", type=int, default=1, help="its batch (--shapes=features)")
  args = parser.parse_args()
  if args.shapes == "step":
    shapes = {(1, h, w, cin, cout, 3, stride, 1, 1): 1 for h, w, cin, cout, stride in STEP_SHAPES}
    what = "the SRH step's shapes at 256x512"
  else:
    shapes = feature_shapes(args.batch, *args.size)
    what = f"the feature extractor's shapes at batch {args.batch}, {args.size[0]}x{args.size[1]}"
  rng = np.random.default_rng(0)
  print(f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {common.machine()['cpu']}, "
        f"{what}, ms per convolution (fastest of {args.repeats} x {STEPS}-step scans)\n")
  print("| dtype | B | map | k | Cin -> Cout | stride | dilation | n | GFLOP | XLA fwd | "
        "oneDNN fwd | XLA grads | oneDNN grads | fwd speed-up | grads speed-up |\n|" +
        "---|" * 15)
  totals = {}
  for dtype in args.dtypes:
    for (b, h, w, cin, cout, k, stride, padding, dilation), n in shapes.items():
      x = jnp.asarray(rng.normal(size=(b, h, w, cin)), dtype)
      kernel = jnp.asarray(rng.normal(size=(k, k, cin, cout)) * 0.1, dtype)
      t = {(be, kind): seconds(be, kind, x, kernel, stride, padding, dilation, args.repeats)
           for be in ("xla", "onednn") for kind in ("forward", "gradients")}
      for key, value in t.items():
        totals[(dtype,) + key] = totals.get((dtype,) + key, 0.0) + n * value
      oh, ow = ((s + 2 * padding - dilation * (k - 1) - 1) // stride + 1 for s in (h, w))
      gflop = 2 * b * oh * ow * k * k * cin * cout / 1e9
      print(f"| {dtype} | {b} | {h}x{w} | {k} | {cin} -> {cout} | {stride} | {dilation} | {n} | "
            f"{gflop:.3f} | "
            f"{1e3 * t['xla', 'forward']:.3f} | {1e3 * t['onednn', 'forward']:.3f} | "
            f"{1e3 * t['xla', 'gradients']:.3f} | {1e3 * t['onednn', 'gradients']:.3f} | "
            f"{t['xla', 'forward'] / t['onednn', 'forward']:.2f}x | "
            f"{t['xla', 'gradients'] / t['onednn', 'gradients']:.2f}x |", flush=True)
  for dtype in args.dtypes:
    tot = lambda b, k: 1e3 * totals[(dtype, b, k)]
    print(f"| {dtype} | | all | | | | | | | {tot('xla', 'forward'):.2f} | "
          f"{tot('onednn', 'forward'):.2f} | {tot('xla', 'gradients'):.2f} | "
          f"{tot('onednn', 'gradients'):.2f} | "
          f"{tot('xla', 'forward') / tot('onednn', 'forward'):.2f}x | "
          f"{tot('xla', 'gradients') / tot('onednn', 'gradients'):.2f}x |")


if __name__ == "__main__":
  main()
