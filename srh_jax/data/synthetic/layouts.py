"""Scene layouts for synthetic.py: where the surfaces are and what disparity each one has.

A scene is a list of layers on a canvas of the left view's rows and `width + max_disp` columns
(the columns right of the frame are seen by the right camera). Each layer is a box of the canvas,
a coverage mask over the box and a left-view disparity field D(x, y) over the whole box, with
|dD/dx| <= MAX_DX so that the map x -> x - D(x, y) is strictly increasing along every row and the
layer can be rendered into the right view by inverting it (synthetic.py). The layers are:
  a far background (smallish, possibly slanted disparities) that covers the canvas;
  sometimes a side wall, receding from a frame edge to the background;
  sometimes a ground plane, its disparity rising linearly from a horizon row to the bottom;
  objects (shapes.py): polygons, ellipses, boxes, poles, wires, fences, rings, frames and shapes
    with cut-outs, each a plane or a curved field (dome, cylinder, saddle, wave), floating at a
    random depth or standing on the ground plane.
`Layout` holds the knobs; LAYOUTS["out_of_style"] uses field kinds, clutter and camera heights
that LAYOUTS["train"] never does; LAYOUTS["detail"] has the structure of real scenes (many small
and thin objects, fine relief on surfaces). Options (Layout.small_objects, relief, scale_jitter)
add small objects, relief and smaller scenes to any layout.

Example:
  layers = layouts.random_layers(rng, layouts.LAYOUTS["train"], 256, 512, 96, integer=False)
"""

import dataclasses

import cv2
import numpy as np

from srh_jax.data.synthetic import shapes

# Bound on |dD/dx| of every field: keeps x - D(x, y) strictly increasing (slope >= 0.5).
MAX_DX = 0.5
# Disparities stay this far inside [0, max_disp): bilinear rendering may blend neighbours.
MARGIN = 0.5
# Bound on |dD/dx| of the fine relief (Layout.relief), a small part of MAX_DX.
RELIEF_DX = 0.2


@dataclasses.dataclass(frozen=True)
class Layout:
  """The random choices of a scene layout.

  Attributes:
    fields: (kind, weight) pairs; kinds: "plane", "dome", "cylinder", "saddle", "wave".
    shapes: (kind, weight) pairs; kinds: shapes.KINDS and "cuboid" (a box with its side and
      top faces; a flat box in integer scenes).
    objects: (low, high) number of objects, high exclusive.
    ground_probability: chance of a ground plane.
    horizon: (low, high) horizon row as a fraction of the height.
    standing_probability: chance that an object stands on the ground (when there is one).
    background_max: the background's disparity stays below this fraction of max_disp.
    wall_probability: chance of a side wall, receding from a frame edge to the background.
    small_objects: mean number of extra small and thin objects (radius 1-12 px; twigs, short
      wires, pebbles, holes), drawn uniformly from 0 .. 2 * small_objects per scene.
    relief: chance per object of fine relief, a smooth random disparity bump field (std
      0.2-1.5 px, bumps 4-24 px across) added to its surface.
    scale_jitter: chance that a scene is drawn smaller, at a scale log-uniform in [1/2, 1): its
      objects' sizes, lengths and widths and its textures shrink (disparities do not), as the
      same layout seen from twice as far with a longer baseline.
  """
  fields: tuple
  shapes: tuple
  objects: tuple
  ground_probability: float
  horizon: tuple
  standing_probability: float
  background_max: float
  wall_probability: float
  small_objects: int = 0
  relief: float = 0.0
  scale_jitter: float = 0.0


