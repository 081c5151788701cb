"""The oneDNN convolution backend against XLA's convolutions and JAX's own gradients.

The tests that run oneDNN skip where its library cannot be built (no compiler, no
libdnnl-dev), unless SRH_REQUIRE_ONEDNN is set (CI sets it), where they fail instead.
"""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from srh_jax.models import aggregation
from srh_jax.models import cost
from srh_jax.models import srhnet
from srh_jax.ops import conv
from srh_jax.ops import onednn

_REASON = onednn.unavailable_reason()
if _REASON and os.environ.get("SRH_REQUIRE_ONEDNN"):
  raise RuntimeError(f"SRH_REQUIRE_ONEDNN is set but oneDNN is unusable: {_REASON}")
needs_onednn = pytest.mark.skipif(_REASON is not None, reason=f"oneDNN unusable: {_REASON}")
pytestmark = pytest.mark.usefixtures("level_0_compiles")


def _lax_conv(x, kernel, stride, padding, dilation):
  return jax.lax.conv_general_dilated(
      x, kernel, (stride, stride), [(padding, padding)] * 2, rhs_dilation=(dilation, dilation),
      dimension_numbers=("NHWC", "HWIO", "NHWC"))


@needs_onednn
@pytest.mark.parametrize("k,stride,padding,dilation,h,w", [
    (3, 1, 1, 1, 9, 13), (3, 2, 1, 1, 10, 13), (3, 2, 1, 1, 11, 12), (3, 1, 2, 2, 12, 12),
    (3, 1, 0, 1, 8, 8), (1, 1, 0, 1, 7, 9), (5, 3, 2, 1, 11, 10), (3, 2, 1, 2, 13, 12)])
def test_conv_and_gradients_match_lax(k, stride, padding, dilation, h, w):
  # Reference: lax's convolution and JAX's own differentiation of it (not our VJP).
  rng = np.random.default_rng(k * 100 + h)
  x = jnp.asarray(rng.normal(size=(2, h, w, 5)), jnp.float32)
  kernel = jnp.asarray(rng.normal(size=(k, k, 5, 6)), jnp.float32)
  want, want_vjp = jax.vjp(lambda a, b: _lax_conv(a, b, stride, padding, dilation), x, kernel)

  def ours(a, b):
    with conv.conv_backend("onednn"):
      return conv.conv(a, b, stride, padding, dilation)

  got, got_vjp = jax.vjp(ours, x, kernel)
  g = jnp.asarray(rng.normal(size=want.shape), jnp.float32)
  assert "srh_onednn_conv_fwd" in jax.jit(ours).lower(x, kernel).as_text()
  hlo = jax.jit(lambda a, b: jax.vjp(ours, a, b)[1](g)).lower(x, kernel).as_text()
  assert "srh_onednn_conv_bwd_data" in hlo and "srh_onednn_conv_bwd_weights" in hlo
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4)
  for a, b in zip(jax.jit(got_vjp)(g), want_vjp(g)):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-4)


@needs_onednn
def test_kernels_that_change_between_calls_are_reordered_again():
  # The library reuses a kernel's reordered copy while the bytes at its address are
  # unchanged. Here the kernel is the scan's carry, updated in place at one address, so it
  # changes between calls there; each step also convolves a second input with it (a cache
  # hit on the same bytes). Checked: removing the byte comparison fails this test.
  rng = np.random.default_rng(11)
  x = jnp.asarray(rng.normal(size=(2, 1, 12, 16, 32)), jnp.float32)
  kernel = jnp.asarray(rng.normal(size=(3, 3, 32, 32)), jnp.float32)

  def sweep(conv):
    def body(k, _):
      return k * 1.5 + 0.25, (conv(x[0], k), conv(x[1], k))
    return jax.lax.scan(body, kernel, None, length=4)[1]

  def ours(a, k):
    with conv.conv_backend("onednn"):
      return conv.conv(a, k)

  got = jax.jit(lambda: sweep(ours))()
  want = jax.jit(lambda: sweep(lambda a, k: _lax_conv(a, k, 1, 1, 1)))()
  for a, b in zip(got, want):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-3)


@pytest.mark.parametrize("backend", [
    "xla", pytest.param("onednn", marks=needs_onednn)])
