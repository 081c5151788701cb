"""Shapes of the objects of layouts.py, drawn as masks with cv2 at subpixel precision.

Kinds: "polygon" (random or star), "ellipse", "box", "pole" (1-6 px wide, near vertical),
"wire" (1-3 px, sagging), "fence" (repeated bars on two rails), "ring" and "frame" (with a hole),
"cutout" (a polygon with round holes).

Example:
  mask, corner = shapes.draw("fence", rng, size=40.0, height=256, width=512)
"""

import cv2
import numpy as np

KINDS = ("polygon", "ellipse", "box", "pole", "wire", "fence", "ring", "frame", "cutout")
_SHIFT = 4  # subpixel bits for cv2 drawing


def draw(kind, rng, size, height, width, scale=1.0):
  """Draws a random shape of a kind as a mask around an anchor point.

  Args:
    kind: one of KINDS.
    rng: np.random.Generator.
    size: typical radius in pixels.
    height, width: canvas size, for the lengths of poles, wires and fences.
    scale: factor on those lengths and on the widths of poles, wires and fence bars (at least
      1 px, the finest line drawn), for scenes drawn smaller than the frame.

  Returns:
    (mask, low): mask uint8 (h, w), 1 inside; low (2,) int, the position (x, y) of the mask's
    pixel (0, 0) relative to the shape's anchor point (a pole's or fence's foot, another
    shape's centre).
  """
  if kind not in KINDS:
    raise ValueError(f"shapes.draw: unknown shape kind {kind!r}; expected one of {KINDS}")
  if kind == "pole":
    length = rng.uniform(0.3, 1.2) * height * scale
    thick = max(rng.uniform(1, 6) * scale, 1.0)
    angle = rng.normal(np.pi / 2, 0.08)
    ends = np.array([[0, 0], [length * np.cos(angle), -length * np.sin(angle)]])
    return _polylines([ends], thick)
  if kind == "wire":
    length = rng.uniform(0.4, 1.5) * width * scale
    angle = rng.normal(0, 0.3)
    sag = rng.uniform(0, 0.1) * length
    t = np.linspace(-0.5, 0.5, 24)
    points = np.stack([t * length * np.cos(angle), t * length * np.sin(angle) +
                       sag * (1 - 4 * t**2)], -1)
    return _polylines([points], max(rng.uniform(1, 3) * scale, 1.0))
  if kind == "fence":
    count = rng.integers(4, 14)
    gap = rng.uniform(4, 24)
    thick = rng.uniform(1.5, min(8, gap - 1.5))
    # Bars stay at least 1 px wide with a gap of at least 1 px between them.
    gap, thick = max(gap * scale, 3.0), max(thick * scale, 1.0)
    tall = rng.uniform(0.1, 0.45) * height * scale
    bars = [np.array([[i * gap, 0], [i * gap, -tall]]) for i in range(count)]
    rails = [np.array([[0, -f * tall], [(count - 1) * gap, -f * tall]]) for f in (0.15, 0.85)]
    return _polylines(bars + rails, thick)
  angles = np.linspace(0, 2 * np.pi, 40, endpoint=False)
  aspect = rng.uniform(0.3, 1.0)
  if kind == "box" or kind == "frame":
    half = np.array([size, size * aspect]) if rng.random() < 0.5 else np.array(
        [size * aspect, size])
    outline = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half
  elif kind == "polygon" or kind == "cutout":
    count = rng.integers(3, 12)
    star = rng.random() < 0.3
    angles = np.sort(rng.uniform(0, 2 * np.pi, count)) if not star else np.linspace(
        0, 2 * np.pi, 2 * count, endpoint=False)
    radii = size * (np.where(np.arange(len(angles)) % 2 == 0, 1.0, rng.uniform(0.35, 0.7))
                    if star else rng.uniform(0.5, 1.0, len(angles)))
    outline = np.stack([radii * np.cos(angles), radii * np.sin(angles)], -1)
  else:  # ellipse, ring
    outline = np.stack([size * np.cos(angles), size * aspect * np.sin(angles)], -1)
  theta = rng.uniform(0, 2 * np.pi) if kind != "box" else rng.normal(0, 0.05)
  rotation = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
  outline = outline @ rotation.T
  holes = []
  if kind in ("ring", "frame"):
    holes.append(outline * rng.uniform(0.45, 0.85))
  elif kind == "cutout":
    for _ in range(rng.integers(1, 5)):
      centre = rng.uniform(-0.4, 0.4, 2) * size
      radius = rng.uniform(0.06, 0.25) * size
      holes.append(centre + radius * np.stack([np.cos(angles), np.sin(angles)], -1))
  mask, offset = fill(outline, 1)
  for hole in holes:
    cv2.fillPoly(mask, [_fixed(hole - offset)], 0, lineType=cv2.LINE_8, shift=_SHIFT)
  return mask, offset


def _fixed(points):
  """Vertices in cv2's fixed point with _SHIFT fractional bits."""
  return np.round(points * (1 << _SHIFT)).astype(np.int32)


def _bounds(points, pad):
  low = np.floor(points.min(0)).astype(int) - pad
  high = np.ceil(points.max(0)).astype(int) + pad + 1
  return low, high


def fill(outline, pad):
  """Mask of a polygon: (mask uint8 (h, w), low (2,) int position of its pixel (0, 0)).

  Args:
    outline: (K, 2) vertices (x, y).
    pad: pixels of margin around the polygon's bounds.
  """
  low, high = _bounds(outline, pad)
  mask = np.zeros((high[1] - low[1], high[0] - low[0]), np.uint8)
  cv2.fillPoly(mask, [_fixed(outline - low)], 1, lineType=cv2.LINE_8, shift=_SHIFT)
  return mask, low


def _polylines(lines, thick):
  pad = int(np.ceil(thick)) + 1
  low, high = _bounds(np.concatenate(lines), pad)
  mask = np.zeros((high[1] - low[1], high[0] - low[0]), np.uint8)
  # cv2 line thickness is whole pixels; the subpixel position still varies.
  cv2.polylines(mask, [_fixed(line - low) for line in lines], False, 1,
                thickness=max(1, int(round(thick))), lineType=cv2.LINE_8, shift=_SHIFT)
  return mask, low
