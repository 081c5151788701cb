"""View-dependent photometry for synthetic.py: how two real cameras see the same scene differently.

Applied after the ground truth is final. Each camera draws its settings (around an exposure the
two share): vignetting, gain and per-channel colour balance, gamma, Gaussian blur (defocus),
Gaussian read noise plus signal-dependent shot noise, uint8 quantisation and JPEG compression at
a random quality. Half of the pairs come from a matched rig (the second camera has the first
one's settings up to a slight gain difference), the others from two independently set cameras,
the hard case. Noise and specular highlights (at positions that do not follow the disparity)
are drawn for each view on its own. A few percent of pairs are left clean (rounding only).
A `Profile` sets how strong the effects are: "full" for the training style, "moderate" (mostly a
matched rig, rarely JPEG, blur or highlights, a third of the noise) for the "detail" style.

Example:
  left, right = photometry.degrade(rng, left_float, right_float, noise_std=2.0)
"""

import dataclasses
import functools

import cv2
import numpy as np

CLEAN_PROBABILITY = 0.05
# Chance that both views come from a matched rig (the same settings up to a slight gain
# difference; noise and highlights still differ) rather than from two differently set cameras.
MATCHED_PROBABILITY = 0.5
# Chance per view of specular highlights, placed independently in each view.
HIGHLIGHT_PROBABILITY = 0.2


@dataclasses.dataclass(frozen=True)
class Profile:
  """How strong the camera effects are.

  Attributes:
    matched: chance of a matched rig.
    highlights: chance per view of specular highlights.
    jpeg: chance per camera of JPEG compression.
    blur: chance per camera of defocus blur.
    noise: factor on the read noise and on the shot noise.
  """
  matched: float = MATCHED_PROBABILITY
  highlights: float = HIGHLIGHT_PROBABILITY
  jpeg: float = 0.4
  blur: float = 0.4
  noise: float = 1.0


# "full": the training style's cameras; "moderate": a calibrated, matched rig of good cameras
# (the "detail" style's).
PROFILES = {"full": Profile(), "moderate": Profile(matched=0.9, highlights=0.05, jpeg=0.1,
                                                   blur=0.1, noise=0.35)}
# Gaussian samples read at a random offset: fresh normals would cost more than rendering the pair.
_NOISE_BANK_LENGTH = 1 << 22
_NOISE_BANK_SEED = 20210526


@functools.lru_cache(maxsize=1)
def _noise_bank():
  """(_NOISE_BANK_LENGTH,) float32 standard normal samples."""
  rng = np.random.default_rng(_NOISE_BANK_SEED)
  return rng.standard_normal(_NOISE_BANK_LENGTH, dtype=np.float32)


def _sensor_noise(rng, shape):
  """Standard normal noise of the given shape, float32 (read from a bank when it is large)."""
  size = int(np.prod(shape))
  if size > _NOISE_BANK_LENGTH // 2:
    return rng.standard_normal(shape, dtype=np.float32)
  start = rng.integers(_NOISE_BANK_LENGTH - size)
  return _noise_bank()[start:start + size].reshape(shape)


def to_uint8(image):
  """Rounds and saturates float32 (H, W, 3) to uint8 (negatives zeroed first: cv2 takes |x|)."""
  return cv2.convertScaleAbs(cv2.max(image, 0.0))


def _highlights(rng, image):
  """Adds 1-3 bright Gaussian blobs (in place) at positions of this view only."""
  height, width = image.shape[:2]
  for _ in range(rng.integers(1, 4)):
    sigma = rng.uniform(2, 0.08 * max(height, width) + 2)
    cx, cy = rng.uniform(0, width), rng.uniform(0, height)
    x0, x1 = int(max(cx - 3 * sigma, 0)), int(min(cx + 3 * sigma + 1, width))
    y0, y1 = int(max(cy - 3 * sigma, 0)), int(min(cy + 3 * sigma + 1, height))
    if x0 >= x1 or y0 >= y1:
      continue
    gx = np.exp(-0.5 * ((np.arange(x0, x1) - cx) / sigma)**2).astype(np.float32)
    gy = np.exp(-0.5 * ((np.arange(y0, y1) - cy) / sigma)**2).astype(np.float32)
    tint = rng.uniform(0.85, 1.0, 3).astype(np.float32) * np.float32(rng.uniform(40, 160))
    image[y0:y1, x0:x1] += (gy[:, None] * gx[None, :])[..., None] * tint


