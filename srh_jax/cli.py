"""The command line `srh-predict` (`python -m srh_jax.cli`): disparity, depth and point
clouds for rectified stereo pairs.

  srh-predict left.png right.png --checkpoint converted/kitti --pfm --color
  srh-predict 'MiddEval3/trainingQ/*/im0.png' 'MiddEval3/trainingQ/*/im1.png' \
      --checkpoint converted/sceneflow --max_disp 256 --calib auto --depth --ply --out out/
  srh-predict left.png right.png --confidence --lr_check --min_confidence 0.2 --ply --calib c.txt
  srh-predict left.png right.png --max_disp auto --scale auto --pfm    # range from the pair
  srh-predict handheld_a.jpg handheld_b.jpg --rectify --max_disp auto --color   # uncalibrated

It writes disparity (PFM, KITTI PNG, .npy, colour PNG), depth (PFM), coloured point clouds
(PLY), a per-pixel confidence and a left-right check (which can filter depth and points) for
one pair, two folders or two glob patterns of pairs, and can rectify uncalibrated pairs and
find each pair's disparity range first. This module owns the journey of the user's data:
arguments -> pairs -> calibrations -> output paths -> rectifications and ranges (all checked
before the model runs) -> weights (any format of `srh_jax.checkpoints.load_variables`) ->
`srh_jax.predict` per pair -> files.
"""

import argparse
import glob
import math
import os
import sys
import time

import numpy as np

from srh_jax.checkpoints import formats
from srh_jax.checkpoints import pretrained
from srh_jax.data import readers
from srh_jax import geometry
from srh_jax import inference
from srh_jax.models import regression
from srh_jax.models import srhnet
from srh_jax import visualize

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".ppm", ".bmp", ".tif", ".tiff")


def _scales(text):
  """--scale's value: comma-separated factors -> tuple of floats, or "auto"."""
  if text == "auto":
    return text
  try:
    return tuple(float(s) for s in text.split(","))
  except ValueError:
    raise argparse.ArgumentTypeError(f"expected comma-separated numbers or 'auto', got "
                                     f"{text!r}") from None


def _max_disp(text):
  """--max_disp's value: an int, or "auto"."""
  if text == "auto":
    return text
  try:
    return int(text)
  except ValueError:
    raise argparse.ArgumentTypeError(f"expected a multiple of 4 or 'auto', got {text!r}") from None


