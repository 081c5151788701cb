"""Geometry of a stereo pair: depth from disparity, coloured point clouds, PLY files, the
left-right consistency of two views' disparities, a check that a pair is rectified, its
disparity range from feature matches, and the rectification of an uncalibrated pair.

  depth = geometry.depth_from_disparity(disparity, focal, baseline, doffs)
  points, colours = geometry.point_cloud(depth, left_rgb, focal, cx, cy)
  geometry.write_ply("scene.ply", points, colours)
  agree = geometry.lr_consistency(d_left, d_right, threshold=1.0)
  geometry.warn_if_unrectified(left_rgb, right_rgb, name)
  max_disp = geometry.estimate_max_disp(left_rgb, right_rgb)       # the pair's own range
  geometry.warn_if_saturated(disparity, max_disp, name)
  rectified = geometry.rectify(left_rgb, right_rgb)    # an uncalibrated pair: views, homographies

The range and the rectification check start from the same sparse `matches` (ORB, Lowe's ratio
test, one RANSAC fundamental matrix); `rectify` from the same ORB matches, with its own fit.
"""

import math
import warnings

import cv2
import numpy as np

# `estimate_max_disp`: the upper percentile of the matches' horizontal offsets, and the
# gain and margin on it. Sparse features miss parts of the nearest surfaces (weakly textured or
# repetitive, or within ORB's 31 px of the border), so the margin is generous:
# benchmarks/results/range_auto.md measures how often the range still falls short.
RANGE_PERCENTILE = 99.5
RANGE_GAIN = 1.25
RANGE_MARGIN = 8
# `warn_if_saturated`: the share of pixels within SATURATION_PX of max_disp that warns. The
# soft-argmin of a pixel whose disparity lies beyond the range lands just below max_disp.
SATURATION_PX = 4
SATURATION_SHARE = 0.02
# `rectify`: the matches it needs, and the pull of its camera model towards no rotation (px
# of Sampson distance per radian; the focal length's log_3 pulled RECTIFY_FOCAL_PRIOR as hard).
RECTIFY_MIN_MATCHES = 50
RECTIFY_PRIOR = 20.0
RECTIFY_FOCAL_PRIOR = 0.02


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


def principal_point(calib):
  """(cx, cy) from a calib.txt's cam0=[f 0 cx; 0 f cy; 0 0 1]."""
  cam0 = [float(v) for v in calib["cam0"].strip("[]").replace(";", " ").split()]
  return cam0[2], cam0[5]


def lr_consistency(d_left, d_right, threshold=1.0):
  """Left-right check: where the left view's disparity agrees with the right view's.

  Left pixel x matches right pixel x - d_left(x); the check reads d_right there by linear
  interpolation along the row and passes where |d_left(x) - d_right(x - d_left(x))| <=
  threshold. Occluded pixels (the right view sees what occludes them, with a larger
  disparity) and pixels whose match falls outside the right image fail.

  Args:
    d_left, d_right: (..., H, W) disparities of the left and right views, in pixels.
    threshold: the largest disagreement that passes, pixels.

  Returns:
    bool (..., H, W), True where the two views agree.
  """
  d_left, d_right = np.asarray(d_left, np.float64), np.asarray(d_right, np.float64)
  if d_left.shape != d_right.shape or d_left.ndim < 2:
    raise ValueError(f"lr_consistency expects two (..., H, W) disparities of one shape, got "
                     f"{d_left.shape} and {d_right.shape}")
  width = d_left.shape[-1]
  x = np.arange(width) - d_left
  inside = np.isfinite(x) & (x >= 0) & (x <= width - 1)
  x = np.where(inside, x, 0)
  x0 = np.clip(np.floor(x).astype(np.int64), 0, max(width - 2, 0))
  a = x - x0
  x1 = np.minimum(x0 + 1, width - 1)
  matched = ((1 - a) * np.take_along_axis(d_right, x0, -1) +
             a * np.take_along_axis(d_right, x1, -1))
  with np.errstate(invalid="ignore"):
    return inside & (np.abs(d_left - matched) <= threshold)


