"""The convolution operator: channels-last convolutions with their own gradients, on XLA or oneDNN.

  with conv.conv_backend("auto"):            # inside the jitted function
    y = conv.conv(x, kernel, stride=1, padding=1)
    up = conv.conv_transpose(y, kernel_t, stride=2, padding=1)

`conv` and `conv_transpose` follow PyTorch's integer geometry; their custom VJPs keep both
gradients convolutions in the forward's layout (XLA:CPU otherwise runs the disparity scan's
backward convolutions as a generic loop nest). The backend ("xla" or "onednn",
`srh_jax.ops.onednn`) is chosen by `conv_backend` while tracing. The Flax modules that
hold the kernels are in `srh_jax.models.layers`.
"""

import contextlib
import contextvars
import functools

from absl import logging
import jax
import jax.numpy as jnp
import numpy as np

from srh_jax.ops import onednn


def _channels_last(nd):
  """Dimension numbers of a channels-last input, (*K, Cin, Cout) kernel and output."""
  spatial = "DHW"[-nd:]
  return (f"N{spatial}C", f"{spatial}IO", f"N{spatial}C")


def _conv(x, kernel, stride, padding, dilation):
  nd = kernel.ndim - 2
  return jax.lax.conv_general_dilated(
      x, kernel, window_strides=(stride,) * nd, padding=[(padding, padding)] * nd,
      rhs_dilation=(dilation,) * nd, dimension_numbers=_channels_last(nd))


CONV_BACKENDS = ("auto", "xla", "onednn")
_conv_backend = contextvars.ContextVar("conv_backend", default="xla")


def resolve_conv_backend(name):
  """The backend ("xla" or "onednn") that `conv_backend(name)` would use here.

  "auto" is "onednn" where JAX runs on one CPU device and the oneDNN library builds
  (`srh_jax.ops.onednn`), else "xla"; "onednn" raises ValueError where it is unusable
  (the library does not build, another platform, or several devices: the calls have no
  sharding rule).
  """
  if name not in CONV_BACKENDS:
    raise ValueError(f"conv backend must be one of {CONV_BACKENDS}, got {name!r}")
  if name == "xla":
    return name
  if jax.default_backend() != "cpu" or jax.device_count() > 1:
    if name == "onednn":
      raise ValueError(f"conv backend 'onednn' runs on one CPU device only, not on "
                       f"{jax.device_count()} {jax.default_backend()} device(s)")
    return "xla"
  reason = onednn.unavailable_reason()
  if reason is None:
    return "onednn"
  if name == "onednn":
    raise ValueError(f"conv backend 'onednn' is unusable here: {reason}")
  _warn_fallback(reason)
  return "xla"


@functools.cache
def _warn_fallback(reason):
  logging.warning("conv backend 'auto': oneDNN is unusable, so XLA's (slower) convolutions "
                  "run: %s", reason)


@contextlib.contextmanager
def conv_backend(name):
  """Within the block, `conv` runs 2-D float32 and bfloat16 convolutions on `name`.

  Read when `conv` is traced; the choice is kept for its gradient. 3-D and mixed-dtype
  convolutions always run on XLA. JAX caches traces by function and arguments, not by this
  setting: enter the block inside the function that is jitted (as `SRHNet.__call__` does),
  not around a call of an already traced one.
  """
  token = _conv_backend.set(resolve_conv_backend(name))
  try:
    yield
  finally:
    _conv_backend.reset(token)


def conv(x, kernel, stride=1, padding=1, dilation=1, add=None):
  """Convolution (plus `add`) whose gradients are themselves plain channels-last convolutions.

  The same function as `jax.lax.conv_general_dilated`. JAX differentiates a convolution
  into convolutions with permuted dimension numbers, which XLA's CPU backend rewrites into
  its fast library form only outside loops: inside the disparity scan's backward pass they
  fall back to a generic loop nest and the training step runs many times slower. Here the
  backward pass transposes the operands itself, so both gradients are convolutions in the
  forward's layout wherever they run. Under `conv_backend("onednn")` the 2-D ones and their
  gradients run in oneDNN instead, which adds `add` as it writes the output.

  Args:
    x: (B, *S, Cin).
    kernel: (*K, Cin, Cout).
    stride, padding, dilation: PyTorch's integers, the same for every spatial dim.
    add: None or (B, *O, Cout), added to the convolution.

  Returns:
    (B, *O, Cout) with O = (S + 2 padding - dilation (K - 1) - 1) // stride + 1.
  """
  backend = _conv_backend.get()
  if backend == "onednn" and not onednn.supports(x, kernel):
    backend = "xla"
  if add is None:
    return _conv_vjp(x, kernel, stride, padding, dilation, backend)
  out = jax.eval_shape(functools.partial(_conv, stride=stride, padding=padding,
                                         dilation=dilation), x, kernel).shape
  if add.shape != out:
    raise ValueError(f"conv: the addend's shape {add.shape} is not the output's {out}")
  return _conv_add_vjp(x, kernel, add.astype(x.dtype), stride, padding, dilation, backend)