def find_pairs(left, right):
  """Pairs the inputs of the command line.

  Args:
    left, right: two image files; two folders (pairs share a file name); or two glob
      patterns (pairs in sorted order, e.g. 'scenes/*/im0.png' 'scenes/*/im1.png').

  Returns:
    list of (left path, right path, name), name the left path relative to the common
    folder of the left images, without extension (outputs are named after it).
  """
  for path in (left, right):
    if not os.path.exists(path) and not any(c in path for c in "*?["):
      raise FileNotFoundError(f"{path} does not exist (expected an image, a folder or a glob "
                              "pattern)")
  if os.path.isdir(left) != os.path.isdir(right):
    raise ValueError(f"{left} and {right}: give two images, two folders or two glob patterns")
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
      "1 px get a warning, and so do disparity maps of which over "
      f"{100 * geometry.SATURATION_SHARE:g} %% lies within {geometry.SATURATION_PX} px of "
      "max_disp (clipped: raise --max_disp or add --scale auto). The first pair of each size "
      "includes compilation time.")
  parser.add_argument("left", help="left image, folder of left images, or glob pattern")
  parser.add_argument("right", help="right image, folder of right images, or glob pattern")
  weights = parser.add_mutually_exclusive_group()
  weights.add_argument("--checkpoint", help="a training run's workdir or checkpoint folder, a "
                       "variables checkpoint (python -m srh_jax.checkpoints converts a .pth), "
                       "a weights file, or a released PyTorch .pth file (needs torch); default: "
                       "the weights shipped with the package (srh_jax.checkpoints.pretrained)")
  weights.add_argument("--random_init", type=int, metavar="SEED",
                       help="random weights: for timing and memory checks only")
  parser.add_argument("--max_disp", type=_max_disp,
                      help="disparity range at test time, a multiple of 4 (default: the "
                      "checkpoint's training value, else 192); memory does not grow with it. "
                      "'auto': each pair's own range from its feature matches (their 99.5th "
                      "percentile horizontal offset x 1.25 + 8 px, rounded up to a multiple of "
                      "4, at least the checkpoint's training value), printed; a pair with too "
                      "few matches is an error")
  parser.add_argument("--rectify", action="store_true",
                      help="for uncalibrated pairs (two handheld shots): rectify each pair from "
                      "its feature matches (geometry.rectify), predict on the rectified pair and "
                      "write NAME_rectified_left.png, NAME_rectified_right.png and "
                      "NAME_homographies.txt (the left then the right 3x3 homography, input "
                      "pixel -> rectified pixel); every disparity output is in the rectified "
                      "frame. A pair with too few matches is an error")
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
  parser.add_argument("--confidence", action="store_true", help="write NAME_confidence.pfm "
                      "(per-pixel confidence in (0, 1], higher = more reliable; with --color also "
                      "NAME_confidence.png)")
  parser.add_argument("--min_confidence", type=float, metavar="C",
                      help="leave pixels of confidence below C out of --depth (as +inf) and --ply")
  parser.add_argument("--lr_check", action="store_true", help="write NAME_lr.png (255 where the "
                      "left and right views' disparities agree, 0 elsewhere; one more network "
                      "pass); --depth and --ply leave out the pixels that fail it")
  parser.add_argument("--lr_threshold", type=float, default=1.0,
                      help="largest disagreement, px, that passes --lr_check (default 1)")
  parser.add_argument("--regression", default="window", choices=regression.MODES,
                      help="'window' (default) averages only +-"
                      f"{regression.WINDOW_RADIUS} px around each pixel's most probable "
                      "disparity (sharper at edges); 'streaming' averages over the whole "
                      "range (the release's protocol) and 'volume' is the release's form of "
                      "it, O(max_disp) memory; the other two are flat in max_disp")
  parser.add_argument("--scale", type=_scales, default=(1.0,),
                      help="resize the pair by this factor before the network and the disparity "
                      "back (default 1: the release's protocol; 1.5: finer matching at 2.25x the "
                      "time); several, comma-separated (e.g. 1,2): each pixel from the factor "
                      "whose disparity distribution is narrowest); 'auto': where max_disp is "
                      f"over {inference.AUTO_SCALE_SLACK:g}x the checkpoint's training range, "
                      "downscale the pair so that it fits that range (printed), else 1")
  args = parser.parse_args(argv)
  if args.color_scale not in ("pair", "folder"):
    try:
      args.color_scale = float(args.color_scale)
    except ValueError:
      parser.error(f"--color_scale must be 'pair', 'folder' or a number, got {args.color_scale!r}")
  if (args.focal is None) != (args.baseline is None):
    parser.error("--focal and --baseline go together")
  for name in ("focal", "baseline", "doffs"):
    value = getattr(args, name)
    if value is not None and not (math.isfinite(value) and (value > 0 or name == "doffs")):
      parser.error(f"--{name} must be a finite number{'' if name == 'doffs' else ' above 0'}, "
                   f"got {value}")
  if args.calib and args.focal is not None:
    parser.error("give --calib or --focal/--baseline, not both")
  if (args.depth or args.ply) and not (args.calib or args.focal is not None):
    parser.error("--depth and --ply need the calibration: --calib, or --focal and --baseline")
  if args.rectify and (args.depth or args.ply or args.calib or args.focal is not None):
    parser.error("--rectify's frame has no calibration, so --depth, --ply, --calib and "
                 "--focal/--baseline do not apply; rectify with the calibration instead")
  if not (args.pfm or args.png or args.npy or args.color or args.depth or args.ply or
          args.confidence or args.lr_check or args.rectify):
    parser.error("nothing to write: choose outputs among --pfm --png --npy --color --depth --ply "
                 "--confidence --lr_check --rectify")
  if args.min_confidence is not None and not 0 <= args.min_confidence <= 1:
    parser.error(f"--min_confidence must be in [0, 1], got {args.min_confidence}")
  if args.min_confidence is not None and not (args.depth or args.ply):
    parser.error("--min_confidence filters --depth and --ply: add one of them")
  if not (math.isfinite(args.lr_threshold) and args.lr_threshold >= 0):
    parser.error(f"--lr_threshold must be a finite number >= 0, got {args.lr_threshold}")
  try:
    inference.check_scale(args.scale, "--scale", allow_auto=True)
    if args.max_disp not in (None, "auto"):
      srhnet.check_max_disp(args.max_disp, "--max_disp")
  except ValueError as e:
    parser.error(str(e))
  return args


def _load_weights(args):
  """(variables, model_config) from --checkpoint, --random_init or the shipped weights."""
  if args.random_init is not None:
    return formats.random_variables(args.random_init), {"aggregation": "srh"}
  if args.checkpoint is None:
    return pretrained.load()
  try:
    return formats.load_variables(args.checkpoint)
  except (OSError, ValueError):
    raise
  # orbax and torch report a corrupt or partial checkpoint with whatever type comes up.
  except Exception as e:  # pylint: disable=broad-except
    raise ValueError(f"--checkpoint {args.checkpoint} cannot be read ({type(e).__name__}: {e}); "
                     "expected a complete checkpoint") from e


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
    calib = readers.read_calib(os.path.join(os.path.dirname(left_path), "calib.txt")
                          if args.calib == "auto" else args.calib)
    calibrations[left_path] = (calib["focal_length"], calib["baseline"], calib["doffs"],
                               *geometry.principal_point(calib))
  return calibrations


