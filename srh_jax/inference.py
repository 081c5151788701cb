"""Inference on arbitrary images: standardise, pad to the model's grid, run, crop back.

  variables, model_config = inference.load_variables("converted/kitti")
  disparity = srh_jax.predict(variables, left_uint8, right_uint8, max_disp=192)

Also the command line (`python -m srh_jax.predict` or `srh-predict`), which writes
disparity (PFM, KITTI PNG, .npy, colour PNG), depth (PFM) and coloured point clouds (PLY)
for one pair, two folders or two glob patterns of pairs:

  srh-predict left.png right.png --checkpoint converted/kitti --pfm --color
  srh-predict 'MiddEval3/trainingQ/*/im0.png' 'MiddEval3/trainingQ/*/im1.png' \
      --checkpoint converted/sceneflow --max_disp 256 --calib auto --depth --ply --out out/

The command line reads either a training checkpoint (`srh_jax.checkpoints`) or a
variables checkpoint, the form `srh_jax.convert_pytorch` writes for the released weights:
a directory holding an orbax checkpoint of {"params", "batch_stats"} under `variables/`
and the model fields (max_disp at training, aggregation) in `model.json`.
"""

import argparse
import functools
import glob
import json
import os
import shutil
import time
import warnings

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from srh_jax import checkpoints
from srh_jax import visualize
from srh_jax.data import io
from srh_jax.data import transforms
from srh_jax.models import srhnet

VARIABLES_SUBDIR = "variables"
MODEL_FILE = "model.json"
_FORMAT = "srh-jax variables"
# Model fields a variables checkpoint records; the rest are run-time choices.
MODEL_FIELDS = ("max_disp", "aggregation")
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".ppm", ".bmp", ".tif", ".tiff")


def _as_batch(image, which):
  """uint8 (H, W), (H, W, 1|3) or (B, H, W, 1|3) -> (B, H, W, 3); second value: was batched."""
  image = np.asarray(image)
  if image.ndim == 2:
    image = image[..., None]
  batched = image.ndim == 4
  if image.ndim == 3:
    image = image[None]
  if image.ndim != 4 or image.shape[-1] not in (1, 3):
    raise ValueError(f"{which} image must be (H, W), (H, W, 1|3) or (B, H, W, 1|3), got shape "
                     f"{np.shape(image)}")
  if image.shape[-1] == 1:
    image = np.repeat(image, 3, axis=-1)
  return image, batched


