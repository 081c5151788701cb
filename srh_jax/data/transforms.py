"""Image transforms shared by training, evaluation and inference."""

import cv2
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

# Floor on the std, so that a constant channel standardises to zeros rather than NaN.
MIN_STD = 1e-6


def standardize(image, xp=np):
  """Standardises each image per channel with its own mean and std, as the release does.

  The release computes both statistics in float64 with numpy over the raw values (a
  float32 sum over a 500x741 image moves the disparity by up to 0.1 px). With numpy this
  does the same. jax.numpy has no float64 by default, so there the statistics come from
  two passes over centred values whose sums carry a float32 error term (`_compensated_sum`).
  Both agree with float64 to a few 1e-7 (relative; absolute below 1), large means and
  tiny stds included.

  Args:
    image: (..., H, W, C) array of any real dtype (uint8 images included).
    xp: the array module, numpy on the host or jax.numpy inside a traced function.

  Returns:
    float32 array of the same shape, zero mean and unit std over (H, W) per channel.
  """
  axes = (-3, -2)
  if xp is np:
    image = np.asarray(image, np.float64)
    centred = image - image.mean(axis=axes, keepdims=True)
    std = np.sqrt(np.mean(centred * centred, axis=axes, keepdims=True))
    return (centred / np.maximum(std, MIN_STD)).astype(np.float32)
  image = xp.asarray(image, xp.float32)
  axes = tuple(a % image.ndim for a in axes)
  count = image.shape[axes[0]] * image.shape[axes[1]]
  # The float32 mean is off by ~1e-5 relative; the centred sum measures that offset
  # with errors relative to the spread, not to the mean.
  centred = image - image.mean(axis=axes, keepdims=True)
  centred = centred - _compensated_sum(centred, axes) / count
  std = xp.sqrt(_compensated_sum(centred * centred, axes) / count)
  return centred / xp.maximum(std, MIN_STD)


def _compensated_sum(x, axes):
  """Sum over axes with a (sum, rounding error) float32 pair per partial sum.

  Each addition keeps its exact rounding error (Knuth's TwoSum), so the result is good to
  about float32 rounding whatever order XLA adds in, where a plain float32 sum's error
  grows with the number of terms by an amount that depends on that order.

  Args:
    x: float32 jax array.
    axes: tuple of non-negative axes to sum over.

  Returns:
    float32 array, the sum with the summed axes kept as size 1.
  """
  def add(a, b):
    s = a[0] + b[0]
    b_virtual = s - a[0]
    error = (a[0] - (s - b_virtual)) + (b[0] - b_virtual) + a[1] + b[1]
    total = s + error
    return total, error - (total - s)

  zero = jnp.zeros((), x.dtype)
  total, error = jax.lax.reduce((x, jnp.zeros_like(x)), (zero, zero), add, axes)
  return jnp.expand_dims(total + error, axes)


# Training augmentations. Each takes an explicit np.random.Generator, so a pipeline that seeds one
# per sample is deterministic. Samples are dicts with "left", "right" uint8 (H, W, 3), "disparity"
# float32 (H, W), "valid" bool (H, W) and optionally "nocc" bool (H, W); other keys pass through.

_PER_PIXEL_KEYS = ("left", "right", "disparity", "valid", "nocc")
# ITU-R BT.601 luma weights, and the RGB <-> YIQ transform used to rotate hue.
_LUMA = np.array([0.299, 0.587, 0.114], np.float32)
_RGB_TO_YIQ = np.array([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])


def random_crop(sample, crop_size, rng):
  """Crops every per-pixel array of a sample at one random position.

  A sample smaller than the crop is first padded at the bottom and right with zeros (images and
  disparity) and False (masks), so padded pixels never count as ground truth.

  Args:
    sample: dict with (H, W, ...) arrays under "left", "right", "disparity", "valid" (and "nocc").
    crop_size: (h, w).
    rng: np.random.Generator.

  Returns:
    a new dict with (h, w, ...) arrays; other entries are copied unchanged.
  """
  crop_h, crop_w = crop_size
  height, width = sample["left"].shape[:2]
  pad_h, pad_w = max(crop_h - height, 0), max(crop_w - width, 0)
  y0 = int(rng.integers(height + pad_h - crop_h + 1))
  x0 = int(rng.integers(width + pad_w - crop_w + 1))
  out = dict(sample)
  for key in _PER_PIXEL_KEYS:
    if key not in sample:
      continue
    array = sample[key]
    if pad_h or pad_w:
      array = np.pad(array, [(0, pad_h), (0, pad_w)] + [(0, 0)] * (array.ndim - 2))
    out[key] = np.ascontiguousarray(array[y0:y0 + crop_h, x0:x0 + crop_w])
  return out


