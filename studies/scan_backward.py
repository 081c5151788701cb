"""Why training is slow on CPU: the backward pass of the scanned sweep against an unrolled one.

Times (median of 3 after compilation) the forward pass and the gradients (with respect to the
parameters, and to the features only) of the SRH sweep alone on random 1/4-scale features, with
the scan as written (`--unroll 1`) or unrolled by XLA (`--unroll N`, N = --steps: no loop).

  PYTHONPATH=. python studies/scan_backward.py --remat none --steps 5 --size 64 --unroll 1
  PYTHONPATH=. python studies/scan_backward.py --remat none --steps 5 --size 64 --unroll 5
"""

import argparse
import functools
import os
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np


def _timed(fn, *args):
  start = time.perf_counter()
  jax.block_until_ready(fn(*args))
  first = time.perf_counter() - start
  runs = []
  for _ in range(3):
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    runs.append(time.perf_counter() - start)
  return first, float(np.median(runs))


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--remat", default="none", choices=("none", "step", "nested"))
  parser.add_argument("--steps", type=int, default=5, help="disparity steps (D/4 + 1)")
  parser.add_argument("--size", type=int, default=64, help="feature map height and width")
  parser.add_argument("--unroll", type=int, default=1, help="scan unroll factor")
  args = parser.parse_args()

  # The sweep calls nn.scan; the unroll factor is the only thing changed here.
  nn.scan = functools.partial(nn.scan, unroll=args.unroll)
  from srh_jax.models import aggregation  # pylint: disable=g-import-not-at-top

  class Sweep(nn.Module):
    def setup(self):
      self.aggregator = aggregation.SRHStep()

    def __call__(self, f_left, f_right):
      return aggregation.recurrent_sweep(self, f_left, f_right, args.steps, remat=args.remat,
                                         train=True)

  rng = np.random.default_rng(0)
  f_left = jnp.asarray(rng.normal(size=(1, args.size, args.size, 32)), jnp.float32)
  f_right = jnp.roll(f_left, 2, axis=2)
  params = jax.jit(Sweep().init)(jax.random.key(0), f_left, f_right)["params"]

  def loss(p, fl, fr):
    out1, out2 = Sweep().apply({"params": p}, fl, fr)
    return jnp.sum(0.3 * out1) + jnp.sum(out2 ** 2)

  print(f"remat {args.remat}, {args.steps} steps at {args.size}x{args.size}, unroll "
        f"{args.unroll}, load {os.getloadavg()[0]:.1f}")
  for name, fn in (("forward", jax.jit(loss)),
                   ("grad params", jax.jit(jax.grad(loss))),
                   ("grad features", jax.jit(jax.grad(loss, argnums=(1, 2))))):
    first, median = _timed(fn, params, f_left, f_right)
    print(f"| {name} | first call {first:.2f} s | median {median:.3f} s |")


if __name__ == "__main__":
  main()