def _outputs(args, pairs):
  """{left path: {suffix: output path}} of every file the run writes, their folders created.

  Raises, before anything runs, FileExistsError when an output is an input image or two pairs
  would write the same file, OSError when a folder cannot be created or written.
  """
  suffixes = [suffix for wanted, suffix in (
      (args.pfm, ".pfm"), (args.png, ".png"), (args.npy, ".npy"), (args.depth, "_depth.pfm"),
      (args.ply, ".ply"), (args.color, "_color.png"), (args.confidence, "_confidence.pfm"),
      (args.confidence and args.color, "_confidence.png"), (args.lr_check, "_lr.png"),
      (args.rectify, "_rectified_left.png"), (args.rectify, "_rectified_right.png"),
      (args.rectify, "_homographies.txt")) if wanted]
  inputs = {os.path.abspath(p) for pair in pairs for p in pair[:2]}
  outputs, writers = {}, {}
  for left_path, _, name in pairs:
    outputs[left_path] = {s: os.path.join(args.out, name) + s for s in suffixes}
    for path in outputs[left_path].values():
      if os.path.abspath(path) in inputs:
        raise FileExistsError(f"{path} is an input image; choose another --out")
      other = writers.setdefault(os.path.abspath(path), left_path)
      if other != left_path:
        raise FileExistsError(f"{other} and {left_path} would both write {path} (outputs are "
                              "named after the left image without its extension)")
  for folder in {os.path.dirname(os.path.abspath(p)) for p in writers}:
    os.makedirs(folder, exist_ok=True)
    if not os.access(folder, os.W_OK):
      raise PermissionError(f"cannot write to {folder} (--out {args.out})")
  return outputs


def _read_pair(left_path, right_path):
  """The pair's uint8 RGB images; ValueError unless they have one size."""
  left, right = readers.read_image(left_path), readers.read_image(right_path)
  if left.shape != right.shape:
    raise ValueError(f"{left_path} is {left.shape[1]}x{left.shape[0]} but {right_path} is "
                     f"{right.shape[1]}x{right.shape[0]}: a rectified pair has one size")
  return left, right


def _write_rectified(name, rectified, output):
  """Writes `geometry.rectify`'s views and homographies, says so; returns the views."""
  left, right = rectified["left"], rectified["right"]
  visualize.write_png(output["_rectified_left.png"], left)
  visualize.write_png(output["_rectified_right.png"], right)
  np.savetxt(output["_homographies.txt"],
             np.concatenate([rectified["h_left"], rectified["h_right"]]),
             header="rows 1-3: the left view's homography, rows 4-6: the right view's; each "
             "maps an input pixel (x, y, 1) to the rectified frame, where the left pixel (x, y) "
             "matches the right pixel (x - d, y)")
  print(f"{name}: rectified from {rectified['matches']} feature matches (their median vertical "
        f"offset now {rectified['residual']:.2f} px)", flush=True)
  return left, right


def _check_png(args, max_disp):
  """--png holds disparities below 256 px: ValueError for a larger integer max_disp."""
  if args.png and max_disp != "auto" and max_disp >= 256:
    raise ValueError(f"--png (KITTI 16-bit, d * 256) holds disparities below 256 px but max_disp "
                     f"is {max_disp}; use --pfm or --npy")


def _print_range(name, args, max_disp, scale, trained_max_disp):
  """Says what --max_disp auto and --scale auto chose for the pair."""
  found = []
  if args.max_disp == "auto":
    found.append(f"--max_disp auto: {max_disp} px from the pair's feature matches")
  if args.scale == "auto":
    factor = scale[0]
    found.append(f"--scale auto: {factor:.3g}" + (
        f" (the network runs the pair at {factor:.3g}x with max_disp "
        f"{4 * math.ceil(max_disp * factor / 4)}, the weights' range {trained_max_disp})"
        if factor != 1 else f" (max_disp {max_disp} within {inference.AUTO_SCALE_SLACK:g}x the "
        f"weights' range {trained_max_disp})"))
  if found:
    print(f"{name}: " + "; ".join(found), flush=True)