def random_scale(sample, rng, scale_log2, min_size=(0, 0)):
  """Resizes a sample by a random factor, scaling the disparity with the width.

  Images are resized bilinearly; disparity and masks by nearest neighbour, which keeps sparse
  (KITTI) ground truth sparse and never blends depths across an edge.

  Args:
    sample: dict as for `random_crop`.
    rng: np.random.Generator.
    scale_log2: (low, high); the scale is 2 ** uniform(low, high).
    min_size: (h, w) the result must not be smaller than (e.g. the crop), which raises the scale
      when needed.

  Returns:
    a new dict with the resized arrays.
  """
  height, width = sample["left"].shape[:2]
  scale = max(2.0**rng.uniform(*scale_log2), min_size[0] / height, min_size[1] / width)
  new_h, new_w = max(int(np.ceil(height * scale)), 1), max(int(np.ceil(width * scale)), 1)
  out = dict(sample)
  for key in ("left", "right"):
    out[key] = cv2.resize(sample[key], (new_w, new_h), interpolation=cv2.INTER_LINEAR)
  out["disparity"] = cv2.resize(sample["disparity"], (new_w, new_h),
                                interpolation=cv2.INTER_NEAREST) * np.float32(new_w / width)
  for key in ("valid", "nocc"):
    if key in sample:
      out[key] = cv2.resize(sample[key].astype(np.uint8), (new_w, new_h),
                            interpolation=cv2.INTER_NEAREST) > 0
  return out


def _draw_jitter(rng, config):
  return {
      "brightness": rng.uniform(1 - config["brightness"], 1 + config["brightness"]),
      "contrast": rng.uniform(1 - config["contrast"], 1 + config["contrast"]),
      "saturation": rng.uniform(1 - config["saturation"], 1 + config["saturation"]),
      "hue": rng.uniform(-config["hue"], config["hue"]),
      "gamma": rng.uniform(*config["gamma"]),
  }


def _apply_jitter(image, params, grey_mean):
  """Brightness, contrast, saturation, hue, gamma (in that order) on float32 [0, 255] RGB."""
  image = np.clip(image * params["brightness"], 0, 255)
  if grey_mean is None:
    grey_mean = float((image @ _LUMA).mean())
  else:
    grey_mean *= params["brightness"]
  image = np.clip(grey_mean + (image - grey_mean) * params["contrast"], 0, 255)
  grey = (image @ _LUMA)[..., None]
  image = np.clip(grey + (image - grey) * params["saturation"], 0, 255)
  # Hue: rotate the chroma plane (I, Q) of YIQ, which leaves luma and greys unchanged.
  angle = 2 * np.pi * params["hue"]
  rotation = np.array([[1, 0, 0], [0, np.cos(angle), -np.sin(angle)],
                       [0, np.sin(angle), np.cos(angle)]])
  hue = (np.linalg.inv(_RGB_TO_YIQ) @ rotation @ _RGB_TO_YIQ).astype(np.float32)
  image = np.clip(image @ hue.T, 0, 255)
  return 255 * (image / 255)**np.float32(params["gamma"])


def photometric_jitter(left, right, rng, config):
  """Colour jitter of a stereo pair, identical for both views or, at random, independent.

  Args:
    left, right: uint8 (H, W, 3) RGB images.
    rng: np.random.Generator.
    config: mapping with brightness, contrast, saturation, hue, gamma, asymmetric_prob (see
      the config's `data.augment` in configs/default.py).

  Returns:
    (left, right) uint8 (H, W, 3).
  """
  left, right = left.astype(np.float32), right.astype(np.float32)
  if rng.random() < config["asymmetric_prob"]:
    left = _apply_jitter(left, _draw_jitter(rng, config), None)
    right = _apply_jitter(right, _draw_jitter(rng, config), None)
  else:
    # One transform for both views: contrast pivots on the pair's common mean grey.
    params = _draw_jitter(rng, config)
    grey_mean = float((np.concatenate([left, right]) @ _LUMA).mean())
    left, right = _apply_jitter(left, params, grey_mean), _apply_jitter(right, params, grey_mean)
  return tuple(np.clip(np.rint(x), 0, 255).astype(np.uint8) for x in (left, right))


def occlude_right(right, rng, size_range):
  """Paints 1 or 2 random rectangles of the image's mean colour over the right view.

  The left ground truth is kept, so the network learns to fill in what the right view hides.

  Args:
    right: uint8 (H, W, 3).
    rng: np.random.Generator.
    size_range: (low, high) side lengths in pixels.

  Returns:
    uint8 (H, W, 3), a modified copy.
  """
  height, width = right.shape[:2]
  out = right.copy()
  colour = right.reshape(-1, 3).mean(axis=0)
  for _ in range(int(rng.integers(1, 3))):
    h, w = (int(v) for v in rng.integers(size_range[0], size_range[1] + 1, 2))
    y0, x0 = int(rng.integers(max(height - h, 0) + 1)), int(rng.integers(max(width - w, 0) + 1))
    out[y0:y0 + h, x0:x0 + w] = np.rint(colour).astype(np.uint8)
  return out


def augment(sample, crop_size, rng, config):
  """The training augmentation: optional scaling, random crop, optional jitter and occlusion.

  Args:
    sample: dict as for `random_crop`.
    crop_size: (h, w) of the output.
    rng: np.random.Generator (e.g. one per sample from the pipeline).
    config: mapping with the fields of the config's `data.augment` (configs/default.py).

  Returns:
    a new dict with (h, w, ...) per-pixel arrays; images stay uint8.
  """
  if config["scaling"]:
    sample = random_scale(sample, rng, config["scale_log2"], min_size=crop_size)
  sample = random_crop(sample, crop_size, rng)
  if config["photometric"]:
    sample["left"], sample["right"] = photometric_jitter(sample["left"], sample["right"], rng,
                                                         config)
  if config["occlusion"] and rng.random() < config["occlusion_prob"]:
    sample["right"] = occlude_right(sample["right"], rng, config["occlusion_size"])
  return sample
