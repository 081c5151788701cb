"""View-dependent photometry for synthetic.py: how two real cameras see the same scene differently.

Applied after the ground truth is final, with independent random settings for each view (around a
shared exposure, as two cameras of one rig): specular highlights at positions that do not follow
the disparity, vignetting, gain and per-channel colour balance, gamma, Gaussian blur (defocus),
Gaussian read noise plus signal-dependent shot noise, uint8 quantisation and JPEG compression at
a random quality. A few percent of pairs are left clean (rounding only).

Example:
  left, right = photometry.degrade(rng, left_float, right_float, noise_std=2.0)
"""

import functools

import cv2
import numpy as np

CLEAN_PROBABILITY = 0.05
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


def _view(rng, image, exposure, noise_std):
  """Degrades one view: float32 (H, W, 3) in [0, 255] -> uint8 (H, W, 3)."""
  height, width = image.shape[:2]
  image = image.copy()
  if rng.random() < 0.3:
    _highlights(rng, image)
  gain = exposure * np.exp(rng.normal(0, 0.06)) * np.exp(rng.normal(0, 0.04, 3))
  if rng.random() < 0.5:
    ys = (np.arange(height, dtype=np.float32) - height / 2) / max(height, width)
    xs = (np.arange(width, dtype=np.float32) - width / 2) / max(height, width)
    falloff = 1 - np.float32(rng.uniform(0, 1.2)) * (ys[:, None]**2 + xs[None, :]**2)
    image *= falloff[..., None]
  # Gain, colour balance and gamma as one lookup table per channel on the quantised image.
  gamma = np.exp(rng.normal(0, 0.12))
  levels = np.arange(256, dtype=np.float64)[:, None] / 255.0
  table = 255.0 * np.clip(levels * gain[None, :], 0, 1)**gamma
  image = cv2.LUT(to_uint8(image), np.round(table).astype(np.uint8)[:, None, :])
  if rng.random() < 0.4:
    image = cv2.GaussianBlur(image, (0, 0), rng.uniform(0.3, 1.2))
  read = noise_std * np.exp(rng.normal(0, 0.4))
  shot = rng.uniform(0, 0.15)
  if read > 0 or shot > 0:
    noisy = image.astype(np.float32)
    sigma = np.float32(read) + np.float32(shot) * cv2.sqrt(noisy)
    noisy += sigma * _sensor_noise(rng, noisy.shape)
    image = to_uint8(noisy)
  if rng.random() < 0.4:
    quality = int(rng.integers(30, 96))
    # cv2 codes BGR; the channel order matters for the chroma planes.
    ok, encoded = cv2.imencode(".jpg", image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
    if ok:
      image = cv2.imdecode(encoded, cv2.IMREAD_COLOR)[..., ::-1]
  return image


def degrade(rng, left, right, noise_std):
  """Applies independent camera effects to the two views.

  Args:
    rng: np.random.Generator.
    left, right: float32 (H, W, 3) renderings in about [0, 255].
    noise_std: typical std of the Gaussian read noise in grey levels (each view draws its own
      around it); 0 still leaves shot noise.

  Returns:
    (left, right) uint8 (H, W, 3).
  """
  if rng.random() < CLEAN_PROBABILITY:
    return to_uint8(left), to_uint8(right)
  exposure = np.exp(rng.normal(0, 0.15))
  return _view(rng, left, exposure, noise_std), _view(rng, right, exposure, noise_std)
