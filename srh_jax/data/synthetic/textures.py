"""Surface textures for the procedural stereo scenes of synthetic.py.

Two kinds of source, both rendered straight into the bounding box of a scene layer:
  photographs that ship inside Python packages (scikit-image's bundled images, scikit-learn's
    sample images, matplotlib's sample data; single images, never stereo data), cropped, scaled
    (0.25-2x), rotated, flipped and recoloured at random;
  procedural families: multi-scale 1/f noise, two-colour blobs, stripes, checkers, dots, plaid,
    mosaics, smooth gradients and flat colours (the last two textureless, the repetitive ones
    ambiguous for matching).
The sources are split by `Style`: the training style and the held-out ("out_of_style") one share
no photograph and no procedural family, so validation on the held-out style measures transfer to
unseen appearance rather than memorised textures.

Example:
  texture = textures.random_texture(rng, textures.STYLES["train"], height=64, width=96)
"""

import dataclasses
import functools
import os

import cv2
import numpy as np

# Photographs by source name: (package, loader argument). Every one loads offline from the
# installed package. scikit-image's motorcycle_* files are a stereo pair with ground truth and are
# deliberately absent: no stereo data of any kind is a texture source.
PHOTOS = {
    "astronaut": ("skimage", "astronaut"),
    "brick": ("skimage", "brick"),
    "camera": ("skimage", "camera"),
    "chelsea": ("skimage", "chelsea"),
    "grass": ("skimage", "grass"),
    "hubble_deep_field": ("skimage", "hubble_deep_field"),
    "immunohistochemistry": ("skimage", "immunohistochemistry"),
    "moon": ("skimage", "moon"),
    "page": ("skimage", "page"),
    "rocket": ("skimage", "rocket"),
    "coffee": ("skimage", "coffee"),
    "coins": ("skimage", "coins"),
    "gravel": ("skimage", "gravel"),
    "text": ("skimage", "text"),
    "china": ("sklearn", "china.jpg"),
    "flower": ("sklearn", "flower.jpg"),
    "grace_hopper": ("matplotlib", "grace_hopper.jpg"),
}
FAMILIES = ("noise", "blobs", "stripes", "checkers", "gradient", "flat", "dots", "plaid", "mosaic")


@dataclasses.dataclass(frozen=True)
class Style:
  """Which texture sources a style draws from.

  Attributes:
    photos: names in PHOTOS.
    families: procedural family names in FAMILIES, with their relative weights.
    photo_probability: chance that a layer's texture is a photograph.
  """
  photos: tuple
  families: tuple
  photo_probability: float


STYLES = {
    "train":
        Style(photos=("astronaut", "brick", "camera", "chelsea", "grass", "hubble_deep_field",
                      "immunohistochemistry", "moon", "page", "rocket"),
              families=(("noise", 4.0), ("blobs", 2.0), ("stripes", 1.0), ("checkers", 0.7),
                        ("gradient", 1.0), ("flat", 0.6)),
              photo_probability=0.5),
    "out_of_style":
        Style(photos=("coffee", "coins", "gravel", "text", "china", "flower", "grace_hopper"),
              families=(("dots", 1.0), ("plaid", 1.0), ("mosaic", 1.0)),
              photo_probability=0.6),
    # Held out from "train" as "out_of_style" is, but well textured: photographs mostly.
    "detail":
        Style(photos=("coffee", "coins", "gravel", "china", "flower", "grace_hopper"),
              families=(("mosaic", 1.0),),
              photo_probability=0.9),
}

# 1/f noise bank: periodic images at several spectral slopes, built once per process.
_BANK_SIZE = 16
_BANK_SEED = 20210525
_BANK_TEXTURE = 256


def _load_photo_uint8(name):
  package, argument = PHOTOS[name]
  if package == "skimage":
    import skimage.data  # pylint: disable=g-import-not-at-top  (heavy; only when used)
    image = getattr(skimage.data, argument)()
  elif package == "sklearn":
    import sklearn.datasets  # pylint: disable=g-import-not-at-top
    image = sklearn.datasets.load_sample_image(argument)
  else:
    import matplotlib  # pylint: disable=g-import-not-at-top
    path = os.path.join(matplotlib.get_data_path(), "sample_data", argument)
    image = cv2.imread(path, cv2.IMREAD_COLOR)
    if image is None:
      raise FileNotFoundError(f"textures: matplotlib sample image {path} could not be read")
    image = image[..., ::-1]
  if image.ndim == 2:
    image = np.repeat(image[..., None], 3, axis=-1)
  return np.ascontiguousarray(image[..., :3])


