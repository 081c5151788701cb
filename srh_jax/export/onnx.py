"""ONNX export of SRH-Net's evaluation function, weights included (the `onnx` extra).

  python -m srh_jax.export --format onnx --height 375 --width 1242 --max_disp 192 srhnet.onnx

The file runs wherever onnxruntime does, without JAX or this codebase:

  session = onnxruntime.InferenceSession("srhnet.onnx")
  disparity, = session.run(None, {"left": left, "right": right})  # uint8 (H, W, 3) -> (H, W)

The graph does what `srh_jax.predict` does (standardise, pad, run, crop back) at one fixed
image size and max_disp, with XLA's convolutions; the disparity sweep stays one ONNX `Loop`,
so the file does not grow with max_disp. `srh_jax.export.stablehlo.onnx_model` builds the function and
this module converts it with jax2onnx (imported only when converting).
"""

import logging

import jax
import jax.extend as jex
import jax.numpy as jnp

from srh_jax.data import transforms

# The largest image whose per-channel sum of uint8 values fits in int32 (see `standardize`).
MAX_PIXELS = (2**31 - 1) // 255
_NOISY_LOGGERS = ("jax2onnx.plugins.plugin_system", "onnx_ir.serde")


def standardize(image):
  """Per-image, per-channel standardisation of uint8 images with ONNX's reductions.

  `transforms.standardize` sums with a compensated float32 reduction (a custom reducer that
  ONNX has no operator for). Here the mean is an exact int32 sum of the uint8 values over
  the pixel count, split into its integer part and remainder so that the centred values
  are exact integers minus a fraction below 1; the variance is one float32 sum of squares.

  Args:
    image: uint8 (..., H, W, C), with H * W <= MAX_PIXELS.

  Returns:
    float32 array of the same shape, as `transforms.standardize`'s up to float32 rounding.
  """
  axes = (image.ndim - 3, image.ndim - 2)
  count = image.shape[axes[0]] * image.shape[axes[1]]
  values = image.astype(jnp.int32)
  total = jnp.sum(values, axis=axes, keepdims=True)
  # lax.div truncates like ONNX's integer Div, which is the floor for these sums (>= 0).
  whole, part = jax.lax.div(total, count), jax.lax.rem(total, count)
  centred = (values - whole).astype(jnp.float32) - part.astype(jnp.float32) / count
  std = jnp.sqrt(jnp.mean(centred * centred, axis=axes, keepdims=True))
  return centred / jnp.maximum(std, transforms.MIN_STD)


def _inline(closed, *args):
  """Evaluates a ClosedJaxpr with its calls inlined and `stack` as concatenate, for jax2onnx.

  Run under a trace, this re-emits the function as a flat sequence of primitives that the
  converter lowers: `jit` calls and custom-gradient wrappers (the convolutions' custom VJPs,
  `jax.nn.relu`'s custom JVP) become their bodies, `scan` keeps its loop with an inlined
  body, and `stack` (a primitive jax2onnx 0.13 has no rule for) becomes expand_dims and
  concatenate. Tracing the model here, rather than inside jax2onnx, also keeps the
  converter's patched `jax.numpy` functions away from Flax's `nn.scan` (whose carry shapes
  they turn into traced values).

  Args:
    closed: a `jax.extend.core.ClosedJaxpr`.
    *args: its inputs.

  Returns:
    list of its outputs.
  """
  jaxpr, env = closed.jaxpr, {}
  read = lambda v: v.val if isinstance(v, jex.core.Literal) else env[v]
  env.update(zip(jaxpr.constvars, closed.consts))
  env.update(zip(jaxpr.invars, args))
  for eqn in jaxpr.eqns:
    args_in = [read(v) for v in eqn.invars]
    name, params = eqn.primitive.name, eqn.params
    if name == "jit":
      outs = _inline(params["jaxpr"], *args_in)
    elif name in ("custom_vjp_call", "custom_jvp_call"):
      outs = _inline(params["call_jaxpr"], *args_in)
    elif name == "scan":
      outs = _scan(params, args_in)
    elif name == "stack":
      outs = [jnp.concatenate([jnp.expand_dims(a, params["axis"]) for a in args_in],
                              params["axis"])]
    else:
      outs = eqn.primitive.bind(*args_in, **params)
      outs = outs if eqn.primitive.multiple_results else [outs]
    env.update(zip(eqn.outvars, outs))
  return [read(v) for v in jaxpr.outvars]


