"""Tests for srh_jax/geometry.py: depth and 3D points against hand-computed values, PLY bytes."""

import numpy as np

from srh_jax import geometry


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