LAYOUTS = {
    "train":
        Layout(fields=(("plane", 3.0), ("dome", 1.0), ("cylinder", 1.0)),
               shapes=(("polygon", 3.0), ("ellipse", 2.0), ("box", 1.0), ("cuboid", 2.0),
                       ("pole", 1.0), ("wire", 0.7), ("fence", 0.6), ("ring", 0.6),
                       ("frame", 0.5), ("cutout", 0.7)),
               objects=(6, 18),
               ground_probability=0.6,
               horizon=(0.25, 0.65),
               standing_probability=0.5,
               background_max=0.35,
               wall_probability=0.3),
    "out_of_style":
        Layout(fields=(("plane", 1.0), ("saddle", 1.0), ("wave", 1.0)),
               shapes=(("polygon", 1.0), ("box", 1.0), ("pole", 1.5), ("wire", 1.5),
                       ("fence", 1.0), ("frame", 1.0), ("cutout", 1.0)),
               objects=(12, 25),
               ground_probability=0.8,
               horizon=(0.05, 0.25),
               standing_probability=0.7,
               background_max=0.2,
               wall_probability=0.15),
    # Real-scene structure: a few large objects among many small and thin parts, fine relief,
    # low cameras.
    "detail":
        Layout(fields=(("plane", 2.0), ("dome", 1.0), ("saddle", 0.5), ("wave", 0.5)),
               shapes=(("polygon", 2.0), ("ellipse", 1.0), ("box", 1.0), ("cuboid", 2.0),
                       ("pole", 1.5), ("wire", 1.0), ("fence", 0.7), ("ring", 0.7),
                       ("frame", 0.7), ("cutout", 1.0)),
               objects=(6, 14),
               ground_probability=0.7,
               horizon=(0.1, 0.45),
               standing_probability=0.6,
               background_max=0.3,
               wall_probability=0.3,
               small_objects=30,
               relief=0.6),
}
# Shape kinds of the small objects (Layout.small_objects).
SMALL_SHAPES = (("polygon", 2.0), ("ellipse", 1.5), ("box", 1.0), ("pole", 1.5), ("wire", 1.0),
                ("ring", 0.5), ("cutout", 0.5))


@dataclasses.dataclass
class Layer:
  """One surface of the scene.

  Attributes:
    box: (x0, x1, y0, y1) canvas box, ends exclusive.
    mask: bool (y1 - y0, x1 - x0), where the surface is.
    disparity: float32 (y1 - y0, x1 - x0), its left-view disparity over the whole box.
    horizon: for the ground plane, its horizon row (its texture is mapped in perspective);
      None for other layers.
    scale: the scene's scale (Layout.scale_jitter), for its texture's scale.
  """
  box: tuple
  mask: np.ndarray
  disparity: np.ndarray
  horizon: float | None = None
  scale: float = 1.0


def _choose(rng, pairs):
  names, weights = zip(*pairs)
  return names[rng.choice(len(names), p=np.asarray(weights) / np.sum(weights))]


def _variation(kind, rng, xs, ys, centre, size):
  """Zero-mean-ish disparity variation of a field kind over the grid (float64)."""
  dx, dy = xs - centre[0], ys - centre[1]
  if kind == "plane":
    slope = rng.uniform(-0.3, 0.3, 2) if rng.random() < 0.8 else np.zeros(2)
    return slope[0] * dx + slope[1] * dy
  angle = rng.uniform(0, np.pi)
  along = np.cos(angle) * dx + np.sin(angle) * dy
  across = -np.sin(angle) * dx + np.cos(angle) * dy
  amplitude = rng.uniform(0.1, 0.6) * size * rng.choice([-1.0, 1.0])
  if kind == "dome":
    return amplitude * (1 - (dx**2 + dy**2) / size**2)
  if kind == "cylinder":
    return amplitude * (1 - across**2 / size**2)
  if kind == "saddle":
    return amplitude * (along**2 - across**2) / size**2
  if kind == "wave":
    return amplitude * 0.3 * np.sin(2 * np.pi * along / (size * rng.uniform(0.5, 2.0)))
  raise ValueError(f"layouts: unknown field kind {kind!r}")