@functools.lru_cache(maxsize=None)
def photo(name, level=0):
  """A bundled photograph, loaded once per process, or a level of its image pyramid.

  Args:
    name: a key of PHOTOS.
    level: pyramid level; each halves the size (cv2.pyrDown, low-pass filtered first).

  Returns:
    float32 (H / 2^level, W / 2^level, 3) RGB in [0, 255] (grey photographs repeated over the
    channels).
  """
  if name not in PHOTOS:
    raise ValueError(f"textures.photo: unknown photograph {name!r}; expected one of {list(PHOTOS)}")
  if level > 0:
    return cv2.pyrDown(photo(name, level - 1))
  return _load_photo_uint8(name).astype(np.float32)


@functools.lru_cache(maxsize=1)
def _noise_bank():
  """(N, S, S, 3) float32 periodic 1/f^alpha noise, zero mean, unit std per channel."""
  rng = np.random.default_rng(_BANK_SEED)
  fy = np.fft.fftfreq(_BANK_TEXTURE)[:, None]
  fx = np.fft.rfftfreq(_BANK_TEXTURE)[None, :]
  radius = np.hypot(fx, fy)
  radius[0, 0] = 1.0
  bank = []
  for alpha in np.linspace(0.8, 2.2, _BANK_SIZE):
    amplitude = radius**-alpha
    amplitude[0, 0] = 0.0
    shape = (3,) + amplitude.shape
    spectrum = (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)) * amplitude
    noise = np.fft.irfft2(spectrum, s=(_BANK_TEXTURE, _BANK_TEXTURE))
    noise /= noise.std(axis=(1, 2), keepdims=True)
    bank.append(np.moveaxis(noise, 0, -1))
  return np.stack(bank).astype(np.float32)


def _log_uniform(rng, low, high):
  return float(np.exp(rng.uniform(np.log(low), np.log(high))))


def _similarity(rng, scale, origin):
  """(2, 3) map from output pixels to source pixels: scale (output pixels per source pixel),
  random rotation and flip."""
  angle = rng.uniform(0, 2 * np.pi) if rng.random() < 0.7 else rng.normal(0, 0.1)
  cos, sin = np.cos(angle) / scale, np.sin(angle) / scale
  flip = -1.0 if rng.random() < 0.5 else 1.0
  return np.array([[flip * cos, -sin, origin[0]], [flip * sin, cos, origin[1]]])


def _warp(source, matrix, height, width, border):
  return cv2.warpAffine(source,
                        matrix, (width, height),
                        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                        borderMode=border)


def _recolour(rng, image):
  """Random saturation, contrast, brightness and colour balance; greyscale sometimes."""
  saturation = 0.0 if rng.random() < 0.15 else rng.uniform(0.4, 1.5)
  contrast = np.exp(rng.normal(0, 0.3))
  balance = np.exp(rng.normal(0, 0.15, 3))
  target = rng.uniform(60, 190)
  # grey + s (I - grey) with grey the channel mean, then (. - mean) * contrast * balance +
  # target: one affine colour map, applied by cv2.transform in a single pass.
  mixing = saturation * np.eye(3) + (1 - saturation) / 3 * np.ones((3, 3))
  gains = (contrast * balance)[:, None]
  mean = float(image[::4, ::4].mean())
  matrix = np.concatenate([gains * mixing, target - gains * mean], axis=1)
  return cv2.transform(image, matrix)


def _colours(rng, count):
  """(count, 3) float32 colours, correlated channels as in natural scenes."""
  base = rng.uniform(20, 235, (count, 1))
  return np.clip(base + rng.normal(0, 40, (count, 3)), 0, 255).astype(np.float32)


def _grid(height, width, rng):
  """Pixel coordinates (u, v) rotated by a random angle (often axis-aligned), each (H, W)
  float32."""
  angle = rng.uniform(0, np.pi) if rng.random() < 0.6 else rng.choice([0, np.pi / 2])
  ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
  cos, sin = np.float32(np.cos(angle)), np.float32(np.sin(angle))
  return cos * xs + sin * ys, -sin * xs + cos * ys


def _with_grain(rng, texture, amount):
  """Adds a little 1/f noise so that 'textureless' is weakly textured, as real paint is."""
  noise = _noise_texture_unit(rng, texture.shape[0], texture.shape[1])
  return texture + np.float32(amount) * noise


def _noise_texture_unit(rng, height, width, scale=1.0):
  bank = _noise_bank()
  origin = rng.uniform(0, _BANK_TEXTURE, 2)
  return _warp(bank[rng.integers(_BANK_SIZE)],
               _similarity(rng, _log_uniform(rng, 1.0, 5.0) * scale, origin), height, width,
               cv2.BORDER_WRAP)