def _ratio_matches(left, right):
  """ORB matches of two uint8 RGB views that pass Lowe's ratio test: (points_left,
  points_right), float32 (N, 2) (x, y), or None where either view has no features."""
  # ORB finds no keypoint within its 31 px edge threshold, so a side under 63 px has none, and
  # below a few pixels its 8-level pyramid fails outright (cv2.error in resize).
  if min(left.shape[:2] + right.shape[:2]) < 63:
    return None
  orb = cv2.ORB_create(nfeatures=2000)
  found = [orb.detectAndCompute(cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY),
                                None) for image in (left, right)]
  (keys_l, desc_l), (keys_r, desc_r) = found
  if desc_l is None or desc_r is None:
    return None
  # Repetitive and noise textures match wrongly: Lowe's ratio test keeps the matches whose
  # nearest descriptor is clearly nearer than the second.
  pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(desc_l, desc_r, k=2)
  good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < 0.75 * p[1].distance]
  return (np.float32([keys_l[m.queryIdx].pt for m in good]).reshape(-1, 2),
          np.float32([keys_r[m.trainIdx].pt for m in good]).reshape(-1, 2))


def matches(left, right, min_matches=20):
  """ORB feature matches of two views that agree on one two-view geometry.

  Args:
    left, right: uint8 (H, W, 3) RGB images.
    min_matches: fewer matches than this (after the ratio test, and again after RANSAC) give
      None.

  Returns:
    (points_left, points_right, fundamental): float32 (N, 2) (x, y) positions of the N
    matches that pass Lowe's ratio test and agree, within 1 px, on one fundamental matrix
    (float64 (3, 3), x_right^T F x_left = 0), or None when fewer than min_matches do.
  """
  # Wrong matches that pass the ratio test lift the median above a pixel on rectified
  # pairs, so only the matches consistent with one two-view geometry (a fundamental matrix,
  # by RANSAC within 1 px) count: wrong matches rarely agree on one.
  found = _ratio_matches(left, right)
  if found is None or len(found[0]) < max(min_matches, 8):
    return None
  points_l, points_r = found
  fundamental, inliers = cv2.findFundamentalMat(points_l, points_r, cv2.FM_RANSAC, 1.0, 0.999)
  if inliers is None or fundamental is None or inliers.sum() < min_matches:
    return None
  inliers = inliers.ravel().astype(bool)
  return points_l[inliers], points_r[inliers], fundamental[:3]


def vertical_misalignment(left, right, min_matches=20):
  """Median vertical offset of the pair's `matches`, in pixels.

  Args:
    left, right: uint8 (H, W, 3) RGB images.
    min_matches: as for `matches`.

  Returns:
    float median |y_left - y_right| over the `matches`, or None when there are too few.
  """
  found = matches(left, right, min_matches)
  if found is None:
    return None
  points_l, points_r, _ = found
  return float(np.median(np.abs(points_l[:, 1] - points_r[:, 1])))


def warn_if_unrectified(left, right, name, threshold=1.0):
  """Warns when the pair's matched features are vertically offset by more than threshold px."""
  offset = vertical_misalignment(left, right)
  if offset is not None and offset > threshold:
    warnings.warn(
        f"{name}: the pair looks unrectified: matched features have a median vertical offset "
        f"of {offset:.2f} px (> {threshold:g} px); SRH-Net searches along rows only, so rectify "
        "the images first", stacklevel=2)


def _row_offsets(points_l, points_r, max_dy=1.0):
  """Horizontal offsets x_left - x_right of the matches on one row (|dy| <= max_dy) and not
  far negative: on a rectified pair, the others are wrong matches along repetitive textures."""
  offsets = points_l[:, 0] - points_r[:, 0]
  keep = (np.abs(points_l[:, 1] - points_r[:, 1]) <= max_dy) & (offsets >= -2)
  return offsets[keep]