def main(argv=None):
  """Runs the command line (`srh-predict --help`); argv defaults to sys.argv[1:]."""
  args = _parse_args(argv)
  pairs = find_pairs(args.left, args.right)
  calibrations = _calibrations(args, pairs)
  outputs = _outputs(args, pairs)
  variables, model_config = _load_weights(args)
  trained_max_disp = model_config.get("max_disp", 192)
  max_disp_arg = args.max_disp or trained_max_disp
  _check_png(args, max_disp_arg)
  # Every input checked, and every "auto" range found, before the model runs.
  ranges, rectified = {}, {}
  for left_path, right_path, name in pairs:
    left, right = _read_pair(left_path, right_path)
    try:
      if args.rectify:
        rectified[left_path] = geometry.rectify(left, right)
        left, right = rectified[left_path]["left"], rectified[left_path]["right"]
      ranges[left_path] = inference.choose_range(left[None], right[None], max_disp_arg,
                                                 args.scale, trained_max_disp)
    except ValueError as e:
      raise ValueError(f"{name}: {e}") from e
    _check_png(args, ranges[left_path][0])
  # With a folder-wide colour scale the colour images wait for the last pair.
  folder_colors = {}
  seen_sizes = set()
  for left_path, right_path, name in pairs:
    left, right = _read_pair(left_path, right_path)
    if args.rectify:
      left, right = _write_rectified(name, rectified.pop(left_path), outputs[left_path])
    geometry.warn_if_unrectified(left, right, name)
    h, w, _ = left.shape
    start = time.perf_counter()
    max_disp, scale = ranges[left_path]
    _print_range(name, args, max_disp, scale, trained_max_disp)
    options = dict(max_disp=max_disp, regression=args.regression, scale=scale,
                   **formats.model_options(model_config))
    if args.confidence or args.min_confidence is not None or args.lr_check:
      checks = inference.predict_with_checks(
          variables, left, right, lr_threshold=args.lr_threshold if args.lr_check else None,
          **options)
      disparity = checks["disparity"]
    else:
      checks, disparity = {}, inference.predict(variables, left, right, **options)
    seconds = time.perf_counter() - start
    geometry.warn_if_saturated(disparity, max_disp, name)
    size = srhnet.padded_size(h, w)
    note = "" if size in seen_sizes else " (first pair of this size: includes compilation)"
    seen_sizes.add(size)

    output = outputs[left_path]
    if args.pfm:
      readers.write_pfm(output[".pfm"], disparity)
    if args.png:
      readers.write_kitti_disparity(output[".png"], disparity)
    if args.npy:
      np.save(output[".npy"], disparity)
    if args.confidence:
      readers.write_pfm(output["_confidence.pfm"], checks["confidence"])
      if args.color:
        visualize.write_png(output["_confidence.png"], visualize.colorize_disparity(
            checks["confidence"], vmin=0.0, vmax=1.0, cmap="viridis"))
    if args.lr_check:
      visualize.write_mask(output["_lr.png"], checks["lr_consistent"])
    if left_path in calibrations:
      focal, baseline, doffs, cx, cy = calibrations[left_path]
      if cx is None:
        cx, cy = (w - 1) / 2, (h - 1) / 2
      depth = geometry.depth_from_disparity(disparity, focal, baseline, doffs)
      if args.min_confidence is not None:
        depth[checks["confidence"] < args.min_confidence] = np.inf
      if args.lr_check:
        depth[~checks["lr_consistent"]] = np.inf
      if args.depth:
        readers.write_pfm(output["_depth.pfm"], depth)
      if args.ply:
        geometry.write_ply(output[".ply"], *geometry.point_cloud(depth, left, focal, cx, cy))
    if args.color and args.color_scale == "folder":
      folder_colors[output["_color.png"]] = disparity
    elif args.color:
      vmax = disparity.max() if args.color_scale == "pair" else args.color_scale
      visualize.write_png(output["_color.png"], visualize.colorize_disparity(disparity, 0.0, vmax))
    print(f"{name}: {w}x{h}, max_disp {max_disp}, disparity {disparity.min():.2f}.."
          f"{disparity.max():.2f} px, {seconds:.2f} s{note}", flush=True)
  if folder_colors:
    vmax = max(d.max() for d in folder_colors.values())
    for path, disparity in folder_colors.items():
      visualize.write_png(path, visualize.colorize_disparity(disparity, 0.0, float(vmax)))


def console_main(argv=None):
  """The `srh-predict` entry point: `main`, with a wrong input, output or option reported as
  one line on stderr and exit status 2 (as argparse does) instead of a traceback."""
  try:
    main(argv)
  except (OSError, ValueError) as e:  # FileNotFoundError, FileExistsError, io.FormatError, ...
    print(f"srh-predict: error: {e}".replace("\n", " "), file=sys.stderr)
    sys.exit(2)


if __name__ == "__main__":
  console_main()
