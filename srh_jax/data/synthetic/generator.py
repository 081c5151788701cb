"""Procedural synthetic stereo pairs with exact ground truth, so training runs without a dataset.

A scene (layouts.py) is a far background, sometimes a side wall,
often a ground plane receding to a horizon, and 6-25 objects (polygons, boxes, cuboids, poles,
wires, fences, rings, frames, shapes with holes; shapes.py), each with its own left-view
disparity field D(x, y): planes and curved surfaces. Textures (textures.py) are bundled
photographs and procedural patterns, some textureless, some repetitive; curved surfaces are
shaded by their slope. Each layer lives on a canvas that extends ceil(max_disp) columns right of
the left frame (where the right camera sees) and is rendered into both views:
  left view: pixel x shows the layer's point x;
  right view: along each row the map x -> x_r = x - D(x, y) is strictly increasing
    (|dD/dx| <= 1/2), so it is inverted by interpolation, x(x_r), and pixel x_r shows the point
    x(x_r), with disparity x(x_r) - x_r: the same surface points, seen from the other camera.
Both views sample the layer's texture and coverage at sub-pixel positions (the left one at a
random offset per layer), so both are interpolated alike and edges are anti-aliased alike.
Visibility in each view is a z-buffer on disparity (larger = nearer; a 3D point has the same
disparity in both views); a left pixel is non-occluded ("nocc") if the right pixel nearest to
x - d shows the same layer. Camera effects that differ between the views (photometry.py) come
last, after the ground truth is final.

Styles: "train" (the training and in-style validation style), "out_of_style" (photographs
and procedural families that "train" never uses, and a layout with field kinds, clutter and
camera heights it never has), for validation that predicts transfer to unseen scenes, and
"detail" (held-out photographs on layouts with many small and thin objects and fine relief,
seen by a mostly matched rig of good cameras), on which StereoSGBM scores about as on real pairs.
Options of `generate` add small objects, relief, smaller scenes and one-view occluders.

Pixel centres lie at integer coordinates. Every disparity lies in [0, max_disp).

Example:
  sample = synthetic.generate(seed=0, index=7, height=256, width=512, max_disp=96)
  dataset = synthetic.SyntheticDataset(seed=0, length=10_000, height=256, width=512, max_disp=96)
"""

import dataclasses

import cv2
import numpy as np

from srh_jax.data.synthetic import layouts
from srh_jax.data.synthetic import photometry
from srh_jax.data.synthetic import shapes
from srh_jax.data.synthetic import textures

# Style names; each has its texture sources (textures.STYLES) and layout (layouts.LAYOUTS).
STYLES = tuple(textures.STYLES)
# Pyramid levels blended on the ground plane (up to 2^(levels - 1) texels per pixel).
_GROUND_LEVELS = 4
# Camera effects per style (photometry.PROFILES): the "detail" style's come from a calibrated,
# matched rig of good cameras.
PHOTOMETRY = {"train": "full", "out_of_style": "full", "detail": "moderate"}


