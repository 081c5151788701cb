"""Serialises SRH-Net's evaluation function with `jax.export` (StableHLO), weights included.

  python -m srh_jax.export --checkpoint converted/kitti --height 375 --width 1242 \
      --max_disp 192 srhnet_kitti.jax

The file runs without this codebase, with jax alone:

  exported = jax.export.deserialize(open("srhnet_kitti.jax", "rb").read())
  disparity = exported.call(left, right)  # uint8 (B, 375, 1242, 3) each -> float32 (B, 375, 1242)

The exported function does what `srh_jax.predict` does: per-image standardisation, zero
padding at the top and left to `srhnet.padded_size`, the network, and the crop back.
The batch size is symbolic; height, width and max_disp are fixed at export time.

With --format onnx it writes an ONNX model of one (H, W, 3) pair for onnxruntime instead
(`onnx_model`; srh_jax/export/onnx.py, the onnx extra).
"""

import argparse

import jax
import jax.numpy as jnp

from srh_jax.checkpoints import formats
from srh_jax.checkpoints import pretrained
from srh_jax.data import transforms
from srh_jax.export import onnx as onnx_export
from srh_jax.models import srhnet


def evaluation_function(variables, height, width, max_disp, *, standardize=None,
                        **model_options):
  """The jittable function that maps uint8 image pairs to disparity, weights closed over.

  Args:
    variables: {"params", "batch_stats"}.
    height, width: the image size the function takes.
    max_disp: disparity range (a multiple of 4).
    standardize: uint8 (B, H, W, 3) -> float32 per-image standardisation; default
      `transforms.standardize` (the ONNX export passes its own, `onnx_export.standardize`).
    **model_options: further `SRHNet` fields (aggregation, regression, ...).

  Returns:
    fn(left, right): uint8 (B, height, width, 3) each -> float32 (B, height, width).
  """
  srhnet.check_max_disp(max_disp)
  model = srhnet.SRHNet(max_disp=max_disp, **model_options)
  padded_h, padded_w = srhnet.padded_size(height, width)
  pad = ((0, 0), (padded_h - height, 0), (padded_w - width, 0), (0, 0))

  standardize = standardize or (lambda image: transforms.standardize(image, jnp))

  def fn(left, right):
    left = jnp.pad(standardize(left), pad)
    right = jnp.pad(standardize(right), pad)
    return model.apply(variables, left, right)[:, padded_h - height:, padded_w - width:]

  return fn


def export(variables, height, width, max_disp, *, platforms=("cpu",), **model_options):
  """Exports `evaluation_function` for a symbolic batch size.

  Args:
    variables, height, width, max_disp, **model_options: as `evaluation_function`; the
      convolutions are always XLA's (a file holding oneDNN calls would need this library).
    platforms: the platforms to lower for ("cpu", "cuda", "rocm", "tpu"); one file can
      hold several.

  Returns:
    the `jax.export.Exported`; `.serialize()` gives the bytes to store.
  """
  model_options = dict(model_options, conv_backend="xla")
  fn = evaluation_function(variables, height, width, max_disp, **model_options)
  batch, = jax.export.symbolic_shape("b")
  image = jax.ShapeDtypeStruct((batch, height, width, 3), jnp.uint8)
  return jax.export.export(jax.jit(fn), platforms=tuple(platforms))(image, image)


def onnx_model(variables, height, width, max_disp, **model_options):
  """`evaluation_function` for one image pair, converted to ONNX (`onnx_export`).

  Args:
    variables, height, width, max_disp, **model_options: as `evaluation_function`; the
      convolutions are always XLA's, the standardisation `onnx_export.standardize`.

  Returns:
    the `onnx.ModelProto`: uint8 "left", "right" (height, width, 3) -> float32 "disparity"
    (height, width).
  """
  onnx_export.check_size(height, width)
  model_options = dict(model_options, conv_backend="xla")
  fn = evaluation_function(variables, height, width, max_disp,
                           standardize=onnx_export.standardize, **model_options)
  return onnx_export.convert(lambda left, right: fn(left[None], right[None])[0], height, width)


def main(argv=None):
  parser = argparse.ArgumentParser(prog="python -m srh_jax.export",
                                   description=__doc__.split("\n\n")[0])
  parser.add_argument("out", help="file to write the serialised function to")
  parser.add_argument("--format", default="jax", choices=("jax", "onnx"),
                      help="'jax' (default): jax.export StableHLO, batch size symbolic; 'onnx': "
                      "an ONNX model for onnxruntime, one (H, W, 3) pair (needs the onnx extra)")
  parser.add_argument("--checkpoint",
                      help="a variables checkpoint, a training run's workdir / checkpoint, a "
                      "weights file or a released .pth file (needs torch); default: the weights "
                      "shipped with the package (srh_jax.checkpoints.pretrained)")
  parser.add_argument("--height", type=int, required=True, help="image height")
  parser.add_argument("--width", type=int, required=True, help="image width")
  parser.add_argument("--max_disp", type=int, required=True, help="disparity range, multiple of 4")
  parser.add_argument("--platforms", default="cpu",
                      help="comma-separated platforms to lower for, e.g. cpu,cuda (default cpu)")
  parser.add_argument("--regression", default="streaming", choices=("streaming", "volume"),
                      help="'streaming' (default) keeps memory flat in max_disp")
  args = parser.parse_args(argv)
  try:
    srhnet.check_max_disp(args.max_disp, "--max_disp")
    if args.format == "onnx":
      onnx_export.check_size(args.height, args.width)
  except ValueError as e:
    parser.error(str(e))
  variables, model_config = (formats.load_variables(args.checkpoint) if args.checkpoint
                             else pretrained.load())
  if args.format == "onnx":
    _main_onnx(args, variables, model_config)
    return
  exported = export(variables, args.height, args.width, args.max_disp,
                    platforms=args.platforms.split(","), regression=args.regression,
                    **formats.model_options(model_config))
  data = exported.serialize()
  with open(args.out, "wb") as f:
    f.write(data)
  print(f"wrote {args.out} ({len(data) / 2**20:.1f} MiB): uint8 (B, {args.height}, {args.width}, 3)"
        f" x 2 -> disparity (B, {args.height}, {args.width}), max_disp {args.max_disp}, "
        f"platforms {','.join(exported.platforms)}")


def _main_onnx(args, variables, model_config):
  """`main`'s --format onnx: one self-contained .onnx file."""
  model = onnx_model(variables, args.height, args.width, args.max_disp,
                     regression=args.regression, **formats.model_options(model_config))
  size = onnx_export.save(model, args.out)
  print(f"wrote {args.out} ({size / 2**20:.1f} MiB): ONNX, uint8 left, right ({args.height}, "
        f"{args.width}, 3) -> disparity ({args.height}, {args.width}), max_disp {args.max_disp}")


if __name__ == "__main__":
  main()
