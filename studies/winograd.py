"""Winograd F(2x2, 3x3) convolutions written in XLA against the direct ones, at the feature
extractor's shapes.

  PYTHONPATH=. python studies/winograd.py [--out=studies/results/winograd.md]

F(2x2, 3x3) needs 16 multiplies per 2x2 output tile and channel pair where the direct
convolution needs 36 (2.25x fewer): each 4x4 input tile is transformed (B^T d B), the 16
transformed planes are multiplied by the transformed kernels (G g G^T) as 16 matrix products,
and the products transformed back (A^T m A). The transforms here are the Kronecker products of
the 1-D ones applied to the flattened tile. Printed per shape, fastest of 5 calls after a
warm-up, in one process: the forward convolution on oneDNN  and XLA,
the Winograd form, its 16 matrix products alone (the part that the 2.25x applies to), and the
forward plus both gradients on oneDNN and in the Winograd form (JAX's autodiff of it); the
largest relative difference of the Winograd output from oneDNN's.
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import common
from srh_jax.ops import conv

_BT = np.array([[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]], np.float32)
_G = np.array([[1, 0, 0], [.5, .5, .5], [.5, -.5, .5], [0, 0, 1]], np.float32)
_AT = np.array([[1, 1, 1, 0], [0, 1, -1, -1]], np.float32)
# The feature extractor's stride-1 3x3 convolutions (batch 2: both views), (B, H, W, Cin, Cout).
SHAPES = ((2, 64, 64, 128, 128), (2, 64, 64, 320, 128), (2, 128, 128, 32, 32),
          (2, 64, 64, 64, 64))


def winograd_conv(x, kernel):
  """3x3 convolution, stride 1, padding 1, of (B, H, W, Cin) with (3, 3, Cin, Cout); H, W even."""
  b, h, w, cin = x.shape
  cout = kernel.shape[-1]
  blocks = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0))).reshape(b, h // 2 + 1, 2, w // 2 + 1, 2,
                                                                 cin)
  rows = jnp.concatenate([blocks[:, :-1], blocks[:, 1:]], axis=2)
  tiles = jnp.concatenate([rows[:, :, :, :-1], rows[:, :, :, 1:]], axis=4)  # b, h/2, 4, w/2, 4, c
  tiles = jnp.transpose(tiles, (2, 4, 0, 1, 3, 5)).reshape(16, -1, cin)
  v = jnp.einsum("ab,bpc->apc", np.kron(_BT, _BT), tiles)
  u = jnp.einsum("ab,bcd->acd", np.kron(_G, _G), kernel.reshape(9, cin, cout))
  y = jnp.einsum("qa,apd->qpd", np.kron(_AT, _AT), jnp.einsum("apc,acd->apd", v, u))
  y = y.reshape(2, 2, b, h // 2, w // 2, cout)
  return jnp.transpose(y, (2, 3, 0, 4, 1, 5)).reshape(b, h, w, cout)


def _fastest_ms(fn, args, calls=5):
  fn = jax.jit(fn)
  jax.block_until_ready(fn(*args))
  times = []
  for _ in range(calls):
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    times.append(time.perf_counter() - start)
  return 1e3 * min(times)


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--out", default="studies/results/winograd.md")
  args = parser.parse_args(argv)
  rows = []
  onednn_conv = common.with_conv_backend(conv.conv, "onednn")
  for b, h, w, cin, cout in SHAPES:
    x = jax.random.normal(jax.random.PRNGKey(0), (b, h, w, cin))
    kernel = 0.05 * jax.random.normal(jax.random.PRNGKey(1), (3, 3, cin, cout))
    direct = jax.jit(onednn_conv)(x, kernel)
    error = float(jnp.max(jnp.abs(jax.jit(winograd_conv)(x, kernel) - direct)) /
                  jnp.max(jnp.abs(direct)))
    both_grads = lambda fn: jax.grad(lambda x, k: jnp.sum(fn(x, k) * direct), (0, 1))
    v = jnp.ones((16, b * h * w // 4, cin))
    u = jnp.ones((16, cin, cout))
    ms = [_fastest_ms(onednn_conv, (x, kernel)), _fastest_ms(conv.conv, (x, kernel)),
          _fastest_ms(winograd_conv, (x, kernel)),
          _fastest_ms(lambda v, u: jnp.einsum("apc,acd->apd", v, u), (v, u)),
          _fastest_ms(both_grads(onednn_conv), (x, kernel)),
          _fastest_ms(both_grads(winograd_conv), (x, kernel))]
    rows.append(f"| {b}, {h}, {w}, {cin} -> {cout} | " + " | ".join(f"{t:.1f}" for t in ms) +
                f" | {error:.1e} |")
    print(rows[-1], flush=True)
  machine = common.machine()
  lines = [common.report_header("studies/winograd.py", argv), "",
           f"{machine['cpu']}, {machine['cores']} cores; ms per call, fastest of 5", "",
           "| convolution (B, H, W, Cin -> Cout) | forward oneDNN | forward XLA | forward "
           "Winograd | its 16 products | forward + gradients oneDNN | forward + gradients "
           "Winograd | max rel. difference |", "|---|" + "---:|" * 7, *rows]
  print("\n".join(lines))
  common.append_report(args.out, lines)


if __name__ == "__main__":
  main()