def estimate_max_disp(left, right, *, at_least=4, min_matches=20):
  """The disparity range of a rectified pair from its sparse `matches`.

  The RANGE_PERCENTILE-th percentile of the horizontal offsets x_left - x_right of the matches
  on one row, times RANGE_GAIN plus RANGE_MARGIN px, rounded up to a multiple of 4.

  Args:
    left, right: uint8 (H, W, 3) RGB images of a rectified pair.
    at_least: the smallest range returned (e.g. the weights' training range).
    min_matches: fewer matches than this on one row raise.

  Returns:
    int, a multiple of 4, >= at_least.

  Raises:
    ValueError: too few matches (flat or repetitive images, or an unrectified pair).
  """
  found = matches(left, right, min_matches)
  offsets = np.zeros(0) if found is None else _row_offsets(found[0], found[1])
  if len(offsets) < min_matches:
    raise ValueError(f"--max_disp auto: only {len(offsets)} feature matches between the views "
                     f"lie on one row (needs {min_matches}), too few to find the disparity range; "
                     "give it explicitly, e.g. --max_disp 192")
  top = max(float(np.percentile(offsets, RANGE_PERCENTILE)), 0.0)
  return max(int(at_least), 4 * math.ceil((RANGE_GAIN * top + RANGE_MARGIN) / 4))


def saturated_share(disparity, max_disp, within=SATURATION_PX):
  """The share of pixels whose disparity lies within `within` px of max_disp (or above)."""
  return float(np.mean(np.asarray(disparity) >= max_disp - within))


def warn_if_saturated(disparity, max_disp, name, share=SATURATION_SHARE):
  """Warns when more than `share` of the pixels lie within SATURATION_PX of max_disp: the
  scene's disparities likely go beyond the range, and those pixels are clipped."""
  found = saturated_share(disparity, max_disp)
  if found > share:
    warnings.warn(
        f"{name}: {100 * found:.1f} % of the pixels lie within {SATURATION_PX} px of max_disp "
        f"{max_disp}: the scene's disparities likely exceed the range and are clipped; raise "
        "--max_disp (or --max_disp auto), or add --scale auto to downscale the pair",
        stacklevel=2)


def _rotation(x, y, z):
  """Rz @ Ry @ Rx, angles in radians."""
  cx, sx, cy, sy, cz, sz = np.cos(x), np.sin(x), np.cos(y), np.sin(y), np.cos(z), np.sin(z)
  rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
  ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
  rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
  return rz @ ry @ rx


def _rectifying_homographies(params, width, height):
  """The camera model's (H_left, H_right) = (K R_left K^-1, K R_right K^-1), K's focal
  length 3^params[5] (width + height) and principal point the image centre."""
  y_l, z_l, x_r, y_r, z_r, log_focal = params
  focal = 3.0 ** log_focal * (width + height)
  k = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]])
  k_inv = np.linalg.inv(k)
  return k @ _rotation(0.0, y_l, z_l) @ k_inv, k @ _rotation(x_r, y_r, z_r) @ k_inv


def _sampson(fundamental, points_l, points_r):
  """Sampson distances (px) of matches to x_r^T F x_l = 0."""
  a = np.concatenate([points_l, np.ones((len(points_l), 1))], 1)
  b = np.concatenate([points_r, np.ones((len(points_r), 1))], 1)
  fa, fb = a @ fundamental.T, b @ fundamental
  return np.sum(b * fa, 1) / np.sqrt(fa[:, 0] ** 2 + fa[:, 1] ** 2 + fb[:, 0] ** 2 +
                                     fb[:, 1] ** 2)


def apply_homography(homography, points):
  """(N, 2) points (x, y) mapped by a (3, 3) homography."""
  points = np.asarray(points, np.float64)
  mapped = np.concatenate([points, np.ones((len(points), 1))], 1) @ np.asarray(homography).T
  return mapped[:, :2] / mapped[:, 2:]