def test_conv_add_and_gradients_match_lax(backend):
  # conv(x, k, add=z) = conv(x, k) + z, with z's gradient the output's; under oneDNN z's
  # buffer becomes the output's, so z used again afterwards must be intact.
  rng = np.random.default_rng(3)
  x = jnp.asarray(rng.normal(size=(2, 9, 11, 5)), jnp.float32)
  kernel = jnp.asarray(rng.normal(size=(3, 3, 5, 6)), jnp.float32)
  z = jnp.asarray(rng.normal(size=(2, 5, 6, 6)), jnp.float32)
  g = jnp.asarray(rng.normal(size=z.shape), jnp.float32)
  want, want_vjp = jax.vjp(lambda a, b, c: _lax_conv(a, b, 2, 1, 1) + c, x, kernel, z)

  def ours(a, b, c):
    with conv.conv_backend(backend):
      y = conv.conv(a, b, 2, 1, 1, add=c)
      return y, c, c * y[0, 0, 0, 0]  # z itself, and z read after the convolution

  (got, same, scaled), got_vjp = jax.vjp(ours, x, kernel, z)
  if backend == "onednn":
    assert "srh_onednn_conv_fwd_add" in jax.jit(ours).lower(x, kernel, z).as_text()
  jitted = jax.jit(ours)(x, kernel, z)
  np.testing.assert_array_equal(jitted[1], z)
  np.testing.assert_allclose(jitted[2], np.asarray(z) * float(want[0, 0, 0, 0]), rtol=1e-5)
  np.testing.assert_array_equal(same, z)
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4)
  zero = jnp.zeros_like(g)
  for a, b in zip(jax.jit(got_vjp)((g, zero, zero)), want_vjp(g)):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-4)
  with pytest.raises(ValueError, match="addend's shape"):
    ours(x, kernel, z[:, :4])


@needs_onednn
@pytest.mark.parametrize("k,stride,padding,output_padding,h,w", [
    (4, 2, 1, 0, 5, 7), (3, 2, 1, 1, 6, 5), (3, 1, 1, 0, 4, 6), (5, 3, 2, 2, 4, 5)])
def test_conv_transpose_and_gradients_match_xla(k, stride, padding, output_padding, h, w):
  # Reference: XLA's forms (tested against the scatter-add definition in test_layers) and
  # JAX's own differentiation of them.
  rng = np.random.default_rng(k * 10 + h)
  x = jnp.asarray(rng.normal(size=(2, h, w, 5)), jnp.float32)
  kernel = jnp.asarray(rng.normal(size=(k, k, 5, 3)), jnp.float32)
  transpose = lambda a, b: conv.conv_transpose(a, b, stride, padding, output_padding)
  want, want_vjp = jax.vjp(transpose, x, kernel)

  def ours(a, b):
    with conv.conv_backend("onednn"):
      return transpose(a, b)

  got, got_vjp = jax.vjp(ours, x, kernel)
  g = jnp.asarray(rng.normal(size=want.shape), jnp.float32)
  hlo = jax.jit(lambda a, b: jax.vjp(ours, a, b)[1](g)).lower(x, kernel).as_text()
  assert "srh_onednn_conv_bwd_data" in jax.jit(ours).lower(x, kernel).as_text()
  assert "srh_onednn_conv_fwd" in hlo and "srh_onednn_conv_bwd_weights" in hlo
  assert got.shape == want.shape == (2, (h - 1) * stride - 2 * padding + k + output_padding,
                                     (w - 1) * stride - 2 * padding + k + output_padding, 3)
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4)
  for a, b in zip(jax.jit(got_vjp)(g), want_vjp(g)):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-4)


@needs_onednn
def test_bfloat16_conv_and_gradients_match_float32_of_the_same_values():
  if not onednn.supports(jnp.zeros((1, 1, 1, 1), jnp.bfloat16), jnp.zeros((1, 1, 1, 1),
                                                                          jnp.bfloat16)):
    pytest.skip("this CPU's oneDNN has no bfloat16 convolutions")
  rng = np.random.default_rng(0)
  x = jnp.asarray(rng.normal(size=(1, 16, 24, 32)), jnp.bfloat16)
  kernel = jnp.asarray(rng.normal(size=(3, 3, 32, 16)) * 0.1, jnp.bfloat16)
  g = jnp.asarray(rng.normal(size=(1, 16, 24, 16)), jnp.bfloat16)

  def ours(a, b):
    with conv.conv_backend("onednn"):
      y, vjp = jax.vjp(conv.conv, a, b)
      return (y,) + vjp(g)

  assert "srh_onednn_conv_bwd_weights" in jax.jit(ours).lower(x, kernel).as_text()
  got = jax.jit(ours)(x, kernel)
  f32 = lambda a: a.astype(jnp.float32)
  y, vjp = jax.vjp(lambda a, b: _lax_conv(a, b, 1, 1, 1), f32(x), f32(kernel))
  want = (y,) + vjp(f32(g))
  # Products of bfloat16 values are exact in float32; the bfloat16 outputs round (8 bits).
  for a, b in zip(got, want):
    assert a.dtype == jnp.bfloat16
    np.testing.assert_allclose(f32(a), b, rtol=1e-2, atol=1e-2 * float(jnp.max(jnp.abs(b))))


