"""Tests for srh_jax/geometry.py: depth and 3D points against hand-computed values, PLY bytes,
the rectification check on textures shifted by known offsets."""

import warnings

import cv2
import numpy as np
import pytest

from srh_jax.data import synthetic
from srh_jax.evaluation import baselines
from srh_jax import geometry

H, W = 200, 250


def texture_pair(seed, height, width, dy=0, dx=3):
  """Two views of a blocky, slightly blurred colour texture (plenty of ORB corners).

  Args:
    seed: of the texture.
    height, width: of each view.
    dy, dx: the shift between them, right(x, y) = left(x + dx, y + dy).

  Returns:
    (left, right), uint8 (height, width, 3) RGB.
  """
  h, w = height + 40, width + 50
  rng = np.random.default_rng(seed)
  blocks = rng.integers(0, 256, (h // 8 + 1, w // 8 + 1, 3)).astype(np.uint8)
  big = cv2.GaussianBlur(cv2.resize(blocks, (blocks.shape[1] * 8, blocks.shape[0] * 8),
                                    interpolation=cv2.INTER_NEAREST), (3, 3), 0)[:h, :w]
  return (big[20:20 + height, 20:20 + width],
          big[20 + dy:20 + dy + height, 20 + dx:20 + dx + width])


def read_ply(path):
  """(header lines, structured vertex array) of a binary little-endian xyz + rgb PLY."""
  data = path.read_bytes()
  end = data.index(b"end_header\n") + len(b"end_header\n")
  header = data[:end].decode("ascii").splitlines()
  dtype = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")]
  return header, np.frombuffer(data[end:], dtype)


def test_depth_from_disparity():
  disparity = np.array([[10.0, 0.0], [-5.0, 30.0], [-10.0, -12.0]])
  depth = geometry.depth_from_disparity(disparity, focal=100.0, baseline=50.0, doffs=10.0)
  # Z = 50 * 100 / (d + 10); d + doffs <= 0 has no depth.
  np.testing.assert_allclose(depth, [[250.0, 500.0], [1000.0, 125.0], [np.inf, np.inf]])


def test_point_cloud_and_ply(tmp_path):
  depth = np.array([[2.0, np.inf, 4.0], [1.0, 3.0, 5.0]], np.float32)
  image = np.arange(18, dtype=np.uint8).reshape(2, 3, 3)
  points, colours = geometry.point_cloud(depth, image, focal=2.0, cx=1.0, cy=0.5)
  # X = (x - cx) Z / f, Y = (y - cy) Z / f, in row-major order, the inf pixel left out.
  expected = [[-1.0, -0.5, 2.0], [2.0, -1.0, 4.0], [-0.5, 0.25, 1.0], [0.0, 0.75, 3.0],
              [2.5, 1.25, 5.0]]
  np.testing.assert_allclose(points, expected)
  np.testing.assert_array_equal(colours, image.reshape(-1, 3)[[0, 2, 3, 4, 5]])
  geometry.write_ply(tmp_path / "c.ply", points, colours)
  header, vertex = read_ply(tmp_path / "c.ply")
  assert header[:3] == ["ply", "format binary_little_endian 1.0", "element vertex 5"]
  np.testing.assert_allclose(np.stack([vertex["x"], vertex["y"], vertex["z"]], -1), expected)
  np.testing.assert_array_equal(np.stack([vertex["r"], vertex["g"], vertex["b"]], -1), colours)


def test_principal_point_from_calib():
  calib = {"cam0": "[1000.5 0 120.25; 0 1000.5 99.75; 0 0 1]"}
  assert geometry.principal_point(calib) == (120.25, 99.75)


def test_vertical_misalignment():
  left, right = texture_pair(0, H, W)
  assert geometry.vertical_misalignment(left, right) == pytest.approx(0.0, abs=0.25)
  left, right = texture_pair(0, H, W, dy=4)
  assert geometry.vertical_misalignment(left, right) == pytest.approx(4.0, abs=0.25)
  flat = np.full((H, W, 3), 128, np.uint8)
  assert geometry.vertical_misalignment(flat, flat) is None  # no features: no estimate


@pytest.mark.parametrize("style, seed, index, estimated", [
    ("out_of_style", 3, 1, True), ("train", 1, 1, True), ("train", 1, 7, False)])
def test_vertical_misalignment_of_procedural_pairs(style, seed, index, estimated):
  """Pairs rectified by construction, whose repetitive and noise textures once matched wrongly
  (cross-checked ORB matches alone: median offsets 1.44 px on the first two): 0 px, or no
  estimate where no two-view geometry has enough matches (the third, a noisy checkerboard).
  The same right view moved down by 3 rows is found 3 px off."""
  pair = synthetic.generate(seed, index, 288, 352, 64, style=style)
  left, right = pair["left"], pair["right"]
  offset = geometry.vertical_misalignment(left, right)
  moved = geometry.vertical_misalignment(left[3:], np.roll(right, 3, axis=0)[3:])
  if estimated:
    assert offset == pytest.approx(0.0, abs=0.5)
    assert moved == pytest.approx(3.0, abs=0.25)
  else:
    assert offset is None and moved is None


def test_warn_if_unrectified():
  with pytest.warns(UserWarning, match=r"pair7: .*unrectified.* 4\.00 px"):
    geometry.warn_if_unrectified(*texture_pair(1, H, W, dy=4), "pair7")
  with warnings.catch_warnings():
    warnings.simplefilter("error")
    geometry.warn_if_unrectified(*texture_pair(1, H, W), "pair7")
    flat = np.full((H, W, 3), 128, np.uint8)
    geometry.warn_if_unrectified(flat, flat, "flat")  # too few matches: quiet


def test_estimate_max_disp_of_a_known_shift():
  # right(x) = left(x + 30): every match is 30 px apart, so the range is 30 x 1.25 + 8 = 45.5
  # rounded up to 48, and never below at_least.
  left, right = texture_pair(2, H, W, dx=30)
  assert geometry.estimate_max_disp(left, right) == 48
  assert geometry.estimate_max_disp(left, right, at_least=64) == 64
  flat = np.full((H, W, 3), 128, np.uint8)
  with pytest.raises(ValueError, match=r"--max_disp auto: only 0 feature matches.*--max_disp"):
    geometry.estimate_max_disp(flat, flat)


@pytest.mark.parametrize("style, seed, index, max_disp", [
    ("out_of_style", 3, 2, 96), ("train", 1, 1, 160)])
def test_estimate_max_disp_covers_procedural_pairs(style, seed, index, max_disp):
  """Pairs whose nearest surfaces are textured: the range found covers the true disparities
  and is at most the margin's worth above their maximum."""
  pair = synthetic.generate(seed, index, 368, 640, max_disp, style=style,
                            photometry_effects=False)
  found = geometry.estimate_max_disp(pair["left"], pair["right"])
  top = float(pair["disparity"].max())
  assert np.mean(pair["disparity"] > found) < 0.005
  assert found <= 1.25 * top + 8 + 4


def test_warn_if_saturated():
  disparity = np.linspace(0, 50, H * W).reshape(H, W).astype(np.float32)
  disparity.flat[:int(0.05 * H * W)] = 63.4  # 5 % clipped just below max_disp 64
  assert geometry.saturated_share(disparity, 64) == pytest.approx(0.05, abs=1 / (H * W))
  with pytest.warns(UserWarning, match=r"p1: 5\.0 % .* max_disp 64.*--max_disp.*--scale auto"):
    geometry.warn_if_saturated(disparity, 64, "p1")
  with warnings.catch_warnings():
    warnings.simplefilter("error")
    geometry.warn_if_saturated(disparity, 80, "p1")  # 63.4 is 16.6 px below 80
    disparity.flat[:int(0.05 * H * W)] = 10.0
    geometry.warn_if_saturated(disparity, 53.5, "p1")  # the ramp's top 0.5 px: 1 %
  with pytest.warns(UserWarning, match=r"4\.0 %"):
    geometry.warn_if_saturated(disparity, 52, "p1")  # the ramp's top 2 px of 50: 4 %


def _turned(pair_h, pair_w, x, y, z, focal=400.0):
  """The homography K R K^-1 of a camera turned by (x, y, z) degrees about its centre."""
  k = np.array([[focal, 0, pair_w / 2], [0, focal, pair_h / 2], [0, 0, 1]])
  a, b, c = np.deg2rad([x, y, z])
  rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
  ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
  rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
  return k @ rz @ ry @ rx @ np.linalg.inv(k)


def _project(homography, x, y):
  p = homography @ np.stack([x, y, np.ones_like(x)])
  return p[0] / p[2], p[1] / p[2]


@pytest.mark.parametrize("style, seed, index", [("out_of_style", 3, 1), ("train", 1, 3)])
def test_rectify_undoes_known_rotations(style, seed, index):
  """A procedural pair (rectified by construction, known disparities) whose two views are
  turned by known rotations (a handheld pair: 7-9 px vertical offsets). Rectified, its matches
  are on one row (the check's median under 0.5 px); every non-occluded pixel with its true
  match, carried through the known warps and the found rectification, lands on one row
  (95 % within 1 px); and a stand-in matcher (StereoSGBM) finds the rectified frame's true
  disparities nearly as well as the unwarped pair's."""
  h, w = 256, 320
  pair = synthetic.generate(seed, index, h, w, 48, style=style)
  turn_l, turn_r = _turned(h, w, 0.5, 0.8, 0.7), _turned(h, w, -0.6, -0.7, -0.8)
  left = cv2.warpPerspective(pair["left"], turn_l, (w, h))
  right = cv2.warpPerspective(pair["right"], turn_r, (w, h))
  assert geometry.vertical_misalignment(left, right) > 5
  out = geometry.rectify(left, right)
  assert out["left"].shape == out["right"].shape == (h, w, 3)
  assert geometry.vertical_misalignment(out["left"], out["right"]) < 0.5

  y, x = np.mgrid[0:h, 0:w].astype(np.float64)
  keep = pair["nocc"]
  d = pair["disparity"][keep].astype(np.float64)
  xl, yl = _project(out["h_left"] @ turn_l, x[keep], y[keep])
  xr, yr = _project(out["h_right"] @ turn_r, x[keep] - d, y[keep])
  assert np.percentile(np.abs(yl - yr), 95) < 1.0
  # The true disparity of the rectified frame, at the rectified left pixels that come from a
  # non-occluded pixel inside the unwarped view: rectified x_left - x_right of its match.
  back = np.linalg.inv(out["h_left"] @ turn_l)
  ox, oy = _project(back, x.ravel(), y.ravel())
  oi, oj = np.rint(oy).astype(int), np.rint(ox).astype(int)
  inside = (oi >= 0) & (oi < h) & (oj >= 0) & (oj < w)
  oi, oj = np.clip(oi, 0, h - 1), np.clip(oj, 0, w - 1)
  valid = (inside & pair["nocc"][oi, oj]).reshape(h, w)
  od = pair["disparity"][oi, oj]
  mx, _ = _project(out["h_right"] @ turn_r, ox - od, oy)
  truth = (x.ravel() - mx).reshape(h, w)
  assert valid.mean() > 0.5 and truth[valid].min() > -2
  top = int(16 * np.ceil((truth[valid].max() + 4) / 16))
  epe_rectified = np.abs(baselines.sgbm(out["left"], out["right"], max_disp=top) - truth)[valid]
  epe_unwarped = np.abs(baselines.sgbm(pair["left"], pair["right"], max_disp=64) -
                        pair["disparity"])[pair["nocc"]]
  assert epe_rectified.mean() < 1.5 * epe_unwarped.mean() + 0.5


def test_rectify_refuses_a_pair_without_matches():
  flat = np.full((H, W, 3), 128, np.uint8)
  with pytest.raises(ValueError, match="--rectify: fewer than 50 feature matches"):
    geometry.rectify(flat, flat)
  # Two different textures share no geometry.
  with pytest.raises(ValueError, match="--rectify: fewer than 50"):
    geometry.rectify(texture_pair(0, H, W)[0], texture_pair(1, H, W)[0])
