"""Procedural synthetic stereo pairs with exact ground truth, so training runs without a dataset.

The recipe of DATA.md: a background plane and 6-15 polygons (ellipses, stars, blobs), each a
slanted plane in left-view disparity D(x, y) = p0 + px * x + py * y, textured with 1/f colour noise
at a random scale, rotation and colour. Both views are rendered: for a plane the map
x_r = x - D(x, y) is affine, so each polygon's vertices are mapped exactly into the right view
and its texture is sampled there through the inverse map. Visibility in each view is a z-buffer
on disparity (larger = nearer; a 3D point has the same disparity in both views), and the
occlusion mask follows from comparing which surface each view sees. Sensor noise is added only
after the ground truth is final.

Pixel centres lie at integer coordinates. Every disparity lies in [0, max_disp).

Example:
  sample = synthetic.generate(seed=0, index=7, height=256, width=512, max_disp=192)
  dataset = synthetic.SyntheticDataset(seed=0, length=10_000, height=256, width=512, max_disp=192)
"""

import functools

import cv2
import numpy as np

# Textures are drawn from a fixed bank of periodic 1/f noise images and varied per object by
# scale, rotation, colour and contrast; building the bank once keeps a pair at ~25 ms.
_BANK_SIZE = 24
_BANK_SEED = 20210525
_TEXTURE_SIZE = 256
# Sensor noise is read from a fixed bank of Gaussian samples at a random offset: drawing fresh
# normals would cost more than rendering the pair.
_NOISE_BANK_LENGTH = 1 << 22
# Disparity margin kept to the ends of [0, max_disp): rasterised pixels can lie slightly outside
# the exact polygon, where the plane may extend by up to |px| + |py| <= 0.5 px.
_MARGIN = 1.0
# Subpixel bits for cv2.fillPoly.
_SHIFT = 4


@functools.lru_cache(maxsize=1)
def _texture_bank():
  """(N, S, S, 3) float32 periodic 1/f^alpha noise, zero mean, unit std per channel."""
  rng = np.random.default_rng(_BANK_SEED)
  fy = np.fft.fftfreq(_TEXTURE_SIZE)[:, None]
  fx = np.fft.rfftfreq(_TEXTURE_SIZE)[None, :]
  radius = np.hypot(fx, fy)
  radius[0, 0] = 1.0
  bank = []
  for alpha in np.linspace(0.8, 2.2, _BANK_SIZE):
    amplitude = radius**-alpha
    amplitude[0, 0] = 0.0
    shape = (3,) + amplitude.shape
    spectrum = (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)) * amplitude
    noise = np.fft.irfft2(spectrum, s=(_TEXTURE_SIZE, _TEXTURE_SIZE))
    noise /= noise.std(axis=(1, 2), keepdims=True)
    bank.append(np.moveaxis(noise, 0, -1))
  return np.stack(bank).astype(np.float32)


@functools.lru_cache(maxsize=1)
def _noise_bank():
  """(_NOISE_BANK_LENGTH,) float32 standard normal samples."""
  return np.random.default_rng(_BANK_SEED + 1).standard_normal(_NOISE_BANK_LENGTH, dtype=np.float32)


def _sensor_noise(rng, shape):
  """Standard normal noise of the given shape, float32."""
  size = int(np.prod(shape))
  if size > _NOISE_BANK_LENGTH // 2:
    return rng.standard_normal(shape, dtype=np.float32)
  start = rng.integers(_NOISE_BANK_LENGTH - size)
  return _noise_bank()[start:start + size].reshape(shape)