def fit_field(variation, mask, target, low, high):
  """Scales a variation to |d/dx| <= MAX_DX and to fit [low, high] on the mask, then offsets it.

  Args:
    variation: (h, w) float64 disparity variation over the layer's box.
    mask: bool (h, w), not empty; the variation is scaled to fit the range where it is True.
    target: wanted disparity at variation 0; moved as little as needed to fit the range.
    low, high: the range.

  Returns:
    float32 (h, w) field = offset + scale * variation, clipped to [low, high].
  """
  if variation.shape[1] > 1:
    steepest = np.abs(np.diff(variation, axis=1)).max()
    if steepest > MAX_DX:
      variation = variation * (MAX_DX / steepest)
  values = variation[mask]
  span = values.max() - values.min()
  if span > 0.9 * (high - low):
    variation = variation * (0.9 * (high - low) / span)
    values = values * (0.9 * (high - low) / span)
  offset = np.clip(target, low - values.min(), high - values.max())
  # Clipping (1-Lipschitz, so the slope bound holds) keeps the box outside the mask in range too.
  return np.clip(offset + variation, low, high).astype(np.float32)


def _ground(rng, layout, height, canvas_width, max_disp, integer):
  """The ground plane: disparity d_h at the horizon row rising linearly to the bottom."""
  horizon = rng.uniform(*layout.horizon) * height
  top = int(np.ceil(horizon))
  if top >= height - 1:
    return None
  low, high = MARGIN, max_disp - MARGIN
  at_horizon = rng.uniform(low, layout.background_max * max_disp)
  at_bottom = rng.uniform(0.4, 0.98) * max_disp
  ys = np.arange(top, height, dtype=np.float64)[:, None]
  xs = np.arange(canvas_width, dtype=np.float64)[None, :]
  field = at_horizon + (at_bottom - at_horizon) * (ys - horizon) / (height - horizon)
  if integer:
    field = np.round(field) + 0 * xs
  else:
    # A little roll of the camera.
    field = field + rng.normal(0, 0.01) * (xs - canvas_width / 2)
  field = np.clip(field, low, high).astype(np.float32)
  return Layer((0, canvas_width, top, height), np.ones(field.shape, bool), field, horizon=horizon)


def _wall(rng, background, height, width, canvas_width, max_disp):
  """A side wall: a plane from the background at column x_w, nearer towards the frame edge."""
  left = rng.random() < 0.5
  x_w = rng.uniform(0.1, 0.4) * width if left else rng.uniform(0.6, 0.9) * width
  x0, x1 = (0, int(np.ceil(x_w))) if left else (int(np.floor(x_w)), canvas_width)
  xs = np.arange(x0, x1, dtype=np.float64)[None, :]
  # Where it meets the background, a little in front of it, so the corner shows.
  meets = float(background[:, int(np.clip(x_w, 0, canvas_width - 1))].max()) + 0.5
  variation = rng.uniform(0.1, MAX_DX) * np.abs(xs - x_w) + np.zeros((height, 1))
  mask = np.ones(variation.shape, bool)
  return Layer((x0, x1, 0, height), mask, fit_field(variation, mask, meets, MARGIN,
                                                    max_disp - MARGIN))


def placed(mask, origin, canvas_width, height):
  """(box, bool mask) of a mask with its pixel (0, 0) at canvas point origin, clipped to the
  canvas; None if nothing of it is left."""
  x0, y0 = int(np.floor(origin[0])), int(np.floor(origin[1]))
  x1, y1 = x0 + mask.shape[1], y0 + mask.shape[0]
  cx0, cx1, cy0, cy1 = max(x0, 0), min(x1, canvas_width), max(y0, 0), min(y1, height)
  if cx0 >= cx1 or cy0 >= cy1:
    return None
  mask = mask[cy0 - y0:cy1 - y0, cx0 - x0:cx1 - x0].astype(bool)
  return ((cx0, cx1, cy0, cy1), mask) if mask.any() else None


def _grid(box):
  x0, x1, y0, y1 = box
  return (np.arange(x0, x1, dtype=np.float64)[None, :], np.arange(y0, y1,
                                                                   dtype=np.float64)[:, None])


