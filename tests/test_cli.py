"""Tests for srh_jax/cli.py: the srh-predict command line, its checks and its outputs.

The network runs with random weights at max_disp 16 on 200x250 images (padded to 256x256),
one compiled function shared by every test; what is checked is the plumbing: file formats
against each other and against hand-computed depth and 3D points, pairing, checks, errors.
"""

import os
import re
import subprocess
import sys

import cv2
import numpy as np
import pytest

from srh_jax.checkpoints import formats
from srh_jax import cli
from srh_jax import geometry
from srh_jax.data import readers
from srh_jax import visualize
import test_geometry

H, W, MAX_DISP = 200, 250, 16
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _pair(seed, dy=0):
  """(left, right) of size H x W: right(x, y) = left(x + 3, y + dy)."""
  return test_geometry.texture_pair(seed, H, W, dy=dy)


def _write_rgb(path, image):
  os.makedirs(os.path.dirname(path), exist_ok=True)
  assert cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))


def _run(args):
  cli.main([str(a) for a in args] + ["--random_init", "0", "--max_disp", str(MAX_DISP)])


def test_bad_max_disp_is_a_usage_error(capsys):
  with pytest.raises(SystemExit):
    cli.main(["l.png", "r.png", "--random_init", "0", "--max_disp", "30", "--pfm"])
  assert "max_disp must be a positive multiple of 4" in capsys.readouterr().err


def test_find_pairs(tmp_path):
  left, right = _pair(0)
  for side, image in (("image_2", left), ("image_3", right)):
    for name in ("000000_10.png", "000001_10.png"):
      _write_rgb(tmp_path / side / name, image)
  one = cli.find_pairs(str(tmp_path / "image_2/000001_10.png"),
                             str(tmp_path / "image_3/000001_10.png"))
  assert [p[2] for p in one] == ["000001_10"]
  folders = cli.find_pairs(str(tmp_path / "image_2"), str(tmp_path / "image_3"))
  assert [(os.path.basename(l), os.path.basename(r), n) for l, r, n in folders] == [
      ("000000_10.png", "000000_10.png", "000000_10"),
      ("000001_10.png", "000001_10.png", "000001_10")]
  os.remove(tmp_path / "image_3/000001_10.png")
  with pytest.raises(FileNotFoundError, match="000001_10.png"):
    cli.find_pairs(str(tmp_path / "image_2"), str(tmp_path / "image_3"))
  with pytest.raises(ValueError, match="matches 2 files but .* matches 1"):
    cli.find_pairs(str(tmp_path / "image_2/*.png"), str(tmp_path / "image_3/*.png"))
  with pytest.raises(FileNotFoundError, match="no images found"):
    cli.find_pairs(str(tmp_path / "nothing/*.png"), str(tmp_path / "none/*.png"))


def test_different_sizes_are_an_error(tmp_path):
  left, right = _pair(0)
  _write_rgb(tmp_path / "l.png", left)
  _write_rgb(tmp_path / "r.png", right[:, :240])
  with pytest.raises(ValueError, match=r"l.png is 250x200 but .*r.png is 240x200"):
    _run([tmp_path / "l.png", tmp_path / "r.png", "--pfm", "--out", tmp_path])


def test_errors_before_running(tmp_path):
  left, right = _pair(0)
  _write_rgb(tmp_path / "scene/im0.png", left)
  _write_rgb(tmp_path / "scene/im1.png", right)
  with pytest.raises(FileNotFoundError, match="scene/calib.txt"):
    _run([tmp_path / "scene/im0.png", tmp_path / "scene/im1.png", "--depth", "--calib", "auto"])
  with pytest.raises(SystemExit):
    _run([tmp_path / "scene/im0.png", tmp_path / "scene/im1.png", "--ply"])
  with pytest.raises(ValueError, match="disparities below 256 px but max_disp is 256"):
    cli.main([str(tmp_path / "scene/im0.png"), str(tmp_path / "scene/im1.png"),
                    "--random_init", "0", "--max_disp", "256", "--png"])