def padded_size(height, width):
  """The size the model runs at: multiples of 16, at least 256 in each direction."""
  up = lambda n: max(256, -(-n // 16) * 16)
  return up(height), up(width)


@functools.lru_cache(maxsize=None)
def _jitted_apply(**model_options):
  model = srhnet.SRHNet(**model_options)
  return jax.jit(lambda variables, left, right: model.apply(variables, left, right))


def predict(variables, left, right, *, max_disp=192, **model_options):
  """Disparity of the left view for uint8 image pairs of any size.

  Each image is standardised per channel (as the release does), zero-padded at the top
  and left (as the release's test code does) to `padded_size`, and the disparity is
  cropped back.

  Args:
    variables: the model variables ({"params", "batch_stats"}).
    left, right: uint8 images (H, W), (H, W, 1|3) or (B, H, W, 1|3), the same shape.
    max_disp: disparity range at test time (a multiple of 4; need not match training).
    **model_options: further `SRHNet` fields (aggregation, regression, dtype, ...).

  Returns:
    float32 numpy disparity (H, W), or (B, H, W) for batched input.
  """
  left, batched = _as_batch(left, "left")
  right, _ = _as_batch(right, "right")
  if left.shape != right.shape:
    raise ValueError(f"left and right images differ in shape: {left.shape} vs {right.shape}")
  b, h, w, _ = left.shape
  ph, pw = padded_size(h, w)
  pad = ((0, 0), (ph - h, 0), (pw - w, 0), (0, 0))
  left = np.pad(transforms.standardize(left), pad)
  right = np.pad(transforms.standardize(right), pad)
  disparity = _jitted_apply(max_disp=max_disp, **model_options)(variables, left, right)
  disparity = np.asarray(disparity)[:, ph - h:, pw - w:]
  return disparity if batched else disparity[0]


# Variables checkpoints.


def save_variables(path, variables, model_config, *, source="", overwrite=False):
  """Writes a variables checkpoint: `variables/` (orbax) and `model.json`.

  Args:
    path: directory to create.
    variables: {"params", "batch_stats"} trees of arrays.
    model_config: the `MODEL_FIELDS` of the model the variables belong to.
    source: a note on where the variables came from, kept in model.json.
    overwrite: replace an existing variables checkpoint at path (other directories are
      never removed).
  """
  path = os.path.abspath(os.fspath(path))
  unknown = sorted(set(model_config) - set(MODEL_FIELDS))
  if unknown:
    raise ValueError(f"model_config: unknown fields {unknown}; expected {MODEL_FIELDS}")
  if os.path.exists(path):
    if not overwrite:
      raise FileExistsError(f"{path} exists; choose another directory or pass overwrite "
                            "(--overwrite)")
    if not os.path.isfile(os.path.join(path, MODEL_FILE)):
      raise FileExistsError(f"{path} exists and is not a variables checkpoint (no {MODEL_FILE}); "
                            "not removing it")
    shutil.rmtree(path)
  os.makedirs(path)
  checkpointer = ocp.StandardCheckpointer()
  checkpointer.save(os.path.join(path, VARIABLES_SUBDIR),
                    {"params": variables["params"], "batch_stats": variables["batch_stats"]})
  checkpointer.wait_until_finished()
  with open(os.path.join(path, MODEL_FILE), "w") as f:
    json.dump({"format": _FORMAT, "model": dict(model_config), "source": source}, f, indent=2)


def load_variables(path):
  """Reads model variables for inference from either kind of checkpoint.

  Args:
    path: a variables checkpoint written by `save_variables` (or `convert_pytorch`), or a
      training checkpoint of `srh_jax.checkpoints`: a run's workdir, its checkpoints
      folder or one step's folder (the latest step unless a step's folder is given).

  Returns:
    (variables {"params", "batch_stats"}, model_config dict of the `MODEL_FIELDS` known).
  """
  path = os.path.abspath(os.fspath(path))
  if os.path.isfile(path):
    raise FileNotFoundError(f"{path} is a file, not a checkpoint directory (a PyTorch file: "
                            "convert it with python -m srh_jax.convert_pytorch)")
  model_file = os.path.join(path, MODEL_FILE)
  if not os.path.isfile(model_file):
    try:
      variables, _ = checkpoints.load_variables(path)
    except FileNotFoundError as e:
      raise FileNotFoundError(f"{path} is neither a variables checkpoint (no {MODEL_FILE}) nor a "
                              f"training checkpoint ({e})") from None
    return variables, _training_model_config(path)
  with open(model_file) as f:
    meta = json.load(f)
  if meta.get("format") != _FORMAT:
    raise ValueError(f"{model_file}: format {meta.get('format')!r}, expected {_FORMAT!r}")
  variables = ocp.StandardCheckpointer().restore(os.path.join(path, VARIABLES_SUBDIR))
  return variables, meta["model"]


def _training_model_config(path):
  """The `MODEL_FIELDS` recorded in a training checkpoint's config item."""
  config = checkpoints.load_config(path)
  model_config = {}
  if "max_disp" in config:
    model_config["max_disp"] = config["max_disp"]
  if "aggregation" in config.get("model", {}):
    model_config["aggregation"] = config["model"]["aggregation"]
  return model_config


@functools.lru_cache(maxsize=4)
def random_variables(seed=0, **model_options):
  """Random variables in `SRHNet(**model_options)`'s layout, for timing and memory checks.

  Drawn directly from the tree's shapes (kernels normal with std 1/sqrt(fan_in), norm
  scales near 1, running variances in [1, 2]) without tracing the model, so they take
  seconds where `SRHNet().init` compiles the network; cached per arguments (the arrays are
  immutable). Not the release's initialisation: train from `SRHNet().init`.

  Returns:
    {"params", "batch_stats"} of jax arrays.
  """
  image = jax.ShapeDtypeStruct((1, 256, 256, 3), jnp.float32)
  shapes = jax.eval_shape(srhnet.SRHNet(**model_options).init, jax.random.key(0), image, image)
  leaves, treedef = jax.tree_util.tree_flatten_with_path(shapes)
  # numpy draws: jax.random would compile a kernel for every distinct shape.
  rng = np.random.default_rng(seed)
  values = []
  for path, leaf in leaves:
    name = path[-1].key
    if name == "kernel":
      value = rng.standard_normal(leaf.shape) / np.sqrt(np.prod(leaf.shape[:-1]))
    elif name == "var":
      value = rng.uniform(1.0, 2.0, leaf.shape)
    elif name == "scale":
      value = 1.0 + 0.1 * rng.standard_normal(leaf.shape)
    else:  # biases and running means
      value = 0.1 * rng.standard_normal(leaf.shape)
    values.append(jnp.asarray(value, leaf.dtype))
  return jax.tree_util.tree_unflatten(treedef, values)


# Checks that save users' time.


def vertical_misalignment(left, right, min_matches=20):
  """Median vertical offset of ORB feature matches between two views, in pixels.

  Args:
    left, right: uint8 (H, W, 3) RGB images.
    min_matches: fewer cross-checked matches than this give no estimate.

  Returns:
    float median |y_left - y_right| over the matches, or None when there are too few.
  """
  orb = cv2.ORB_create(nfeatures=2000)
  found = [orb.detectAndCompute(cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY),
                                None) for image in (left, right)]
  (keys_l, desc_l), (keys_r, desc_r) = found
  if desc_l is None or desc_r is None:
    return None
  matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(desc_l, desc_r)
  if len(matches) < min_matches:
    return None
  dy = [abs(keys_l[m.queryIdx].pt[1] - keys_r[m.trainIdx].pt[1]) for m in matches]
  return float(np.median(dy))


def warn_if_unrectified(left, right, name, threshold=1.0):
  """Warns when the pair's matched features are vertically offset by more than threshold px."""
  offset = vertical_misalignment(left, right)
  if offset is not None and offset > threshold:
    warnings.warn(
        f"{name}: the pair looks unrectified: matched features have a median vertical offset "
        f"of {offset:.2f} px (> {threshold:g} px); SRH-Net searches along rows only, so rectify "
        "the images first", stacklevel=2)


def check_max_disp(max_disp):
  """Raises ValueError unless max_disp is a positive multiple of 4."""
  if max_disp <= 0 or max_disp % 4:
    raise ValueError(f"max_disp must be a positive multiple of 4 (the cost maps are at 1/4 "
                     f"scale), got {max_disp}; try {max(4, round(max_disp / 4) * 4)}")


# Depth and point clouds.


def depth_from_disparity(disparity, focal, baseline, doffs=0.0):
  """Depth Z = baseline * focal / (disparity + doffs), in the units of baseline.

  Args:
    disparity: (H, W) disparity in pixels.
    focal: focal length in pixels.
    baseline: camera baseline (Middlebury and ETH3D calib.txt: millimetres).
    doffs: x-difference of the principal points (Middlebury), pixels.

  Returns:
    float32 (H, W) depth; +inf where disparity + doffs <= 0.
  """
  denominator = np.asarray(disparity, np.float64) + doffs
  with np.errstate(divide="ignore"):
    depth = np.where(denominator > 0, baseline * focal / np.maximum(denominator, 1e-30), np.inf)
  return depth.astype(np.float32)


def point_cloud(depth, image, focal, cx, cy):
  """Back-projects a depth map to coloured 3D points in the left camera's frame.

  Args:
    depth: (H, W) depth, +inf (or non-finite) where unknown.
    image: uint8 (H, W, 3) RGB colours.
    focal: focal length in pixels.
    cx, cy: principal point in pixels.

  Returns:
    (points float32 (N, 3) as X right, Y down, Z forward; colours uint8 (N, 3)).
  """
  h, w = depth.shape
  y, x = np.mgrid[0:h, 0:w]
  keep = np.isfinite(depth)
  z = depth[keep]
  points = np.stack([(x[keep] - cx) * z / focal, (y[keep] - cy) * z / focal, z], axis=-1)
  return points.astype(np.float32), image[keep]


def write_ply(path, points, colours):
  """Writes a binary little-endian PLY point cloud with float xyz and uchar rgb."""
  vertex = np.empty(len(points), [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"),
                                  ("green", "u1"), ("blue", "u1")])
  for j, axis in enumerate("xyz"):
    vertex[axis] = points[:, j]
  for j, channel in enumerate(("red", "green", "blue")):
    vertex[channel] = colours[:, j]
  header = ("ply\nformat binary_little_endian 1.0\n"
            f"element vertex {len(points)}\n"
            "property float x\nproperty float y\nproperty float z\n"
            "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
  with open(path, "wb") as f:
    f.write(header.encode("ascii"))
    f.write(vertex.tobytes())


def _principal_point(calib):
  """(cx, cy) from a calib.txt's cam0=[f 0 cx; 0 f cy; 0 0 1]."""
  cam0 = [float(v) for v in calib["cam0"].strip("[]").replace(";", " ").split()]
  return cam0[2], cam0[5]


# The command line.


def find_pairs(left, right):
  """Pairs the inputs of the command line.

  Args:
    left, right: two image files; two folders (pairs share a file name); or two glob
      patterns (pairs in sorted order, e.g. 'scenes/*/im0.png' 'scenes/*/im1.png').

  Returns:
    list of (left path, right path, name), name the left path relative to the common
    folder of the left images, without extension (outputs are named after it).
  """
  if os.path.isfile(left) and os.path.isfile(right):
    return [(left, right, os.path.splitext(os.path.basename(left))[0])]
  if os.path.isdir(left) and os.path.isdir(right):
    names = sorted(n for n in os.listdir(left) if n.lower().endswith(IMAGE_EXTENSIONS))
    missing = [n for n in names if not os.path.isfile(os.path.join(right, n))]
    if missing:
      raise FileNotFoundError(f"{right} lacks the right images of {missing}")
    lefts = [os.path.join(left, n) for n in names]
    rights = [os.path.join(right, n) for n in names]
  else:
    lefts, rights = sorted(glob.glob(left)), sorted(glob.glob(right))
    if len(lefts) != len(rights):
      raise ValueError(f"{left!r} matches {len(lefts)} files but {right!r} matches "
                       f"{len(rights)}; pairs are formed in sorted order, so the counts must agree")
  if not lefts:
    raise FileNotFoundError(f"no images found for {left!r} (a file, a folder or a glob pattern)")
  root = os.path.commonpath([os.path.dirname(os.path.abspath(p)) for p in lefts])
  return [(l, r, os.path.splitext(os.path.relpath(os.path.abspath(l), root))[0])
          for l, r in zip(lefts, rights)]


def _parse_args(argv):
  parser = argparse.ArgumentParser(
      prog="srh-predict", description="SRH-Net disparity (and depth) for rectified stereo pairs.",
      epilog="Outputs go to OUT/NAME*, NAME the left image's path relative to the common folder "
      "of the left images, without extension. Depth and points are in the baseline's unit "
      "(millimetres for calib.txt). Pairs whose features are vertically offset by more than "
      "1 px get a warning. The first pair of each size includes compilation time.")
  parser.add_argument("left", help="left image, folder of left images, or glob pattern")
  parser.add_argument("right", help="right image, folder of right images, or glob pattern")
  weights = parser.add_mutually_exclusive_group(required=True)
  weights.add_argument("--checkpoint", help="a training run's workdir or checkpoint folder, a "
                       "variables checkpoint (see srh_jax.convert_pytorch), or a released "
                       "PyTorch .pth file (needs torch)")
  weights.add_argument("--random_init", type=int, metavar="SEED",
                       help="random weights: for timing and memory checks only")
  parser.add_argument("--max_disp", type=int,
                      help="disparity range at test time, a multiple of 4 (default: the "
                      "checkpoint's training value, else 192); memory does not grow with it")
  parser.add_argument("--out", default=".", help="output folder (default: the current one)")
  parser.add_argument("--pfm", action="store_true", help="write NAME.pfm (disparity)")
  parser.add_argument("--png", action="store_true",
                      help="write NAME.png (disparity as KITTI 16-bit PNG, value = 256 d)")
  parser.add_argument("--npy", action="store_true", help="write NAME.npy (float32 disparity)")
  parser.add_argument("--color", action="store_true", help="write NAME_color.png")
  parser.add_argument("--color_scale", default="pair",
                      help="top of the colour scale: 'pair' (each pair's largest disparity), "
                      "'folder' (the largest over all pairs) or a number of pixels")
  parser.add_argument("--calib", help="Middlebury/ETH3D calib.txt for every pair, or 'auto' "
                      "for the calib.txt beside each left image")
  parser.add_argument("--focal", type=float, help="focal length in pixels (instead of --calib)")
  parser.add_argument("--baseline", type=float,
                      help="baseline (instead of --calib); depth comes out in its units")
  parser.add_argument("--doffs", type=float, default=0.0,
                      help="principal point x-offset of the right camera, px (with --focal)")
  parser.add_argument("--depth", action="store_true", help="write NAME_depth.pfm")
  parser.add_argument("--ply", action="store_true", help="write NAME.ply (coloured points)")
  parser.add_argument("--regression", default="streaming", choices=("streaming", "volume"),
                      help="'streaming' (default) keeps memory flat in max_disp; 'volume' is "
                      "the release's form, same result")
  args = parser.parse_args(argv)
  if args.color_scale not in ("pair", "folder"):
    try:
      args.color_scale = float(args.color_scale)
    except ValueError:
      parser.error(f"--color_scale must be 'pair', 'folder' or a number, got {args.color_scale!r}")
  if (args.focal is None) != (args.baseline is None):
    parser.error("--focal and --baseline go together")
  if args.calib and args.focal is not None:
    parser.error("give --calib or --focal/--baseline, not both")
  if (args.depth or args.ply) and not (args.calib or args.focal is not None):
    parser.error("--depth and --ply need the calibration: --calib, or --focal and --baseline")
  if not (args.pfm or args.png or args.npy or args.color or args.depth or args.ply):
    parser.error("nothing to write: choose outputs among --pfm --png --npy --color --depth --ply")
  if args.max_disp is not None:
    try:
      check_max_disp(args.max_disp)
    except ValueError as e:
      parser.error(str(e))
  return args


def _load_weights(args):
  """(variables, model_config) from --checkpoint or --random_init."""
  if args.random_init is not None:
    return random_variables(args.random_init), {"aggregation": "srh"}
  if os.path.isfile(args.checkpoint):
    # Imported here: it needs torch, an optional extra.
    from srh_jax import convert_pytorch  # pylint: disable=import-outside-toplevel
    variables, _ = convert_pytorch.convert_state_dict(
        convert_pytorch.load_torch_checkpoint(args.checkpoint))
    return variables, {"max_disp": convert_pytorch.RELEASE_MAX_DISP, "aggregation": "srh"}
  return load_variables(args.checkpoint)


def _calibrations(args, pairs):
  """{left path: (focal, baseline, doffs, cx, cy)}, read before any pair runs.

  With --focal and --baseline the principal point is None: the image centre.
  """
  if not (args.depth or args.ply):
    return {}
  calibrations = {}
  for left_path, _, _ in pairs:
    if args.focal is not None:
      calibrations[left_path] = (args.focal, args.baseline, args.doffs, None, None)
      continue
    calib = io.read_calib(os.path.join(os.path.dirname(left_path), "calib.txt")
                          if args.calib == "auto" else args.calib)
    calibrations[left_path] = (calib["focal_length"], calib["baseline"], calib["doffs"],
                               *_principal_point(calib))
  return calibrations


def main(argv=None):
  """Runs the command line (`srh-predict --help`); argv defaults to sys.argv[1:]."""
  args = _parse_args(argv)
  pairs = find_pairs(args.left, args.right)
  calibrations = _calibrations(args, pairs)
  variables, model_config = _load_weights(args)
  max_disp = args.max_disp or model_config.get("max_disp", 192)
  if args.png and max_disp >= 256:
    raise ValueError(f"--png (KITTI 16-bit, d * 256) holds disparities below 256 px but max_disp "
                     f"is {max_disp}; use --pfm or --npy")
  inputs = {os.path.abspath(p) for pair in pairs for p in pair[:2]}
  # With a folder-wide colour scale the colour images wait for the last pair.
  folder_colors = {}
  seen_sizes = set()
  for left_path, right_path, name in pairs:
    left, right = io.read_image(left_path), io.read_image(right_path)
    if left.shape != right.shape:
      raise ValueError(f"{left_path} is {left.shape[1]}x{left.shape[0]} but {right_path} is "
                       f"{right.shape[1]}x{right.shape[0]}: a rectified pair has one size")
    warn_if_unrectified(left, right, name)
    h, w, _ = left.shape
    start = time.perf_counter()
    disparity = predict(variables, left, right, max_disp=max_disp,
                        aggregation=model_config.get("aggregation", "srh"),
                        regression=args.regression)
    seconds = time.perf_counter() - start
    size = padded_size(h, w)
    note = "" if size in seen_sizes else " (first pair of this size: includes compilation)"
    seen_sizes.add(size)

    base = os.path.join(args.out, name)
    os.makedirs(os.path.dirname(os.path.abspath(base)), exist_ok=True)

    def output(suffix):
      path = base + suffix
      if os.path.abspath(path) in inputs:
        raise FileExistsError(f"{path} is an input image; choose another --out")
      return path

    if args.pfm:
      io.write_pfm(output(".pfm"), disparity)
    if args.png:
      io.write_kitti_disparity(output(".png"), disparity)
    if args.npy:
      np.save(output(".npy"), disparity)
    if left_path in calibrations:
      focal, baseline, doffs, cx, cy = calibrations[left_path]
      if cx is None:
        cx, cy = (w - 1) / 2, (h - 1) / 2
      depth = depth_from_disparity(disparity, focal, baseline, doffs)
      if args.depth:
        io.write_pfm(output("_depth.pfm"), depth)
      if args.ply:
        write_ply(output(".ply"), *point_cloud(depth, left, focal, cx, cy))
    if args.color and args.color_scale == "folder":
      folder_colors[output("_color.png")] = disparity
    elif args.color:
      vmax = disparity.max() if args.color_scale == "pair" else args.color_scale
      _write_color(output("_color.png"), disparity, vmax)
    print(f"{name}: {w}x{h}, max_disp {max_disp}, disparity {disparity.min():.2f}.."
          f"{disparity.max():.2f} px, {seconds:.2f} s{note}", flush=True)
  if folder_colors:
    vmax = max(d.max() for d in folder_colors.values())
    for path, disparity in folder_colors.items():
      _write_color(path, disparity, vmax)


def _write_color(path, disparity, vmax):
  """Writes (H, W) disparity as a colour-mapped PNG whose scale spans [0, vmax]."""
  rgb = visualize.colorize_disparity(disparity, vmin=0.0, vmax=float(vmax))
  if not cv2.imwrite(path, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
    raise OSError(f"could not write {path}")