def _cuboid(rng, front, size, anchor, standing, canvas_width, height, low, high):
  """A box seen obliquely: its front face at disparity `front`, and its side and top faces
  receding from the shared edges (the three fields agree along them)."""
  w, h = size * rng.uniform(0.6, 1.6, 2)
  dx = rng.uniform(0.15, 0.6) * w * rng.choice([-1.0, 1.0])  # > 0: the right side is seen
  dy = rng.uniform(0.1, 0.5) * h  # the top is seen from above
  front = float(np.clip(front, low, high))
  drop = min(rng.uniform(0.05, MAX_DX) * abs(dx), front - low)  # disparity lost to the back
  xa, ya = anchor[0] - w / 2, anchor[1] - (h if standing else h / 2)
  edge = xa + w if dx > 0 else xa
  faces = [
      (np.array([[xa, ya], [xa + w, ya], [xa + w, ya + h], [xa, ya + h]]),
       lambda xs, ys: front + 0 * xs + 0 * ys),
      (np.array([[edge, ya], [edge + dx, ya - dy], [edge + dx, ya + h - dy], [edge, ya + h]]),
       lambda xs, ys: front - drop * np.abs(xs - edge) / abs(dx) + 0 * ys),
      (np.array([[xa, ya], [xa + w, ya], [xa + w + dx, ya - dy], [xa + dx, ya - dy]]),
       lambda xs, ys: front + drop * (ys - ya) / dy + 0 * xs),
  ]
  layers = []
  for outline, field in faces:
    fitted = placed(*shapes.fill(outline, 1), canvas_width, height)
    if fitted is not None:
      box, mask = fitted
      disparity = np.clip(field(*_grid(box)), low, high).astype(np.float32)
      layers.append(Layer(box, mask, disparity))
  return layers


def relief(rng, shape):
  """A smooth random bump field: float64 (h, w), std 0.2-1.5 px, bumps 4-24 px across, its
  slope |d/dx| at most RELIEF_DX."""
  height, width = shape
  across = np.exp(rng.uniform(np.log(4.0), np.log(24.0)))
  amplitude = np.exp(rng.uniform(np.log(0.2), np.log(1.5)))
  grid = rng.standard_normal((int(height / across) + 4, int(width / across) + 4))
  # Bicubic interpolation of a coarse normal grid: bumps about `across` px apart.
  field = cv2.resize(grid, (int(np.ceil(grid.shape[1] * across)),
                            int(np.ceil(grid.shape[0] * across))),
                     interpolation=cv2.INTER_CUBIC)[:height, :width] * amplitude
  if width > 1:
    steepest = np.abs(np.diff(field, axis=1)).max()
    if steepest > RELIEF_DX:
      field *= RELIEF_DX / steepest
  return field


def _object(rng, layout, ground, height, width, canvas_width, max_disp, integer, scale=1.0,
            small=False):
  """The layers of one object (none if it falls outside the canvas); a small one if `small`."""
  low, high = MARGIN, max_disp - MARGIN
  kind = _choose(rng, SMALL_SHAPES if small else layout.shapes)
  standing = ground is not None and rng.random() < layout.standing_probability
  if standing:
    # On the ground: its lowest row touches the ground at row y_b, just in front of it.
    y_b = rng.uniform(ground.horizon + 2, 1.1 * height)
    row = int(np.clip(np.floor(y_b) - ground.box[2], 0, ground.disparity.shape[0] - 1))
    target = float(ground.disparity[row].mean()) + 1.0
  else:
    target = rng.uniform(0.03, 0.97) * max_disp
  # Nearer objects look larger, as in a real scene.
  if small:
    size = np.exp(rng.uniform(np.log(1.5), np.log(8.0))) * (0.5 + target / max_disp) * scale
    # Their poles and wires are twigs: 3-35 % of a full one's length, 1-2 px wide.
    scale = scale * rng.uniform(0.1, 0.35)
  else:
    size = (np.exp(rng.uniform(np.log(0.03), np.log(0.3))) * np.sqrt(height * width) *
            (0.5 + target / max_disp)) * scale
  x_anchor = rng.uniform(-0.1 * width, width + 0.5 * target)
  centre = (x_anchor, y_b if standing else rng.uniform(-0.1 * height, 1.1 * height))
  if kind == "cuboid":
    if not integer:  # its slanted faces would fold when rounded to integers
      layers = _cuboid(rng, target, size, centre, standing, canvas_width, height, low, high)
      return [dataclasses.replace(layer, scale=scale) for layer in layers]
    kind = "box"
  mask, corner = shapes.draw(kind, rng, size, height, width, scale)
  origin = np.array(centre) + corner
  if standing:
    origin[1] -= corner[1] + mask.shape[0]
  fitted = placed(mask, origin, canvas_width, height)
  if fitted is None:
    return []
  box, mask = fitted
  if integer:
    field = np.full(mask.shape, float(np.clip(np.round(target), np.ceil(low), np.floor(high))),
                    np.float32)
  else:
    xs, ys = _grid(box)
    variation = np.broadcast_to(
        _variation(_choose(rng, layout.fields), rng, xs, ys, centre, size), mask.shape)
    if standing:
      # Upright in the world: constant along image columns, as its bottom row.
      variation = np.broadcast_to(variation[-1:], mask.shape)
    if layout.relief > 0 and rng.random() < layout.relief:
      variation = variation + relief(rng, mask.shape)
    field = fit_field(variation, mask, target, low, high)
  return [Layer(box, mask, field, scale=scale)]


