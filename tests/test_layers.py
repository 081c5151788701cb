"""Single layers against direct NumPy definitions: transposed conv, cost map, ConvGRU."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from srh_jax.models import convgru
from srh_jax.models import cost
from srh_jax.models import features
from srh_jax.ops import conv


def _conv3x3_same(x, w, b):
  """NumPy 3x3 stride-1 padding-1 correlation. x (H, W, Ci), w (3, 3, Ci, Co), b (Co,)."""
  h, wd, _ = x.shape
  xp = np.pad(x, ((1, 1), (1, 1), (0, 0)))
  out = np.zeros((h, wd, w.shape[-1]), np.float64) + b
  for dy in range(3):
    for dx in range(3):
      out += xp[dy:dy + h, dx:dx + wd] @ w[dy, dx]
  return out


def _group_norm(x, groups, scale, bias, eps=1e-5):
  h, w, c = x.shape
  g = x.reshape(h, w, groups, c // groups)
  mean = g.mean(axis=(0, 1, 3), keepdims=True)
  var = g.var(axis=(0, 1, 3), keepdims=True)
  return ((g - mean) / np.sqrt(var + eps)).reshape(h, w, c) * scale + bias


@pytest.mark.parametrize("k,stride,padding,dilation,size", [
    (3, 1, 1, 1, 6), (3, 2, 1, 1, 7), (3, 2, 1, 1, 8), (3, 1, 2, 2, 7), (1, 1, 0, 1, 5),
    (5, 3, 2, 1, 8)])
def test_conv_gradients_match_numpy_definition(k, stride, padding, dilation, size):
  # y[b, p, q, o] = sum x_pad[b, p s + ky d, q s + kx d, i] w[ky, kx, i, o]. For a cotangent
  # g: dw[ky, kx] = sum_b,p,q x_pad[..] (x) g[b, p, q] and dx_pad[..] += w[ky, kx] g[b, p, q].
  rng = np.random.default_rng(k + stride + size)
  x = rng.normal(size=(2, size, size + 1, 3))
  w = rng.normal(size=(k, k, 3, 4))
  y, vjp = jax.vjp(lambda a, b: conv.conv(a, b, stride, padding, dilation),
                   jnp.asarray(x, jnp.float32), jnp.asarray(w, jnp.float32))
  g = rng.normal(size=y.shape)
  dx, dw = vjp(jnp.asarray(g, jnp.float32))
  xp = np.pad(x, ((0, 0), (padding, padding), (padding, padding), (0, 0)))
  want_y, want_dw, want_dxp = np.zeros(y.shape), np.zeros(w.shape), np.zeros(xp.shape)
  for p in range(y.shape[1]):
    for q in range(y.shape[2]):
      for ky in range(k):
        for kx in range(k):
          r, c = p * stride + ky * dilation, q * stride + kx * dilation
          want_y[:, p, q] += xp[:, r, c] @ w[ky, kx]
          want_dw[ky, kx] += xp[:, r, c].T @ g[:, p, q]
          want_dxp[:, r, c] += g[:, p, q] @ w[ky, kx].T
  want_dx = want_dxp[:, padding:padding + size, padding:padding + size + 1]
  np.testing.assert_allclose(y, want_y, atol=1e-4)
  np.testing.assert_allclose(dw, want_dw, atol=1e-4)
  np.testing.assert_allclose(dx, want_dx, atol=1e-4)


def test_conv_transpose_matches_scatter_add_definition():
  rng = np.random.default_rng(0)
  x = rng.normal(size=(5, 6, 3))
  w_torch = rng.normal(size=(3, 4, 4, 4))  # PyTorch layout (Cin, Cout, kh, kw)
  # Definition of a 4x4 stride-2 padding-1 transposed convolution: every input pixel
  # scatters its kernel-weighted copy to out[2y - 1 + ky, 2x - 1 + kx].
  out = np.zeros((10 + 2, 12 + 2, 4))
  for y in range(5):
    for xx in range(6):
      for ky in range(4):
        for kx in range(4):
          out[2 * y + ky, 2 * xx + kx] += x[y, xx] @ w_torch[:, :, ky, kx]
  expected = out[1:-1, 1:-1]
  got = conv.conv_transpose(jnp.asarray(x[None], jnp.float32),
                              jnp.asarray(w_torch.transpose(2, 3, 0, 1), jnp.float32), 2, 1)
  assert got.shape == (1, 10, 12, 4)
  np.testing.assert_allclose(np.asarray(got[0]), expected, rtol=1e-5, atol=1e-5)


def test_conv_transpose_3d_output_padding_shape_and_values():
  rng = np.random.default_rng(1)
  x = rng.normal(size=(3, 2, 2, 2))
  w = rng.normal(size=(2, 1, 3, 3, 3))  # (Cin, Cout, k, k, k)
  # PyTorch k=3, s=2, p=1, output_padding=1: out = 2 * in; out[2q - 1 + k] += ...
  full = np.zeros((7, 5, 5, 1))
  for idx in np.ndindex(3, 2, 2):
    for k in np.ndindex(3, 3, 3):
      o = tuple(2 * i + kk for i, kk in zip(idx, k))
      full[o] += x[idx] @ w[:, :, k[0], k[1], k[2]]
  expected = full[1:7, 1:5, 1:5]
  got = conv.conv_transpose(jnp.asarray(x[None], jnp.float32),
                              jnp.asarray(w.transpose(2, 3, 4, 0, 1), jnp.float32), 2, 1, 1)
  assert got.shape == (1, 6, 4, 4, 1)
  np.testing.assert_allclose(np.asarray(got[0]), expected, rtol=1e-5, atol=1e-5)


def test_cost_map_matches_numpy_construction():
  rng = np.random.default_rng(2)
  fl = rng.normal(size=(2, 3, 7, 4)).astype(np.float32)
  fr = rng.normal(size=(2, 3, 7, 4)).astype(np.float32)
  padded = cost.pad_right_features(jnp.asarray(fr), 9)
  for i in (0, 1, 3, 6, 7, 8):  # 7 and 8: shifts past the width (padding is min(9, 7))
    expected = np.zeros((2, 3, 7, 8), np.float32)
    for x in range(i, 7):
      expected[:, :, x, :4] = fl[:, :, x]
      expected[:, :, x, 4:] = fr[:, :, x - i]
    got = jax.jit(cost.cost_map)(jnp.asarray(fl), padded, i)
    np.testing.assert_array_equal(np.asarray(got), expected)


def _numpy_cost_map(fl, fr, i):
  """(H, W, C) views -> (H, W, 2C): [F_L(x), F_R(x - i)] where x >= i, zero elsewhere."""
  out = np.zeros(fl.shape[:2] + (2 * fl.shape[2],), fl.dtype)
  for x in range(i, fl.shape[1]):
    out[:, x] = np.concatenate([fl[:, x], fr[:, x - i]], axis=-1)
  return out


@pytest.mark.parametrize("width,num_steps", [(9, 6), (6, 9), (6, 7)])
def test_cost_map_convolution_by_parts_matches_direct_convolution(width, num_steps):
  # Shifts 0 .. num_steps - 1: past the width where num_steps > width.
  rng = np.random.default_rng(6)
  fl, fr = (rng.normal(size=(2, 4, width, 3)).astype(np.float32) for _ in range(2))
  kernel = rng.normal(size=(3, 3, 6, 5)).astype(np.float32)
  padded = cost.pad_right_features(jnp.asarray(fr), num_steps)
  parts = cost.conv_parts(jnp.asarray(fl), padded, jnp.asarray(kernel))
  at = jax.jit(cost.conv_at)
  for i in range(num_steps):
    got = np.asarray(at(parts, i))
    for b in range(2):
      expected = _conv3x3_same(_numpy_cost_map(fl[b], fr[b], i).astype(np.float64), kernel, 0)
      np.testing.assert_allclose(got[b], expected, rtol=1e-5, atol=1e-5, err_msg=f"i={i}")


def test_cost_volume_stacks_cost_maps():
  rng = np.random.default_rng(3)
  fl = jnp.asarray(rng.normal(size=(1, 2, 5, 3)), jnp.float32)
  fr = jnp.asarray(rng.normal(size=(1, 2, 5, 3)), jnp.float32)
  vol = cost.cost_volume(fl, fr, 4)
  assert vol.shape == (1, 4, 2, 5, 6)
  padded = cost.pad_right_features(fr, 4)
  for i in range(4):
    np.testing.assert_array_equal(np.asarray(vol[:, i]), np.asarray(cost.cost_map(fl, padded, i)))


def test_convgru_matches_numpy_formula():
  rng = np.random.default_rng(4)
  cx, ch = 5, 16
  x = rng.normal(size=(1, 6, 7, cx)).astype(np.float32)
  h = rng.normal(size=(1, 6, 7, ch)).astype(np.float32)
  cell = convgru.ConvGRU(ch)
  params = cell.init(jax.random.key(0), x, h)["params"]
  # Non-trivial norm affine parameters so that their sharing is exercised.
  params["gn"] = {"scale": jnp.asarray(rng.normal(size=ch), jnp.float32),
                  "bias": jnp.asarray(rng.normal(size=ch), jnp.float32)}
  got = np.asarray(cell.apply({"params": params}, x, h))[0]

  p = jax.tree.map(lambda a: np.asarray(a, np.float64), params)
  sigmoid = lambda v: 1 / (1 + np.exp(-v))
  gn = lambda v: _group_norm(v, ch // 8, p["gn"]["scale"], p["gn"]["bias"])
  x0, h0 = x[0].astype(np.float64), h[0].astype(np.float64)
  gates = _conv3x3_same(np.concatenate([x0, h0], -1), p["ConvGates"]["kernel"],
                        p["ConvGates"]["bias"])
  r, u = sigmoid(gn(gates[..., :ch])), sigmoid(gn(gates[..., ch:]))
  c = np.tanh(gn(_conv3x3_same(np.concatenate([x0, r * h0], -1), p["Conv_ct"]["kernel"],
                               p["Conv_ct"]["bias"])))
  expected = u * h0 + (1 - u) * c
  np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-4)


def test_convgru_on_input_convolutions_equals_convgru_on_input():
  # The InputConv path (the cost-map half convolved elsewhere) against the plain cell.
  rng = np.random.default_rng(7)
  cx, ch = 6, 8
  x = jnp.asarray(rng.normal(size=(2, 5, 7, cx)), jnp.float32)
  h = jnp.asarray(rng.normal(size=(2, 5, 7, ch)), jnp.float32)
  cell = convgru.ConvGRU(ch)
  params = cell.init(jax.random.key(1), x, h)["params"]
  kernel = jnp.concatenate([params["ConvGates"]["kernel"], params["Conv_ct"]["kernel"]], -1)
  y = conv.conv(x, kernel[:, :, :cx])
  given = convgru.InputConv(cx, y[..., :2 * ch], y[..., 2 * ch:])
  assert jnp.array_equal(convgru.InputConv.kernel(params, cx), kernel[:, :, :cx])
  assert all(jnp.array_equal(a, b) for a, b in zip(convgru.InputConv.split(cx, y), given))
  np.testing.assert_allclose(np.asarray(cell.apply({"params": params}, given, h)),
                             np.asarray(cell.apply({"params": params}, x, h)),
                             rtol=1e-5, atol=1e-5)


def test_block_mean_matches_avg_pool_definition():
  # PyTorch's AvgPool2d(k, k): out[i, j] = mean of x[i k:(i + 1) k, j k:(j + 1) k]; rows and
  # columns past the last whole block are dropped.
  rng = np.random.default_rng(5)
  x = rng.normal(size=(2, 19, 13, 3))
  want = np.zeros((2, 4, 3, 3))
  for i in range(4):
    for j in range(3):
      want[:, i, j] = x[:, 4 * i:4 * i + 4, 4 * j:4 * j + 4].mean(axis=(1, 2))
  np.testing.assert_allclose(features.block_mean(jnp.asarray(x, jnp.float32), 4), want,
                             atol=1e-6)