def _procedural(rng, family, height, width, scale=1.0):
  """float32 (H, W, 3) texture of one procedural family, its features `scale` times as large."""
  if family in ("noise", "blobs"):
    noise = _noise_texture_unit(rng, height, width, scale)
    if family == "blobs":
      colours = _colours(rng, 2)
      patch = noise[..., :1] > rng.uniform(-0.5, 0.5)
      return colours[0] + patch * (colours[1] - colours[0]) + rng.uniform(2, 10) * noise
    mix = rng.uniform(0.3, 1.0) * np.ones((3, 3)) / np.sqrt(3) + rng.normal(0, 0.25, (3, 3))
    colouring = np.concatenate([rng.uniform(15, 60) * mix.T, rng.uniform(50, 205, (3, 1))], axis=1)
    return cv2.transform(noise, colouring)
  if family in ("gradient", "flat"):
    colours = _colours(rng, 2)
    if family == "flat":
      flat = np.broadcast_to(colours[0], (height, width, 3))
      return _with_grain(rng, flat, rng.uniform(0.3, 2.0))
    u, _ = _grid(height, width, rng)
    t = (u - u.min()) / max(float(u.max() - u.min()), 1.0)
    ramp = colours[0] + t[..., None] * (colours[1] - colours[0])
    return _with_grain(rng, ramp, rng.uniform(0.3, 2.0))
  colours = _colours(rng, 2)
  u, v = _grid(height, width, rng)
  period = np.float32(max(np.exp(rng.uniform(np.log(3.0), np.log(40.0))) * scale, 2.0))
  phase = rng.uniform(0, 1, 2).astype(np.float32)
  fu, fv = u / period + phase[0], v / period + phase[1]
  if family == "stripes":
    duty = rng.uniform(0.2, 0.8)
    t = (fu % 1.0) < duty if rng.random() < 0.6 else 0.5 + 0.5 * np.sin(2 * np.pi * fu)
  elif family == "checkers":
    t = (np.floor(fu) + np.floor(fv)) % 2
  elif family == "dots":
    radius = rng.uniform(0.15, 0.45)
    t = np.hypot(fu % 1.0 - 0.5, fv % 1.0 - 0.5) < radius
  elif family == "plaid":
    ratio = np.float32(rng.uniform(0.3, 3.0))
    t = 0.25 * (2 + np.sin(2 * np.pi * fu) + np.sin(2 * np.pi * fv * ratio))
  elif family == "mosaic":
    # Cells of random colour, like tiles or a facade of windows.
    rows, cols = int(height / period) + 2, int(width / period) + 2
    cells = _colours(rng, 64)[rng.integers(64, size=(rows, cols))]
    size = (int(np.ceil(cols * period)), int(np.ceil(rows * period)))
    mosaic = cv2.resize(cells, size, interpolation=cv2.INTER_NEAREST)
    return _with_grain(rng, mosaic[:height, :width], rng.uniform(1, 6))
  else:
    raise ValueError(f"textures: unknown procedural family {family!r}; expected one of {FAMILIES}")
  t = np.asarray(t, np.float32)[..., None]
  return _with_grain(rng, colours[0] + t * (colours[1] - colours[0]), rng.uniform(0.5, 4.0))


def random_texture(rng, style, height, width, scale=1.0):
  """Draws a texture from the sources of a style.

  Args:
    rng: np.random.Generator.
    style: a Style (e.g. STYLES["train"]).
    height, width: output size in pixels.
    scale: factor on the size of its features (photographs minified, noise and patterns finer
      below 1).

  Returns:
    (texture, source): float32 (height, width, 3) RGB in about [0, 255] (not clipped), and the
    name of the photograph or procedural family it came from.
  """
  if rng.random() < style.photo_probability:
    name = style.photos[rng.integers(len(style.photos))]
    scale = _log_uniform(rng, 0.25, 2.0) * scale
    # Minified from a pyramid level, as a camera integrates over each pixel (no aliasing).
    level = int(np.clip(np.floor(-np.log2(scale)), 0, 3))
    source = photo(name, level)
    origin = rng.uniform(0, source.shape[1]), rng.uniform(0, source.shape[0])
    texture = _warp(source, _similarity(rng, scale * 2**level, origin), height, width,
                    cv2.BORDER_REFLECT_101)
    return _recolour(rng, texture), name
  names, weights = zip(*style.families)
  weights = np.asarray(weights) / np.sum(weights)
  family = names[rng.choice(len(names), p=weights)]
  return np.asarray(_procedural(rng, family, height, width, scale), np.float32), family