@needs_onednn
def test_rematerialised_sweep_gradients_match_xla():
  # The SRH step scanned with per-step remat (as in training): outputs and gradients with
  # respect to the parameters and both feature maps, oneDNN against XLA.
  rng = np.random.default_rng(1)
  fl = jnp.asarray(rng.normal(size=(1, 8, 12, 32)), jnp.float32)
  fr = jnp.asarray(rng.normal(size=(1, 8, 12, 32)), jnp.float32)
  step, steps = aggregation.SRHStep(), 5
  padded = cost.pad_right_features(fr, steps)
  params = step.init(jax.random.key(0), step.initial_state(fl), cost.cost_map(fl, padded, 0),
                     True)
  weights = jnp.asarray(rng.normal(size=(steps, 2, 1, 8, 12)), jnp.float32)

  def loss(p, fl, fr, backend):
    with conv.conv_backend(backend):
      padded = cost.pad_right_features(fr, steps)

      def body(state, i):
        state, outs = step.apply(p, state, cost.cost_map(fl, padded, i), True)
        return state, jnp.stack(outs)

      _, outs = jax.lax.scan(jax.checkpoint(body), step.initial_state(fl), jnp.arange(steps))
      return jnp.sum(outs * weights)

  grad = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)), static_argnums=3)
  assert "srh_onednn_conv_bwd_weights" in grad.lower(params, fl, fr, "onednn").as_text()
  (got_value, got), (want_value, want) = grad(params, fl, fr, "onednn"), grad(params, fl, fr,
                                                                             "xla")
  np.testing.assert_allclose(float(got_value), float(want_value), rtol=1e-5)
  for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5 * float(jnp.max(jnp.abs(b))))


@needs_onednn
def test_srhnet_disparity_is_the_same_on_both_backends():
  rng = np.random.default_rng(2)
  left = jnp.asarray(rng.normal(size=(1, 256, 256, 3)), jnp.float32)
  right = jnp.roll(left, -3, axis=2)
  models = {b: srhnet.SRHNet(max_disp=16, regression="streaming", conv_backend=b)
            for b in ("xla", "onednn")}
  # An RngBitGenerator key: XLA:CPU compiles the initialisers several times faster from it
  # than from a threefry one.
  variables = jax.jit(models["xla"].init)(jax.random.key(0, impl="rbg"), left, right)
  lowered = {b: jax.jit(m.apply).lower(variables, left, right) for b, m in models.items()}
  texts = {b: program.as_text() for b, program in lowered.items()}
  assert "srh_onednn_conv_fwd" in texts["onednn"] and "srh_onednn" not in texts["xla"]
  got, want = (lowered[b].compile()(variables, left, right) for b in ("onednn", "xla"))
  np.testing.assert_allclose(got, want, atol=1e-3)


def test_backend_choice_and_errors(monkeypatch, caplog):
  with pytest.raises(ValueError, match="one of"):
    conv.resolve_conv_backend("mkl")
  with pytest.raises(ValueError, match="conv_backend must be one of"):
    srhnet.SRHNet(conv_backend="mkl").init(jax.random.key(0), jnp.zeros((1, 256, 256, 3)),
                                           jnp.zeros((1, 256, 256, 3)))
  assert conv.resolve_conv_backend("xla") == "xla"
  conv._warn_fallback.cache_clear()
  monkeypatch.setattr(onednn, "unavailable_reason", lambda: "no libdnnl here")
  assert conv.resolve_conv_backend("auto") == "xla"
  assert "XLA's (slower) convolutions run: no libdnnl here" in caplog.text
  with pytest.raises(ValueError, match="unusable here: no libdnnl here"):
    conv.resolve_conv_backend("onednn")
  monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
  assert conv.resolve_conv_backend("auto") == "xla"
  with pytest.raises(ValueError, match="one CPU device only"):
    conv.resolve_conv_backend("onednn")
  # 3-D convolutions (the cnn3d baseline) stay on XLA under the oneDNN backend.
  assert not onednn.supports(jnp.zeros((1, 4, 4, 4, 2)), jnp.zeros((3, 3, 3, 2, 2)))
  assert not onednn.supports(jnp.zeros((1, 4, 4, 2)), jnp.zeros((3, 3, 2, 2), jnp.bfloat16))


def test_build_without_a_compiler_names_it(tmp_path, monkeypatch):
  monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
  with pytest.raises(OSError, match="no C\\+\\+ compiler .*no-such-compiler"):
    onednn._build(tmp_path / "lib.so")
  assert not (tmp_path / "lib.so").exists()


def test_build_command_prints_the_path_or_the_reason(monkeypatch, capsys):
  monkeypatch.setattr(onednn, "unavailable_reason", lambda: "no libdnnl here")
  assert onednn.main(["--build"]) == 1
  assert "unavailable: no libdnnl here" in capsys.readouterr().err
  monkeypatch.setattr(onednn, "unavailable_reason", lambda: None)
  monkeypatch.setenv("SRH_JAX_CACHE", "/cache/dir")
  assert onednn.main(["--build"]) == 0
  printed = capsys.readouterr().out.strip()
  assert printed.startswith("/cache/dir/srh_onednn_conv_") and printed.endswith(".so")