def _conv_on(backend, x, kernel, stride, padding, dilation, add=None):
  if backend == "onednn":
    return onednn.conv(x, kernel, stride, padding, dilation, add)
  y = _conv(x, kernel, stride, padding, dilation)
  return y if add is None else y + add


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4, 5))
def _conv_vjp(x, kernel, stride, padding, dilation, backend):
  return _conv_on(backend, x, kernel, stride, padding, dilation)


def _conv_fwd(x, kernel, stride, padding, dilation, backend):
  return _conv_on(backend, x, kernel, stride, padding, dilation), (x, kernel)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4, 5, 6))
def _conv_add_vjp(x, kernel, add, stride, padding, dilation, backend):
  return _conv_on(backend, x, kernel, stride, padding, dilation, add)


def _conv_add_fwd(x, kernel, add, stride, padding, dilation, backend):
  return _conv_on(backend, x, kernel, stride, padding, dilation, add), (x, kernel)


def _conv_add_bwd(stride, padding, dilation, backend, residuals, grad):
  return _conv_bwd(stride, padding, dilation, backend, residuals, grad) + (grad,)


def _conv_bwd(stride, padding, dilation, backend, residuals, grad):
  x, kernel = residuals
  if backend == "onednn":
    return (onednn.conv_backward_data(grad, kernel, x.shape, stride, padding, dilation),
            onednn.conv_backward_weights(x, grad, kernel.shape, stride, padding, dilation))
  nd = kernel.ndim - 2
  ks, size, out = kernel.shape[:nd], x.shape[1:-1], grad.shape[1:-1]
  # Input rows the forward never reached (the stride's remainder) get no gradient.
  rest = [n + 2 * padding - dilation * (k - 1) - 1 - (o - 1) * stride
          for n, k, o in zip(size, ks, out)]
  # d/dx: the stride-dilated gradient convolved with the flipped, in/out-swapped kernel.
  flipped = jnp.swapaxes(jnp.flip(kernel, tuple(range(nd))), -1, -2)
  lo = [dilation * (k - 1) - padding for k in ks]
  dx = jax.lax.conv_general_dilated(
      grad, flipped, window_strides=(1,) * nd, padding=[(l, l + r) for l, r in zip(lo, rest)],
      lhs_dilation=(stride,) * nd, rhs_dilation=(dilation,) * nd,
      dimension_numbers=_channels_last(nd))
  # d/dkernel[k, i, o] = sum over batch and positions p of x[p stride + k dilation, i] g[p, o]:
  # a convolution of x with Cin as its batch and B as its channels by the gradient as kernel.
  last = nd + 1
  x_t = jnp.moveaxis(x, (0, last), (last, 0))           # (Cin, *S, B)
  g_t = jnp.moveaxis(grad, 0, nd)                       # (*O, B, Cout)
  dk = jax.lax.conv_general_dilated(
      x_t, g_t, window_strides=(dilation,) * nd,
      padding=[(padding, padding - r) for r in rest], rhs_dilation=(stride,) * nd,
      dimension_numbers=_channels_last(nd))    # (Cin, *K, Cout)
  return dx, jnp.moveaxis(dk, 0, nd)


_conv_vjp.defvjp(_conv_fwd, _conv_bwd)
_conv_add_vjp.defvjp(_conv_add_fwd, _conv_add_bwd)