def _layer_texture(rng, style, layer):
  """float32 (h, w, 3) texture over the layer's box; the ground's recedes in perspective."""
  x0, x1, y0, y1 = layer.box
  height, width = y1 - y0, x1 - x0
  if layer.horizon is None:
    return textures.random_texture(rng, style, height, width, layer.scale)[0]
  flat = textures.random_texture(rng, style, 384, 384, layer.scale)[0]
  # Texture coordinates (u, v) of canvas pixel (x, y) on a ground plane seen from above it:
  # u = u0 + a * depth_bottom * (x - xc) / (y - horizon), v = v0 + b * depth_bottom^2 / (y -
  # horizon), a homography; a and b are the texels per pixel at the bottom row.
  depth = y1 - layer.horizon
  a, b = np.exp(rng.uniform(np.log(0.4), np.log(1.5), 2)) / layer.scale
  xc, u0, v0 = rng.uniform(x0, x1), rng.uniform(0, 384), rng.uniform(0, 384)
  to_texture = np.array([[a * depth, u0, -a * depth * xc - u0 * layer.horizon],
                         [0.0, v0, b * depth**2 - v0 * layer.horizon], [0.0, 1.0, -layer.horizon]])
  shift = np.array([[1.0, 0, x0], [0, 1.0, y0], [0, 0, 1.0]])
  # Towards the horizon each pixel covers more texels: blend pyramid levels by the row's
  # minification (texels per pixel, the larger of the two axes), as a lens would integrate.
  distance = np.maximum(np.arange(y0, y1) - layer.horizon, 1e-3)
  minification = np.maximum(a * depth / distance, b * depth**2 / distance**2)
  level = np.clip(np.log2(np.maximum(minification, 1.0)), 0, _GROUND_LEVELS - 1)
  texture = np.zeros((height, width, 3), np.float32)
  for k in range(_GROUND_LEVELS):
    weight = np.maximum(1 - np.abs(level - k), 0).astype(np.float32)
    if weight.any():
      scale = np.diag([0.5**k, 0.5**k, 1.0])
      texture += weight[:, None, None] * cv2.warpPerspective(
          flat, scale @ to_texture @ shift, (width, height),
          flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REFLECT_101)
    flat = cv2.pyrDown(flat)
  return texture


def _shade(rng, texture, disparity):
  """Diffuse shading from the slope of the disparity field, so curved surfaces look curved.

  It belongs to the surface, not to a camera: both views sample the shaded texture.

  Args:
    rng: np.random.Generator.
    texture: float32 (h, w, 3).
    disparity: float32 (h, w), the layer's field.

  Returns:
    float32 (h, w, 3).
  """
  if min(disparity.shape) < 2:
    return texture
  light = rng.normal(0, 1, 2)
  light *= rng.uniform(0, 1.5) / max(np.hypot(*light), 1e-6)
  slope_y, slope_x = np.gradient(disparity)
  factor = np.clip(1 + light[0] * slope_x + light[1] * slope_y, 0.3, 1.7).astype(np.float32)
  return texture * factor[..., None]


def right_view_coordinates(disparity, x0, width):
  """Inverts x -> x - D(x, y) along each row of a layer's box.

  Args:
    disparity: float32 (h, w) left-view disparity of the layer over its box, |dD/dx| < 1.
    x0: canvas column of the box's first column.
    width: width of the right view.

  Returns:
    (u0, position, inside): the right-view columns u0 .. u0 + n - 1 that the box can reach;
    position float32 (h, n), the box column (fractional, 0-based) seen at each right-view pixel;
    inside bool (h, n), True where that column lies within the box. None if no right-view
    column is reached.
  """
  height, box_width = disparity.shape
  # float32 resolves 1e-4 px at canvas widths of thousands of columns.
  x_right = np.arange(x0, x0 + box_width, dtype=np.float32)[None, :] - disparity
  u0 = max(int(np.ceil(x_right[:, 0].min())), 0)
  u1 = min(int(np.floor(x_right[:, -1].max())) + 1, width)
  if u0 >= u1:
    return None
  columns = np.arange(u0, u1, dtype=np.float32)
  # j(u) = (number of box columns with x_r <= u) - 1, for all rows at once: each box column
  # counts from right-view column ceil(x_r) on, so a histogram of those starts, accumulated
  # along the row, gives the counts (x_r is increasing, so j is the column just left of u).
  count = u1 - u0
  starts = np.clip(np.ceil(x_right) - u0, 0, count).astype(np.int64)
  starts += (count + 1) * np.arange(height)[:, None]
  histogram = np.bincount(starts.ravel(), minlength=height * (count + 1)).astype(np.int32)
  j = np.cumsum(histogram.reshape(height, count + 1)[:, :count], axis=1, dtype=np.int32) - 1
  inside = (j >= 0) & (columns[None, :] <= x_right[:, -1:])
  if box_width == 1:
    return u0, np.zeros(inside.shape, np.float32), inside & (j == 0)
  j = np.clip(j, 0, box_width - 2)
  flat = j + box_width * np.arange(height, dtype=np.int32)[:, None]
  left_x, right_x = np.take(x_right, flat), np.take(x_right, flat + 1)
  fraction = np.clip((columns[None, :] - left_x) / (right_x - left_x), 0.0, 1.0)
  return u0, j.astype(np.float32) + fraction, inside