def _random_texture(rng, noise_coordinates, size):
  """Renders a random colouring of a bank texture.

  Args:
    rng: np.random.Generator.
    noise_coordinates: (2, 3) affine map from output pixels to bank texture coordinates.
    size: (width, height) of the output.

  Returns:
    float32 (height, width, 3), values in about [0, 255].
  """
  noise = cv2.warpAffine(_texture_bank()[rng.integers(_BANK_SIZE)],
                         noise_coordinates,
                         size,
                         flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                         borderMode=cv2.BORDER_WRAP)
  if rng.random() < 0.3:
    # Two-colour patches with sharp edges, a little shading inside each.
    colours = rng.uniform(0, 255, (2, 3)).astype(np.float32)
    shading = np.concatenate([rng.uniform(3, 15) * np.eye(3), colours[0][:, None]], axis=1)
    patch = noise[..., :1] > rng.uniform(-0.5, 0.5)
    return cv2.transform(noise, shading) + patch * (colours[1] - colours[0])
  # Luminance-dominated mixing so that colours are correlated as in natural images.
  mix = rng.uniform(0.3, 1.0) * np.ones((3, 3)) / np.sqrt(3) + rng.normal(0, 0.25, (3, 3))
  colouring = np.concatenate([rng.uniform(15, 60) * mix.T, rng.uniform(50, 205, (3, 1))], axis=1)
  return cv2.transform(noise, colouring)


def _random_polygon(rng, height, width, max_disp):
  """Vertices (K, 2) of an ellipse, star or blob in left-view coordinates (x, y)."""
  radius = np.exp(rng.uniform(np.log(0.04), np.log(0.35))) * np.sqrt(height * width)
  # Objects right of the left frame can still be seen in the right view.
  centre = np.array(
      [rng.uniform(-0.1 * width, width + 0.5 * max_disp),
       rng.uniform(-0.1 * height, 1.1 * height)])
  kind = rng.integers(3)
  if kind == 0:
    angles = np.linspace(0, 2 * np.pi, 32, endpoint=False)
    radii = radius * np.array([1.0, rng.uniform(0.3, 1.0)])
    points = np.stack([radii[0] * np.cos(angles), radii[1] * np.sin(angles)], axis=-1)
  elif kind == 1:
    spikes = rng.integers(4, 10)
    angles = np.linspace(0, 2 * np.pi, 2 * spikes, endpoint=False)
    radii = np.where(np.arange(2 * spikes) % 2 == 0, radius, radius * rng.uniform(0.35, 0.7))
    points = np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=-1)
  else:
    count = rng.integers(5, 13)
    angles = np.sort(rng.uniform(0, 2 * np.pi, count))
    radii = radius * rng.uniform(0.5, 1.0, count)
    points = np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=-1)
  theta = rng.uniform(0, 2 * np.pi)
  rotation = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
  return points @ rotation.T + centre


def _random_plane(rng, support, max_disp, integer_disparity, max_slope, near_bias):
  """A disparity plane (p0, px, py) that stays in [_MARGIN, max_disp - _MARGIN) over `support`.

  Args:
    rng: np.random.Generator.
    support: (K, 2) vertices (x, y) of the convex hull of the region the plane must cover; an
      affine function takes its extremes on them.
    max_disp: exclusive upper bound D.
    integer_disparity: fronto-parallel planes at integer disparities.
    max_slope: bound on |px| and |py| (at most 0.25, so that 1 - px > 0 and no plane folds).
    near_bias: exponent on the uniform draw of the offset; > 1 favours far (small disparity).

  Returns:
    (p0, px, py) floats with D(x, y) = p0 + px * x + py * y.
  """
  low, high = _MARGIN, max_disp - _MARGIN
  if integer_disparity:
    return float(rng.integers(int(np.ceil(low)), int(np.floor(high)))), 0.0, 0.0
  slope = rng.uniform(-max_slope, max_slope, 2) if rng.random() < 0.8 else np.zeros(2)
  relative = support @ slope
  span = relative.max() - relative.min()
  if span > 0.8 * (high - low):
    slope *= 0.8 * (high - low) / span
    relative = support @ slope
  offset_low, offset_high = low - relative.min(), high - relative.max()
  p0 = offset_low + (offset_high - offset_low) * rng.random()**near_bias
  return float(p0), float(slope[0]), float(slope[1])


def _bbox(points, width, height, pad):
  """Integer box [x0, x1) x [y0, y1) around points, padded and clipped; None if empty."""
  x0 = max(int(np.floor(points[:, 0].min())) - pad, 0)
  x1 = min(int(np.ceil(points[:, 0].max())) + pad + 1, width)
  y0 = max(int(np.floor(points[:, 1].min())) - pad, 0)
  y1 = min(int(np.ceil(points[:, 1].max())) + pad + 1, height)
  if x0 >= x1 or y0 >= y1:
    return None
  return x0, x1, y0, y1