def test_single_pair_outputs(tmp_path, capsys):
  left, right = _pair(2)
  _write_rgb(tmp_path / "in/left.png", left)
  _write_rgb(tmp_path / "in/right.png", right)
  out = tmp_path / "out"
  _run([tmp_path / "in/left.png", tmp_path / "in/right.png", "--out", out, "--pfm", "--png",
        "--npy", "--color", "--focal", 100, "--baseline", 50, "--depth", "--ply"])
  disparity = np.load(out / "left.npy")
  assert disparity.shape == (H, W) and disparity.dtype == np.float32
  assert 0 <= disparity.min() and disparity.max() <= MAX_DISP
  np.testing.assert_array_equal(readers.read_pfm(out / "left.pfm"), disparity)
  kitti, valid = readers.read_kitti_disparity(out / "left.png")
  assert valid.all()
  np.testing.assert_allclose(kitti, disparity, atol=1 / 512 + 1e-6)
  np.testing.assert_allclose(readers.read_pfm(out / "left_depth.pfm"), 5000.0 / disparity, rtol=1e-5)
  header, vertex = test_geometry.read_ply(out / "left.ply")
  assert f"element vertex {H * W}" in header
  # Pixel (x=7, y=5): X = (x - cx) Z / f with the principal point at the image centre.
  p = vertex[5 * W + 7]
  z = 5000.0 / disparity[5, 7]
  np.testing.assert_allclose([p["x"], p["y"], p["z"]],
                             [(7 - (W - 1) / 2) * z / 100, (5 - (H - 1) / 2) * z / 100, z],
                             rtol=1e-5)
  assert (p["r"], p["g"], p["b"]) == tuple(left[5, 7])
  assert cv2.imread(str(out / "left_color.png")).shape == (H, W, 3)
  line = capsys.readouterr().out.strip().splitlines()[-1]
  assert line.startswith(f"left: {W}x{H}, max_disp {MAX_DISP}, disparity "
                         f"{disparity.min():.2f}..{disparity.max():.2f} px, ")
  # An output never replaces an input image.
  with pytest.raises(FileExistsError, match="is an input image"):
    _run([tmp_path / "in/left.png", tmp_path / "in/right.png", "--out", tmp_path / "in", "--png"])


def test_default_regression_is_the_window(tmp_path):
  # srh-predict's default soft-argmin is the window, not the release's whole-range mean.
  left, right = _pair(3)
  _write_rgb(tmp_path / "in/left.png", left)
  _write_rgb(tmp_path / "in/right.png", right)
  maps = {}
  for regression in (None, "window", "streaming"):
    out = tmp_path / str(regression)
    extra = [] if regression is None else ["--regression", regression]
    _run([tmp_path / "in/left.png", tmp_path / "in/right.png", "--out", out, "--npy"] + extra)
    maps[regression] = np.load(out / "left.npy")
  np.testing.assert_array_equal(maps[None], maps["window"])
  assert np.abs(maps[None] - maps["streaming"]).max() > 0.01


def _calib(path, focal, cx, cy, doffs, baseline):
  path.write_text(f"cam0=[{focal} 0 {cx}; 0 {focal} {cy}; 0 0 1]\n"
                  f"cam1=[{focal} 0 {cx + doffs}; 0 {focal} {cy}; 0 0 1]\n"
                  f"doffs={doffs}\nbaseline={baseline}\nwidth={W}\nheight={H}\nndisp=64\n")