def _rows(height, width):
  """float32 (height, width) map of each pixel's row, for cv2.remap."""
  return np.repeat(np.arange(height, dtype=np.float32)[:, None], width, axis=1)


def _composite(view, box, coverage, disparity, colour, layer):
  """z-buffer update of one view's (zbuffer, image, ids) over box (x0, x1, y0, y1).

  Where the layer is nearer than what the view shows, its colour is blended in by its coverage
  (anti-aliased edges; exact where the coverage is 1); it takes the pixel's depth and id where
  the coverage is at least 1/2.
  """
  x0, x1, y0, y1 = box
  zbuffer, image, ids = view
  nearer = disparity > zbuffer[y0:y1, x0:x1]
  # cv2.copyTo writes into the views in place, several times faster than np.copyto(where=).
  cv2.copyTo(np.ascontiguousarray(colour), (nearer & (coverage >= 1)).view(np.uint8),
             image[y0:y1, x0:x1])
  edge = np.nonzero(nearer & (coverage > 0) & (coverage < 1))
  if edge[0].size:
    region = image[y0:y1, x0:x1]
    alpha = coverage[edge][:, None]
    region[edge] = alpha * colour[edge] + (1 - alpha) * region[edge]
  solid = (nearer & (coverage >= 0.5)).view(np.uint8)
  cv2.copyTo(np.ascontiguousarray(disparity, np.float32), solid, zbuffer[y0:y1, x0:x1])
  cv2.copyTo(np.full(solid.shape, layer, np.int16), solid, ids[y0:y1, x0:x1])


def render(rng, layout, texture_style, height, width, max_disp, integer):
  """Draws a scene and renders both views, before any camera effect.

  Args:
    rng: np.random.Generator.
    layout: a layouts.Layout.
    texture_style: a textures.Style.
    height, width: view size.
    max_disp: exclusive bound on disparities.
    integer: integer disparities, fronto-parallel objects (layouts.random_layers).

  Returns:
    dict with, per view ("left", "right"): float32 (H, W, 3) images "left", "right"; float32
    (H, W) disparities "disparity" (left view), "disparity_right"; int16 (H, W) "layer_left",
    "layer_right", the index of the scene layer each pixel shows.
  """
  layers = layouts.random_layers(rng, layout, height, width, max_disp, integer)
  views = [(np.full((height, width), -np.inf, np.float32), np.zeros((height, width, 3), np.float32),
            np.full((height, width), -1, np.int16)) for _ in range(2)]
  for index, layer in enumerate(layers):
    x0, x1, y0, y1 = layer.box
    texture = _layer_texture(rng, texture_style, layer)
    if index > 0 and layer.horizon is None:
      texture = _shade(rng, texture, layer.disparity)
    # Both views sample texture and coverage at fractional columns, the left one at a random
    # offset of the layer (in 1/32 px, cv2.remap's step, so integer scenes stay exact): otherwise
    # only the right view would be smoothed by interpolation and have soft edges, a difference
    # no real pair has. Rows are sampled at whole pixels, so a 1 px wire stays solid somewhere.
    offset = np.float32(rng.integers(32) / 32)
    mask = layer.mask.astype(np.float32)

    def sample(columns, rows):
      """(texture, coverage) of the layer at box columns + offset, rows; each cv2.remap'ed."""
      return tuple(
          cv2.remap(image, columns + offset, rows, cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE) for image in (texture, mask))

    if x0 < width:
      end = min(x1, width) - x0
      columns = np.repeat(np.arange(end, dtype=np.float32)[None, :], y1 - y0, axis=0)
      colour, coverage = sample(columns, _rows(y1 - y0, end))
      _composite(views[0], (x0, x0 + end, y0, y1), coverage, layer.disparity[:, :end], colour,
                 index)
    inverse = right_view_coordinates(layer.disparity, x0, width)
    if inverse is None:
      continue
    u0, position, inside = inverse
    colour, coverage = sample(position, _rows(y1 - y0, position.shape[1]))
    # The point at box column p is seen at u = x0 + p - D, so its disparity is x0 + p - u: exact,
    # where sampling D with cv2.remap would round p to 1/32 px.
    disparity = position + np.float32(x0 - u0) - np.arange(position.shape[1], dtype=np.float32)
    _composite(views[1], (u0, u0 + position.shape[1], y0, y1),
               np.where(inside, coverage, np.float32(0)), disparity, colour, index)
  (disparity, left, layer_left), (disparity_right, right, layer_right) = views
  return {
      "left": left,
      "right": right,
      "disparity": disparity,
      "disparity_right": disparity_right,
      "layer_left": layer_left,
      "layer_right": layer_right,
  }