def _rasterise(points, box):
  """bool mask over box of the pixels whose centres cv2.fillPoly puts inside the polygon."""
  x0, x1, y0, y1 = box
  mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
  vertices = np.round((points - [x0, y0]) * (1 << _SHIFT)).astype(np.int32)
  cv2.fillPoly(mask, [vertices], 1, lineType=cv2.LINE_8, shift=_SHIFT)
  return mask.view(bool)


def _composite(view, box, mask, disparity, colour, layer):
  """z-buffer update of one view's (zbuffer, image, ids) over box."""
  x0, x1, y0, y1 = box
  zbuffer, image, ids = view
  nearer = mask & (disparity > zbuffer[y0:y1, x0:x1])
  np.copyto(zbuffer[y0:y1, x0:x1], disparity, where=nearer)
  np.copyto(image[y0:y1, x0:x1], colour, where=nearer[..., None])
  np.copyto(ids[y0:y1, x0:x1], layer, where=nearer)


def generate(seed, index, height, width, max_disp, *, integer_disparity=False, noise_std=2.0):
  """Renders one synthetic stereo pair.

  Deterministic for given arguments: the random state is seeded from (seed, index) only.

  Args:
    seed: non-negative int, the data set's seed.
    index: non-negative int, the sample's index.
    height, width: image size in pixels (any size).
    max_disp: exclusive upper bound on disparities (e.g. 192).
    integer_disparity: fronto-parallel objects at integer disparities, so that the right view is
      an exact copy of the left on non-occluded pixels (with noise_std=0).
    noise_std: std of Gaussian sensor noise added independently to each view (grey levels).

  Returns:
    dict with "left", "right": uint8 (H, W, 3); "disparity": float32 (H, W) left-view disparity in
    [0, max_disp); "valid": bool (H, W), all True; "nocc": bool (H, W), True where the left
    pixel is seen in the right view (inside the frame and not covered by a nearer surface);
    "name": str.
  """
  if height <= 0 or width <= 0:
    raise ValueError(f"synthetic.generate: height and width must be positive, got {height}x{width}")
  if max_disp < 2 + 2 * _MARGIN:
    raise ValueError(
        f"synthetic.generate: max_disp must be at least {2 + 2 * _MARGIN}, got {max_disp}")
  if seed < 0 or index < 0:
    raise ValueError(
        f"synthetic.generate: seed and index must be non-negative, got {seed}, {index}")
  rng = np.random.default_rng([seed, index])
  # The background must cover every right-view pixel, whose left-view coordinate is x_r + D.
  canvas_width = width + int(np.ceil(max_disp))
  # Per view: z-buffer (disparity of the nearest surface), colour, and which layer it is.
  views = [(np.full((height, width), -np.inf, np.float32), np.zeros((height, width, 3), np.float32),
            np.full((height, width), -1, np.int16)) for _ in range(2)]
  frame = np.array([[0, 0], [canvas_width, 0], [canvas_width, height], [0, height]], np.float64)
  polygons = [_random_polygon(rng, height, width, max_disp) for _ in range(rng.integers(6, 16))]
  shapes = [frame] + polygons
  for layer, vertices in enumerate(shapes):
    # The background is far and gently slanted so that objects in front of it are seen.
    p0, px, py = _random_plane(rng,
                               vertices,
                               max_disp,
                               integer_disparity,
                               max_slope=0.1 if layer == 0 else 0.25,
                               near_bias=3.0 if layer == 0 else 1.0)
    # The object's texture in left-view coordinates over its bounding box (the canvas extends
    # past the left frame to where right-view pixels look). Texture coordinates of left-view
    # point (x, y): scale * rotation @ (x, y) + a random shift.
    canvas_box = _bbox(vertices, canvas_width, height, pad=2)
    if canvas_box is None:
      continue
    cx0, cx1, cy0, cy1 = canvas_box
    scale, angle = np.exp(rng.uniform(np.log(0.2), np.log(1.0))), rng.uniform(0, 2 * np.pi)
    cos, sin = scale * np.cos(angle), scale * np.sin(angle)
    to_texture = np.array([[cos, -sin, rng.uniform(0, _TEXTURE_SIZE)],
                           [sin, cos, rng.uniform(0, _TEXTURE_SIZE)]])
    shift = np.array([[1, 0, cx0], [0, 1, cy0], [0, 0, 1]], np.float64)
    canvas = _random_texture(rng, to_texture @ shift, (cx1 - cx0, cy1 - cy0))

    left_box = _bbox(vertices, width, height, pad=0)
    if left_box is not None:
      x0, x1, y0, y1 = left_box
      xs = np.arange(x0, x1, dtype=np.float32)[None, :]
      ys = np.arange(y0, y1, dtype=np.float32)[:, None]
      disparity = np.float32(p0) + np.float32(px) * xs + np.float32(py) * ys
      colour = canvas[y0 - cy0:y1 - cy0, x0 - cx0:x1 - cx0]
      _composite(views[0], left_box, _rasterise(vertices, left_box), disparity, colour, layer)

    # Right view: x_r = x - D(x, y) = (1 - px) x - py y - p0, inverted as
    # x = (x_r + py y + p0) / (1 - px), the same plane seen from the other camera.
    right_vertices = np.stack(
        [vertices[:, 0] - (p0 + px * vertices[:, 0] + py * vertices[:, 1]), vertices[:, 1]], -1)
    right_box = _bbox(right_vertices, width, height, pad=0)
    if right_box is None:
      continue
    x0, x1, y0, y1 = right_box
    a1, a2, a3 = 1 / (1 - px), py / (1 - px), p0 / (1 - px)
    # Right-box pixel (u, v) -> canvas pixel (x - cx0, y - cy0).
    to_canvas = np.array([[a1, a2, a1 * x0 + a2 * y0 + a3 - cx0], [0, 1, y0 - cy0]])
    colour = cv2.warpAffine(canvas,
                            to_canvas, (x1 - x0, y1 - y0),
                            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                            borderMode=cv2.BORDER_REPLICATE)
    xs = np.arange(x0, x1, dtype=np.float64)[None, :]
    ys = np.arange(y0, y1, dtype=np.float64)[:, None]
    disparity = ((a1 - 1) * xs + a2 * ys + a3).astype(np.float32)
    _composite(views[1], right_box, _rasterise(right_vertices, right_box), disparity, colour, layer)

  (disparity, left, left_ids), (_, right, right_ids) = views
  # A left pixel is seen in the right view if both right pixels around x - d show its surface.
  x_right = np.arange(width, dtype=np.float32)[None, :] - disparity
  rows = np.arange(height)[:, None]
  floor = np.clip(np.floor(x_right).astype(np.int64), 0, width - 1)
  ceil = np.clip(np.ceil(x_right).astype(np.int64), 0, width - 1)
  nocc = (x_right >= 0) & (right_ids[rows, floor] == left_ids) & (right_ids[rows, ceil] == left_ids)

  images = []
  for image in (left, right):
    if noise_std > 0:
      image = cv2.scaleAdd(_sensor_noise(rng, image.shape), float(noise_std), image)
    # Rounds and saturates to [0, 255] (negatives are zeroed first, as the conversion takes |x|).
    images.append(cv2.convertScaleAbs(cv2.max(image, 0.0)))
  return {
      "left": images[0],
      "right": images[1],
      "disparity": disparity,
      "valid": np.ones((height, width), bool),
      "nocc": nocc,
      "name": f"synthetic_{seed}_{index:07d}",
  }


class SyntheticDataset:
  """A random-access sequence of `generate` samples: item i is generate(seed, i, ...).

  Args:
    seed: the data set's seed; different splits should use different seeds.
    length: number of samples (any length; nothing is stored).
    height, width, max_disp: passed to `generate`.
    **options: keyword options of `generate` (integer_disparity, noise_std).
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
            f"width={self.width}, max_disp={self.max_disp})")