def random_layers(rng, layout, height, width, max_disp, integer):
  """Draws the layers of one scene, background first.

  Args:
    rng: np.random.Generator.
    layout: a Layout.
    height, width: the left view's size; the canvas is width + ceil(max_disp) wide.
    max_disp: exclusive bound on every disparity.
    integer: fronto-parallel objects at integer disparities, ground at an integer disparity per
      row, no walls or cuboids: every right-view pixel then shows a canvas point exactly, and
      the right view is an exact copy of the left on non-occluded pixels away from edges.

  Returns:
    list of Layer: the background (covering the whole canvas), a wall, the ground, then the
    objects from far to near.
  """
  canvas_width = width + int(np.ceil(max_disp))
  scale = 1.0
  # Draws only when enabled, so that scenes without the option are unchanged.
  if layout.scale_jitter > 0 and rng.random() < layout.scale_jitter:
    scale = float(np.exp(rng.uniform(np.log(0.5), 0.0)))
  low, high = MARGIN, layout.background_max * max_disp
  full = np.ones((height, canvas_width), bool)
  if integer:
    background = np.full(full.shape, float(rng.integers(0, int(high) + 1)), np.float32)
  else:
    xs = np.arange(canvas_width, dtype=np.float64)[None, :]
    ys = np.arange(height, dtype=np.float64)[:, None]
    slope = rng.uniform(-1, 1, 2) * (high - low) / np.array([canvas_width, height])
    # Mostly far, sometimes a nearer wall; slanted up to the whole range across the canvas.
    background = fit_field(slope[0] * xs + slope[1] * ys + 0 * full, full,
                           low + (high - low) * rng.random()**1.5, low, high)
  layers = [Layer((0, canvas_width, 0, height), full, background, scale=scale)]
  # A wall's slope in x would fold when rounded to integers: integer scenes have none.
  if not integer and rng.random() < layout.wall_probability:
    layers.append(dataclasses.replace(_wall(rng, background, height, width, canvas_width,
                                            max_disp), scale=scale))
  ground = None
  if rng.random() < layout.ground_probability:
    ground = _ground(rng, layout, height, canvas_width, max_disp, integer)
    if ground is not None:
      ground = dataclasses.replace(ground, scale=scale)
      layers.append(ground)
  objects = []
  for _ in range(rng.integers(*layout.objects)):
    objects += _object(rng, layout, ground, height, width, canvas_width, max_disp, integer,
                       scale)
  if layout.small_objects > 0:
    for _ in range(rng.integers(0, 2 * layout.small_objects + 1)):
      objects += _object(rng, layout, ground, height, width, canvas_width, max_disp, integer,
                         scale, small=True)
  # Far to near (painter's order), so that anti-aliased edges blend over what lies behind them.
  objects.sort(key=lambda layer: float(layer.disparity[layer.mask].mean()))
  return layers + objects