def generate(seed,
             index,
             height,
             width,
             max_disp,
             *,
             style="train",
             integer_disparity=False,
             photometry_effects=True,
             noise_std=2.0,
             small_objects=None,
             scale_jitter=None,
             relief=None,
             occluders=0.0):
  """Renders one synthetic stereo pair.

  Deterministic for given arguments: the random state is seeded from (seed, index, style) only.

  Args:
    seed: non-negative int, the data set's seed.
    index: non-negative int, the sample's index.
    height, width: image size in pixels (any size).
    max_disp: exclusive upper bound on disparities (e.g. 96).
    style: "train", "out_of_style" (held-out texture sources and layout settings) or "detail"
      (held-out photographs, real-scene structure, moderate camera effects).
    integer_disparity: fronto-parallel objects at integer disparities (the ground at an integer
      disparity per row; no walls, no cuboids), so that with photometry_effects=False the right
      view is an exact copy of the left on non-occluded pixels away from anti-aliased edges.
    photometry_effects: apply the view-dependent camera effects of photometry.py; False gives
      the clean renderings, only rounded to uint8.
    noise_std: typical std of the Gaussian sensor noise (grey levels), per view.
    small_objects, scale_jitter, relief: replace the style's layouts.Layout fields of those names
      (mean count of extra small and thin objects; chance of a scene drawn at a scale in [1/2,
      1); chance per object of fine disparity relief); None keeps the style's own (0 for
      "train" and "out_of_style").
    occluders: chance that 1-3 patches (4-30 px across) cover one of the views only, as dirt or
      a near object in front of one camera: the left view's ground truth stays the disparity of
      the scene behind them, and the left pixels that a patch hides (in the left view, or at
      their match in the right view) have valid and nocc False.

  Returns:
    dict with "left", "right": uint8 (H, W, 3); "disparity": float32 (H, W) left-view disparity in
    [0, max_disp); "valid": bool (H, W), True except where an occluder hides the pixel or its
    match; "nocc": bool (H, W), True where the left pixel is seen in the right view (x - d inside
    the frame, and the right pixel nearest to it shows the same surface, not a nearer one or an
    occluder); "name": str.
  """
  if height <= 0 or width <= 0:
    raise ValueError(f"synthetic.generate: height and width must be positive, got {height}x{width}")
  if max_disp < 4:
    raise ValueError(f"synthetic.generate: max_disp must be at least 4, got {max_disp}")
  if seed < 0 or index < 0:
    raise ValueError(
        f"synthetic.generate: seed and index must be non-negative, got {seed}, {index}")
  if style not in STYLES:
    raise ValueError(f"synthetic.generate: style = {style!r}; expected one of {STYLES}")
  if not 0 <= occluders <= 1:
    raise ValueError(f"synthetic.generate: occluders is a probability, got {occluders}")
  rng = np.random.default_rng([seed, index, STYLES.index(style)])
  layout = layouts.LAYOUTS[style]
  changes = {"small_objects": small_objects, "scale_jitter": scale_jitter, "relief": relief}
  changes = {key: value for key, value in changes.items() if value is not None}
  if changes:
    layout = dataclasses.replace(layout, **changes)
  scene = render(rng, layout, textures.STYLES[style], height, width, max_disp, integer_disparity)
  disparity, left_ids, right_ids = scene["disparity"], scene["layer_left"], scene["layer_right"]
  # A left pixel is seen in the right view if the right pixel nearest to x - d shows its surface
  # (nearest rather than both neighbours, so that 1-2 px poles and wires are not all occluded).
  x_right = np.arange(width, dtype=np.float32)[None, :] - disparity
  nearest = np.clip(np.rint(x_right).astype(np.int64), 0, width - 1)
  rows = np.arange(height)[:, None]
  nocc = (x_right >= 0) & (right_ids[rows, nearest] == left_ids)
  valid = np.ones((height, width), bool)
  # Drawn only when enabled, so that pairs without occluders are unchanged.
  if occluders > 0 and rng.random() < occluders:
    hidden_left, hidden_right = _occlude(rng, scene["left"], scene["right"],
                                         textures.STYLES[style])
    valid &= ~hidden_left & ~(hidden_right[rows, nearest] & (x_right >= 0))
    nocc &= valid
  if photometry_effects:
    left, right = photometry.degrade(rng, scene["left"], scene["right"], noise_std,
                                     photometry.PROFILES[PHOTOMETRY[style]])
  else:
    left, right = photometry.to_uint8(scene["left"]), photometry.to_uint8(scene["right"])
  return {
      "left": left,
      "right": right,
      "disparity": disparity,
      "valid": valid,
      "nocc": nocc,
      "name": f"synthetic_{style}_{seed}_{index:07d}",
  }