def conv_transpose(x, kernel, stride, padding, output_padding=0):
  """PyTorch ConvTranspose (no groups, no dilation) on channels-last inputs.

  Args:
    x: (B, *spatial, Cin).
    kernel: (*k, Cin, Cout), i.e. PyTorch's (Cin, Cout, *k) weight moved to the back.
    stride, padding, output_padding: PyTorch's integers, the same for every dim.

  Returns:
    (B, *out, Cout) with out = (in - 1) * stride - 2 * padding + k + output_padding.
  """
  nd = kernel.ndim - 2
  ks = kernel.shape[:nd]
  kernel = kernel.astype(x.dtype)
  if (_conv_backend.get() == "onednn" and onednn.supports(x, kernel)
      and output_padding < stride):
    out = tuple((n - 1) * stride - 2 * padding + k + output_padding
                for n, k in zip(x.shape[1:-1], ks))
    return _onednn_conv_transpose(x, kernel, out, stride, padding)
  if nd == 2 and ks == (4, 4) and stride == 2 and padding == 1 and not output_padding:
    return _conv_transpose_4x4_s2(x, kernel)
  # A transposed convolution is a convolution of the stride-dilated input with the
  # spatially flipped kernel, padded by k - 1 - padding on each side.
  flipped = jnp.flip(kernel, axis=tuple(range(nd)))
  pads = [(k - 1 - padding, k - 1 - padding + output_padding) for k in ks]
  return jax.lax.conv_general_dilated(
      x, flipped, window_strides=(1,) * nd, padding=pads,
      lhs_dilation=(stride,) * nd, dimension_numbers=_channels_last(nd))


# A transposed convolution is the input gradient of the convolution that maps its output
# back to its input (the same kernel, in and out swapped): oneDNN's backward data, and its
# own gradients are that convolution's forward and backward weights. output_padding < stride
# keeps that convolution's output the size of x.
@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def _onednn_conv_transpose(x, kernel, out, stride, padding):
  shape = x.shape[:1] + out + kernel.shape[-1:]
  return onednn.conv_backward_data(x, jnp.swapaxes(kernel, -1, -2), shape, stride, padding, 1)


def _onednn_conv_transpose_fwd(x, kernel, out, stride, padding):
  return _onednn_conv_transpose(x, kernel, out, stride, padding), (x, kernel)


def _onednn_conv_transpose_bwd(out, stride, padding, residuals, grad):
  x, kernel = residuals
  swapped = jnp.swapaxes(kernel, -1, -2)
  dx = onednn.conv(grad, swapped, stride, padding, 1)
  dk = onednn.conv_backward_weights(grad, x, swapped.shape, stride, padding, 1)
  return dx, jnp.swapaxes(dk, -1, -2)


_onednn_conv_transpose.defvjp(_onednn_conv_transpose_fwd, _onednn_conv_transpose_bwd)


# Output row 2m takes input rows m - 1 and m through kernel rows 3 and 1; row 2m + 1
# takes rows m and m + 1 through kernel rows 2 and 0 (out = 2 * in - 1 + k).
_PHASE_TAPS = np.array([[3, 1], [2, 0]])


def _conv_transpose_4x4_s2(x, kernel):
  """The 4x4 stride-2 padding-1 transposed convolution as one matrix product.

  Each of the four output phases (row and column parity) is a 2x2 convolution of the
  input, so the 2x2 patches of the input (B, h + 1, w + 1, 4 Cin) times a (4 Cin, 4 Cout)
  matrix give all four, which are then interleaved. The same function as the
  stride-dilated form, without its multiplications by inserted zeros; written as a
  product because XLA's CPU backend takes far longer for the kernel gradient of either
  convolution form (even-sized windows) than for this product's (docs/performance.md).

  Args:
    x: (B, h, w, Cin).
    kernel: (4, 4, Cin, Cout).

  Returns:
    (B, 2h, 2w, Cout).
  """
  b, h, w, cin = x.shape
  cout = kernel.shape[-1]
  # (a, ty, b, tx, Cin, Cout) -> (ty, tx, Cin, a, b, Cout): phase (a, b), tap (ty, tx).
  phases = kernel[_PHASE_TAPS][:, :, _PHASE_TAPS]
  phases = phases.transpose(1, 3, 4, 0, 2, 5).reshape(4 * cin, 4 * cout)
  padded = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
  patches = jnp.concatenate(
      [padded[:, ty:ty + h + 1, tx:tx + w + 1] for ty in range(2) for tx in range(2)], -1)
  y = jnp.dot(patches, phases).reshape(b, h + 1, w + 1, 2, 2, cout)
  # Patch p covers input rows p - 1 and p: phase a sits at p = m + a.
  rows = [jnp.stack([y[:, a:a + h, c:c + w, a, c] for c in range(2)], 3) for a in range(2)]
  return jnp.stack(rows, 2).reshape(b, 2 * h, 2 * w, cout)