def _scan(params, args):
  """A `scan` equation's outputs, its body evaluated by `_inline`."""
  num_consts, num_carry = params["num_consts"], params["num_carry"]
  consts, rest = args[:num_consts], args[num_consts:]
  init, xs = rest[:num_carry], rest[num_carry:]

  def body(carry, x):
    outs = _inline(params["jaxpr"], *consts, *carry, *x)
    return outs[:num_carry], outs[num_carry:]

  carry, ys = jax.lax.scan(body, init, xs, length=params["length"],
                           reverse=params["reverse"], unroll=params["unroll"])
  return list(carry) + list(ys)


def check_size(height, width):
  """Raises ValueError unless `standardize`'s int32 sums hold a height x width image."""
  if height * width > MAX_PIXELS:
    raise ValueError(f"--height x --width {height}x{width} is over the ONNX export's "
                     f"{MAX_PIXELS} pixels (its int32 sums of uint8 values would overflow)")


def convert(fn, height, width):
  """Converts fn(left, right) (uint8 (height, width, 3) each) to ONNX with jax2onnx.

  Args:
    fn: a jax function of one image pair (the one `export.onnx_model` builds).
    height, width: its image size.

  Returns:
    the `onnx.ModelProto`, inputs "left" and "right", output "disparity".
  """
  try:
    import jax2onnx  # pylint: disable=import-outside-toplevel
  except ImportError as e:
    raise ImportError("ONNX export needs the onnx extra: pip install 'srh-jax[onnx]'") from e
  image = jax.ShapeDtypeStruct((height, width, 3), jnp.uint8)
  closed = jax.make_jaxpr(fn)(image, image)
  # jax2onnx logs a traceback for each of its plugins that does not import with this jax
  # (dm_pix's, unused here), and onnx_ir a warning for each untyped shape constant.
  loggers = [logging.getLogger(name) for name in _NOISY_LOGGERS]
  levels = [logger.level for logger in loggers]
  for logger in loggers:
    logger.setLevel(logging.ERROR)
  try:
    model = jax2onnx.to_onnx(lambda left, right: _inline(closed, left, right)[0],
                             [image, image], model_name="srhnet",
                             input_names=["left", "right"], output_names=["disparity"])
  finally:
    for logger, level in zip(loggers, levels):
      logger.setLevel(level)
  return clean(model)


def _subgraphs(node):
  """The graphs a node's attributes hold (a Loop's body, an If's branches)."""
  for attribute in node.attribute:
    if attribute.HasField("g"):
      yield attribute.g
    yield from attribute.graphs


def _read_names(graph):
  """Every name a node of the graph or of its subgraphs reads, and the graph's outputs."""
  names = {output.name for output in graph.output}
  for node in graph.node:
    names.update(node.input)
    for subgraph in _subgraphs(node):
      names |= _read_names(subgraph)
  return names


def clean(model):
  """Removes from an `onnx.ModelProto`, in place, what onnxruntime warns about on loading.

  jax2onnx keeps every weight and constant it traced as an initializer, read or not
  (onnxruntime logs "Removing initializer ... It is not used by any node" for each), and
  declares intermediate shapes (`value_info`) that disagree with the shapes ONNX's own
  inference derives for a few broadcasts inside the disparity loop ("Error merging shape
  info"). The unread initializers go, in the graph and in every subgraph (a name a subgraph
  reads from the outer scope counts as read), and so does every `value_info`: the shapes are
  inferred again from the inputs and the operators, by onnxruntime and `onnx.shape_inference`.

  Returns:
    the model.
  """
  def prune(graph):
    read = _read_names(graph)
    kept = [tensor for tensor in graph.initializer if tensor.name in read]
    del graph.initializer[:]
    graph.initializer.extend(kept)
    del graph.value_info[:]
    for node in graph.node:
      for subgraph in _subgraphs(node):
        prune(subgraph)

  prune(model.graph)
  return model


def save(model, path):
  """Writes the ModelProto as one self-contained file; returns its size in bytes."""
  data = model.SerializeToString()
  with open(path, "wb") as f:
    f.write(data)
  return len(data)