def _settings(rng, exposure, noise_std, profile):
  """One camera's random settings (a dict of the parameters `_view` applies)."""
  return {
      "gain": exposure * np.exp(rng.normal(0, 0.06)) * np.exp(rng.normal(0, 0.04, 3)),
      "vignetting": rng.uniform(0, 1.2) if rng.random() < 0.5 else 0.0,
      "gamma": np.exp(rng.normal(0, 0.12)),
      "blur": rng.uniform(0.3, 1.2) if rng.random() < profile.blur else 0.0,
      "read": noise_std * np.exp(rng.normal(0, 0.4)) * profile.noise,
      "shot": rng.uniform(0, 0.15) * profile.noise,
      "jpeg": int(rng.integers(30, 96)) if rng.random() < profile.jpeg else 0,
      "highlights": profile.highlights,
  }


def _matched(rng, settings):
  """The second camera of a matched rig: the same settings up to a slight gain difference."""
  return dict(settings, gain=settings["gain"] * np.exp(rng.normal(0, 0.02, 3)))


def _view(rng, image, settings):
  """Degrades one view: float32 (H, W, 3) in [0, 255] -> uint8 (H, W, 3)."""
  height, width = image.shape[:2]
  image = image.copy()
  if rng.random() < settings["highlights"]:
    _highlights(rng, image)
  if settings["vignetting"] > 0:
    ys = (np.arange(height, dtype=np.float32) - height / 2) / max(height, width)
    xs = (np.arange(width, dtype=np.float32) - width / 2) / max(height, width)
    falloff = 1 - np.float32(settings["vignetting"]) * (ys[:, None]**2 + xs[None, :]**2)
    image *= falloff[..., None]
  # Gain, colour balance and gamma as one lookup table per channel on the quantised image.
  levels = np.arange(256, dtype=np.float64)[:, None] / 255.0
  table = 255.0 * np.clip(levels * settings["gain"][None, :], 0, 1)**settings["gamma"]
  image = cv2.LUT(to_uint8(image), np.round(table).astype(np.uint8)[:, None, :])
  if settings["blur"] > 0:
    image = cv2.GaussianBlur(image, (0, 0), settings["blur"])
  if settings["read"] > 0 or settings["shot"] > 0:
    noisy = image.astype(np.float32)
    sigma = np.float32(settings["read"]) + np.float32(settings["shot"]) * cv2.sqrt(noisy)
    noisy += sigma * _sensor_noise(rng, noisy.shape)
    image = to_uint8(noisy)
  if settings["jpeg"]:
    # cv2 codes BGR; the channel order matters for the chroma planes.
    ok, encoded = cv2.imencode(".jpg", image[..., ::-1],
                               [cv2.IMWRITE_JPEG_QUALITY, settings["jpeg"]])
    if ok:
      image = cv2.imdecode(encoded, cv2.IMREAD_COLOR)[..., ::-1]
  return image


def degrade(rng, left, right, noise_std, profile=PROFILES["full"]):
  """Applies camera effects to the two views: a matched rig or two different cameras.

  Args:
    rng: np.random.Generator.
    left, right: float32 (H, W, 3) renderings in about [0, 255].
    noise_std: typical std of the Gaussian read noise in grey levels (each camera draws its own
      around it); 0 still leaves shot noise.
    profile: a Profile, the strength of the effects.

  Returns:
    (left, right) uint8 (H, W, 3).
  """
  if rng.random() < CLEAN_PROBABILITY:
    return to_uint8(left), to_uint8(right)
  exposure = np.exp(rng.normal(0, 0.15))
  first = _settings(rng, exposure, noise_std, profile)
  second = _matched(rng, first) if rng.random() < profile.matched else _settings(
      rng, exposure, noise_std, profile)
  return _view(rng, left, first), _view(rng, right, second)