def _occlude(rng, left, right, texture_style):
  """Paints 1-3 textured patches into one view each (in place), in front of everything.

  Returns:
    (hidden_left, hidden_right): bool (H, W) per view, True where a patch covers the pixel.
  """
  height, width = left.shape[:2]
  hidden = [np.zeros((height, width), bool), np.zeros((height, width), bool)]
  for _ in range(rng.integers(1, 4)):
    view = int(rng.random() < 0.5)
    kind = ("polygon", "ellipse", "box")[rng.integers(3)]
    mask, corner = shapes.draw(kind, rng, np.exp(rng.uniform(np.log(2.0), np.log(15.0))), height,
                               width)
    x0 = int(rng.integers(0, width)) + int(corner[0])
    y0 = int(rng.integers(0, height)) + int(corner[1])
    placed = layouts.placed(mask, (x0, y0), width, height)
    if placed is None:
      continue
    (bx0, bx1, by0, by1), mask = placed
    texture = textures.random_texture(rng, texture_style, by1 - by0, bx1 - bx0)[0]
    image = (left, right)[view][by0:by1, bx0:bx1]
    image[mask] = texture[mask]
    hidden[view][by0:by1, bx0:bx1] |= mask
  return hidden[0], hidden[1]


class SyntheticDataset:
  """A random-access sequence of `generate` samples: item i is generate(seed, i, ...).

  Args:
    seed: the data set's seed; different splits should use different seeds.
    length: number of samples (any length; nothing is stored).
    height, width, max_disp: passed to `generate`.
    **options: keyword options of `generate` (style, integer_disparity, photometry_effects,
      noise_std).
  """

  def __init__(self, seed, length, height, width, max_disp, **options):
    if length <= 0:
      raise ValueError(f"SyntheticDataset: length must be positive, got {length}")
    self.seed, self.length = int(seed), int(length)
    self.height, self.width, self.max_disp = int(height), int(width), max_disp
    self.options = options

  def __len__(self):
    return self.length

  def __getitem__(self, index):
    index = int(index)
    if not -self.length <= index < self.length:
      raise IndexError(f"SyntheticDataset index {index} out of range for length {self.length}")
    return generate(self.seed, index % self.length, self.height, self.width, self.max_disp,
                    **self.options)

  def __repr__(self):
    return (f"SyntheticDataset(seed={self.seed}, length={self.length}, height={self.height}, "
            f"width={self.width}, max_disp={self.max_disp}, options={self.options})")