def rectify(left, right, *, min_matches=RECTIFY_MIN_MATCHES):
  """Rectifies an uncalibrated pair from its ORB matches (those that pass the ratio test).

  Quasi-Euclidean rectification (Fusiello and Irsara, 2008): each view turns about its camera
  centre, H = K R K^-1, K with the principal point at the image centre and one unknown focal
  length; the six unknowns (the left view's rotations about y and z, the right view's about x,
  y and z, the focal length) minimise the matches' Sampson distances to the rectified
  geometry x_r^T H_r^T [e_x]_x H_l x_l = 0, robustly (soft L1 at 4, then 1, then 0.5 px, each
  pass on the matches within 3 times that), from no rotation, with a weak pull towards it
  (RECTIFY_PRIOR px per radian). The pull decides what the matches leave open: features near a
  few planes fit a whole family of epipolar geometries. (A free fundamental matrix by RANSAC,
  and OpenCV's `stereoRectifyUncalibrated` from it, fit such matches as well with far wrong
  geometries, whose homographies fold the images.)

  Then one similarity common to both views (rows stay aligned) fits the left view's warped
  image into the frame, and a horizontal shift of the right view only brings the matches'
  lowest disparities (their 1st percentile) to RANGE_MARGIN px: the network's range starts at
  0, and sparse features miss parts of the farthest surfaces as they do of the nearest.

  Args:
    left, right: uint8 (H, W, 3) RGB images of one size, the right camera displaced to the
      right of the left one (mostly sideways, a little turned: a handheld pair).
    min_matches: fewer matches than this within 1.5 px of the fitted geometry raise.

  Returns:
    dict with "left", "right": uint8 (H, W, 3), the rectified views; "h_left", "h_right":
    float64 (3, 3) homographies from each input view's pixels (x, y, 1) to the rectified
    frame's, so that the rectified left pixel (x, y) matches the rectified right pixel
    (x - d, y), d the disparity in the rectified frame; "matches": how many matches the
    geometry fits; "residual": their median vertical offset after rectification, px.

  Raises:
    ValueError: too few matches fit one geometry.
  """
  import scipy.optimize  # pylint: disable=import-outside-toplevel
  height, width = left.shape[:2]
  found = _ratio_matches(left, right)
  too_few = (f"--rectify: fewer than {min_matches} feature matches between the views agree on "
             "one two-view geometry; the pair cannot be rectified from its images (too little "
             "shared texture, or not two views of one scene)")
  if found is None or len(found[0]) < min_matches:
    raise ValueError(too_few)
  points_l, points_r = (np.asarray(p, np.float64) for p in found)
  e_x = np.array([[0, 0, 0], [0, 0, -1], [0, 1, 0]], np.float64)
  pull = RECTIFY_PRIOR * np.array([1, 1, 1, 1, 1, RECTIFY_FOCAL_PRIOR])

  def distances(params, keep=slice(None)):
    h_left, h_right = _rectifying_homographies(params, width, height)
    return _sampson(h_right.T @ e_x @ h_left, points_l[keep], points_r[keep])

  params, keep = np.zeros(6), np.ones(len(points_l), bool)
  for scale in (4.0, 1.0, 0.5):
    params = scipy.optimize.least_squares(
        lambda p: np.concatenate([distances(p, keep), pull * p]), params, loss="soft_l1",
        f_scale=scale).x
    keep = np.abs(distances(params)) < 3 * scale
  fitted = np.abs(distances(params)) < 1.5
  if fitted.sum() < min_matches:
    raise ValueError(too_few)
  h_left, h_right = _rectifying_homographies(params, width, height)
  corners = apply_homography(h_left, np.float64([[0, 0], [width - 1, 0], [width - 1, height - 1],
                                                 [0, height - 1]]))
  low, high = corners.min(0), corners.max(0)
  fit = min((width - 1) / (high[0] - low[0]), (height - 1) / (high[1] - low[1]))
  similarity = np.float64([[fit, 0, -fit * low[0]], [0, fit, -fit * low[1]], [0, 0, 1]])
  h_left, h_right = similarity @ h_left, similarity @ h_right
  rect_l = apply_homography(h_left, points_l[fitted])
  rect_r = apply_homography(h_right, points_r[fitted])
  shift = float(np.percentile(rect_l[:, 0] - rect_r[:, 0], 1)) - RANGE_MARGIN
  h_right = np.float64([[1, 0, shift], [0, 1, 0], [0, 0, 1]]) @ h_right
  warp = lambda image, homography: cv2.warpPerspective(
      np.ascontiguousarray(image), homography, (width, height), flags=cv2.INTER_LINEAR,
      borderMode=cv2.BORDER_CONSTANT)
  return {"left": warp(left, h_left), "right": warp(right, h_right), "h_left": h_left,
          "h_right": h_right, "matches": int(fitted.sum()),
          "residual": float(np.median(np.abs(rect_l[:, 1] - rect_r[:, 1])))}