def test_globs_calibration_and_folder_colour_scale(tmp_path):
  scenes = {"Adirondack": (0, 1000.0, 10.0, 100.0), "Jadeplant": (3, 800.0, 20.0, 50.0)}
  for scene, (seed, focal, doffs, baseline) in scenes.items():
    left, right = _pair(seed)
    _write_rgb(tmp_path / scene / "im0.png", left)
    _write_rgb(tmp_path / scene / "im1.png", right)
    _calib(tmp_path / scene / "calib.txt", focal, 120.5, 99.5, doffs, baseline)
  out = tmp_path / "out"
  with pytest.warns(UserWarning, match="Jadeplant/im0: .*unrectified"):
    # Replacing one right view by a vertically shifted one must be noticed.
    _write_rgb(tmp_path / "Jadeplant/im1.png", _pair(3, dy=3)[1])
    _run([tmp_path / "*/im0.png", tmp_path / "*/im1.png", "--out", out, "--npy", "--depth",
          "--ply", "--calib", "auto", "--color", "--color_scale", "folder"])
  disparities = {}
  for scene, (_, focal, doffs, baseline) in scenes.items():
    disparity = disparities[scene] = np.load(out / scene / "im0.npy")
    np.testing.assert_allclose(readers.read_pfm(out / scene / "im0_depth.pfm"),
                               baseline * focal / (disparity + doffs), rtol=1e-5)
    _, vertex = test_geometry.read_ply(out / scene / "im0.ply")
    z = baseline * focal / (disparity[0, 0] + doffs)
    np.testing.assert_allclose([vertex[0]["x"], vertex[0]["y"]],
                               [-120.5 * z / focal, -99.5 * z / focal], rtol=1e-5)
  # One scale for the folder: the same images as a fixed scale at the folder's largest
  # disparity, whose pixel takes the top colour.
  vmax = max(float(d.max()) for d in disparities.values())
  with pytest.warns(UserWarning, match="Jadeplant/im0: .*unrectified"):
    _run([tmp_path / "*/im0.png", tmp_path / "*/im1.png", "--out", tmp_path / "fixed",
          "--color", "--color_scale", repr(vmax)])
  top = visualize.colorize_disparity(np.ones((1, 1)), vmin=0, vmax=1)[0, 0]
  for scene, disparity in disparities.items():
    colour = cv2.cvtColor(cv2.imread(str(out / scene / "im0_color.png")), cv2.COLOR_BGR2RGB)
    fixed = cv2.cvtColor(cv2.imread(str(tmp_path / "fixed" / scene / "im0_color.png")),
                         cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(colour, fixed)
    if disparity.max() == vmax:
      np.testing.assert_array_equal(colour[np.unravel_index(disparity.argmax(), disparity.shape)],
                                    top)


def test_module_entry_point():
  result = subprocess.run([sys.executable, "-m", "srh_jax.cli", "--help"], cwd=ROOT,
                          capture_output=True, text=True, env={**os.environ, "PYTHONPATH": ROOT},
                          timeout=120, check=True)
  assert "usage: srh-predict" in result.stdout and "--max_disp" in result.stdout


def test_confidence_and_lr_check_outputs_filter_depth_and_points(tmp_path, capsys):
  left, right = _pair(4)
  _write_rgb(tmp_path / "in/left.png", left)
  _write_rgb(tmp_path / "in/right.png", right)
  out = tmp_path / "out"
  _run([tmp_path / "in/left.png", tmp_path / "in/right.png", "--out", out, "--npy",
        "--confidence", "--color", "--lr_check"])
  disparity = np.load(out / "left.npy")
  confidence = readers.read_pfm(out / "left_confidence.pfm")
  assert confidence.shape == (H, W) and np.all((confidence > 0) & (confidence <= 1))
  assert cv2.imread(str(out / "left_confidence.png")).shape == (H, W, 3)
  lr = cv2.imread(str(out / "left_lr.png"), cv2.IMREAD_UNCHANGED)
  assert lr.shape == (H, W) and set(np.unique(lr)) <= {0, 255}
  # Pixels whose match lies left of the image (x < d) cannot pass the check.
  assert not lr[np.arange(W)[None, :] < np.floor(disparity)].any()
  # Depth and points keep exactly the pixels at or above the threshold that pass the check.
  threshold = float(np.median(confidence))
  _run([tmp_path / "in/left.png", tmp_path / "in/right.png", "--out", tmp_path / "filtered",
        "--confidence", "--min_confidence", threshold, "--lr_check", "--lr_threshold", 2,
        "--focal", 100, "--baseline", 50, "--depth", "--ply"])
  np.testing.assert_array_equal(readers.read_pfm(tmp_path / "filtered/left_confidence.pfm"),
                                confidence)
  lr2 = cv2.imread(str(tmp_path / "filtered/left_lr.png"), cv2.IMREAD_UNCHANGED) == 255
  assert (lr2 >= (lr == 255)).all()  # a looser threshold drops no pixel the 1 px one kept
  kept = (confidence >= threshold) & lr2
  assert 0 < kept.sum() < kept.size
  depth = readers.read_pfm(tmp_path / "filtered/left_depth.pfm")
  np.testing.assert_array_equal(np.isfinite(depth), kept)
  np.testing.assert_allclose(depth[kept], 5000.0 / disparity[kept], rtol=1e-5)
  header, vertex = test_geometry.read_ply(tmp_path / "filtered/left.ply")
  assert f"element vertex {kept.sum()}" in header
  np.testing.assert_allclose(vertex["z"], 5000.0 / disparity[kept], rtol=1e-5)
  for bad, message in ((["--min_confidence", 1.5, "--ply"], r"must be in \[0, 1\], got 1.5"),
                       (["--min_confidence", 0.5], "filters --depth and --ply")):
    with pytest.raises(SystemExit):
      _run([tmp_path / "in/left.png", tmp_path / "in/right.png", "--confidence", "--focal", 1,
            "--baseline", 1] + bad)
    assert re.search(message, capsys.readouterr().err)


def test_max_disp_auto(tmp_path, capsys):
  formats.save_variables(tmp_path / "ckpt", formats.random_variables(0),
                         {"max_disp": MAX_DISP, "aggregation": "srh"})
  left, right = _pair(2)
  _write_rgb(tmp_path / "in/left.png", left)
  _write_rgb(tmp_path / "in/right.png", right)
  cli.main([str(tmp_path / "in/left.png"), str(tmp_path / "in/right.png"), "--checkpoint",
            str(tmp_path / "ckpt"), "--max_disp", "auto", "--scale", "auto", "--npy", "--out",
            str(tmp_path / "out")])
  # Matches 3 px apart: 3 x 1.25 + 8 -> 12, raised to the weights' 16; 16 needs no downscaling.
  out = capsys.readouterr().out
  assert "left: --max_disp auto: 16 px from the pair's feature matches; --scale auto: 1 " in out
  assert f"left: {W}x{H}, max_disp 16, " in out
  flat = np.full((H, W, 3), 128, np.uint8)
  _write_rgb(tmp_path / "in/flat.png", flat)
  with pytest.raises(ValueError, match=r"^flat: --max_disp auto: only 0 .*--max_disp 192$"):
    cli.main([str(tmp_path / "in/flat.png"), str(tmp_path / "in/flat.png"), "--random_init", "0",
              "--max_disp", "auto", "--npy", "--out", str(tmp_path / "out")])
  with pytest.raises(SystemExit):
    _run([tmp_path / "in/left.png", tmp_path / "in/right.png", "--scale", "big", "--npy"])
  assert "expected comma-separated numbers or 'auto'" in capsys.readouterr().err


def test_rectify(tmp_path, capsys):
  # A texture 3 px apart, both views turned by known rotations about the camera centre.
  left, right = _pair(5)
  turn_l = test_geometry._turned(H, W, 0.4, 0.6, 0.5)
  turn_r = test_geometry._turned(H, W, -0.5, -0.5, -0.6)
  _write_rgb(tmp_path / "in/left.png", cv2.warpPerspective(left, turn_l, (W, H)))
  _write_rgb(tmp_path / "in/right.png", cv2.warpPerspective(right, turn_r, (W, H)))
  out = tmp_path / "out"
  _run([tmp_path / "in/left.png", tmp_path / "in/right.png", "--rectify", "--npy", "--out", out])
  assert "left: rectified from " in capsys.readouterr().out
  rect_l, rect_r = (cv2.cvtColor(cv2.imread(str(out / f"left_rectified_{s}.png")),
                                 cv2.COLOR_BGR2RGB) for s in ("left", "right"))
  assert geometry.vertical_misalignment(rect_l, rect_r) < 0.5
  homographies = np.loadtxt(out / "left_homographies.txt")
  assert homographies.shape == (6, 3)
  # The known correspondences (x, y) <-> (x - 3, y), through the known turns and the written
  # homographies, land on one row.
  y, x = np.mgrid[40:H - 40, 40:W - 40].reshape(2, -1).astype(np.float64)
  _, yl = test_geometry._project(homographies[:3] @ turn_l, x, y)
  _, yr = test_geometry._project(homographies[3:] @ turn_r, x - 3, y)
  assert np.percentile(np.abs(yl - yr), 95) < 1.0
  assert np.load(out / "left.npy").shape == (H, W)
  flat = np.full((H, W, 3), 128, np.uint8)
  _write_rgb(tmp_path / "in/flat.png", flat)
  with pytest.raises(ValueError, match=r"^flat: --rectify: fewer than 50 feature matches"):
    _run([tmp_path / "in/flat.png", tmp_path / "in/flat.png", "--rectify", "--out", out])
  with pytest.raises(SystemExit):
    _run([tmp_path / "in/left.png", tmp_path / "in/right.png", "--rectify", "--depth",
          "--focal", 1, "--baseline", 1])
  assert "--rectify's frame has no calibration" in capsys.readouterr().err
