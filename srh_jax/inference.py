"""Inference on arbitrary images: standardise, pad to the model's grid, run, crop back.

  variables, model_config = formats.load_variables("converted/kitti")
  disparity = srh_jax.predict(variables, left_uint8, right_uint8, max_disp=192)
  disparity, confidence = srh_jax.predict(variables, left, right, confidence=True)
  d_right = inference.right_disparity(variables, left, right)      # for geometry.lr_consistency
  out = inference.predict_with_checks(variables, left, right, lr_threshold=1.0)   # both
  # The range from the pair's own feature matches, downscaled to the weights' range if far over:
  disparity = srh_jax.predict(variables, left, right, max_disp="auto", scale="auto",
                              trained_max_disp=model_config["max_disp"])

The command line around it (`srh-predict`, `python -m srh_jax.cli`) is srh_jax/cli.py; depth
and point clouds are srh_jax/geometry.py.
"""

import functools
import math

import cv2
import jax
import numpy as np

from srh_jax.data import transforms
from srh_jax import geometry
from srh_jax.models import regression
from srh_jax.models import srhnet


def _as_batch(image, which):
  """uint8 (H, W), (H, W, 1|3) or (B, H, W, 1|3) -> (B, H, W, 3); second value: was batched."""
  given = image = np.asarray(image)
  if image.ndim == 2:
    image = image[..., None]
  batched = image.ndim == 4
  if image.ndim == 3:
    image = image[None]
  if image.ndim != 4 or image.shape[-1] not in (1, 3):
    raise ValueError(f"{which} image must be (H, W), (H, W, 1|3) or (B, H, W, 1|3), got shape "
                     f"{given.shape}")
  if image.shape[-1] == 1:
    image = np.repeat(image, 3, axis=-1)
  return image, batched


@functools.lru_cache(maxsize=None)
def _jitted_apply(confidence=False, **model_options):
  model = srhnet.SRHNet(**model_options)
  return jax.jit(lambda variables, left, right: model.apply(variables, left, right,
                                                            confidence=confidence))


# scale="auto" downscales a pair only where its range is over AUTO_SCALE_SLACK times the
# weights' training range (benchmarks/results/range_auto.md measures what it costs and gains).
AUTO_SCALE_SLACK = 1.5


def check_scale(scale, name="scale", allow_auto=False):
  """`predict`'s test-time resize factors (a number or a sequence) as a tuple (or, with
  allow_auto, "auto"); raises ValueError, naming `name` (e.g. "--scale"), unless there is at
  least one and each is a finite number above 0."""
  if allow_auto and isinstance(scale, str) and scale == "auto":
    return scale
  scales = tuple(np.atleast_1d(scale).tolist())
  if not (scales and all(isinstance(s, (int, float)) and math.isfinite(s) and s > 0
                         for s in scales)):
    raise ValueError(f"{name} must be a finite number above 0 or a sequence of them, "
                     f"got {scale!r}")
  return scales


def _std_in_pixels(confidence, factor):
  """The "std" confidence 1 / (1 + sigma) of a pass at resize factor `factor`, with sigma
  in the original image's pixels (sigma / factor)."""
  return 1 / (1 + (1 / confidence - 1) / factor)


def choose_range(left, right, max_disp, scale, trained_max_disp=None):
  """`predict`'s max_disp and scale with "auto" resolved.

  Args:
    left, right: uint8 (B, H, W, 3) pairs.
    max_disp: a multiple of 4, or "auto": `geometry.estimate_max_disp` of each pair (the
      largest over the batch), at least trained_max_disp where given.
    scale: a factor, a sequence of factors, or "auto": trained_max_disp / max_disp where
      max_disp is over AUTO_SCALE_SLACK * trained_max_disp (the network then runs with the
      weights' range), else 1.
    trained_max_disp: the weights' training range (`model_config["max_disp"]`), or None.

  Returns:
    (max_disp int, scales tuple of floats).

  Raises:
    ValueError: too few matches for max_disp="auto"; scale="auto" without trained_max_disp.
  """
  if isinstance(max_disp, str):
    if max_disp != "auto":
      raise ValueError(f"max_disp must be a multiple of 4 or 'auto', got {max_disp!r}")
    max_disp = max(geometry.estimate_max_disp(l, r, at_least=trained_max_disp or 4)
                   for l, r in zip(left, right))
  if isinstance(scale, str) and scale == "auto":
    if trained_max_disp is None:
      raise ValueError("scale='auto' (--scale auto) needs the weights' training range: pass "
                       "trained_max_disp=model_config['max_disp']")
    over = max_disp > AUTO_SCALE_SLACK * trained_max_disp
    scale = trained_max_disp / max_disp if over else 1.0
  return int(max_disp), check_scale(scale, "predict: scale")


def predict(variables, left, right, *, max_disp=192, confidence=False, scale=1.0,
            trained_max_disp=None, **model_options):
  """Disparity of the left view for uint8 image pairs of any size.

  Each image is standardised per channel (as the release does), zero-padded at the top
  and left (as the release's test code does) to `srhnet.padded_size`, and the disparity is
  cropped back. With scale != 1 the pair is first resized by that factor (bicubic), the
  network runs with the range max_disp * scale (rounded up to a multiple of 4), and the
  disparity is resized back (bilinear) and divided by the factor.

  Args:
    variables: the model variables ({"params", "batch_stats"}).
    left, right: uint8 images (H, W), (H, W, 1|3) or (B, H, W, 1|3), the same shape.
    max_disp: disparity range at test time (a multiple of 4; need not match training), or
      "auto": found from the pair's feature matches (`choose_range`).
    confidence: False; True for the per-pixel confidence `regression.DEFAULT_CONFIDENCE`
      too; a measure of `regression.CONFIDENCE_MEASURES` ("peak", "entropy", "std"); or
      "all" for a dict of every measure.
    scale: test-time resize factor (1: the release's protocol). Above 1 the cost maps sample
      the scene more finely, at scale^2 the compute (benchmarks/results/test_time.md). A
      sequence of factors runs the network at each, and each pixel takes the disparity (and
      confidences) of the factor whose distribution is narrowest (the smallest standard
      deviation in this image's pixels), e.g. (1, 1.5) for the shipped weights. "auto":
      downscaled so that the range fits trained_max_disp where it is far over it
      (`choose_range`).
    trained_max_disp: the weights' training range, for the "auto"s (`model_config["max_disp"]`).
    **model_options: further `SRHNet` fields (aggregation, regression, dtype, ...).

  Returns:
    float32 numpy disparity (H, W), or (B, H, W) for batched input; with confidence, a pair
    (disparity, confidence), the confidence float32 in (0, 1] (higher = more confident) of
    the disparity's shape ({measure: confidence} for "all").
  """
  measure = regression.DEFAULT_CONFIDENCE if confidence is True else confidence
  if measure and measure not in regression.CONFIDENCE_MEASURES + ("all",):
    raise ValueError(f"predict: confidence must be True, False, 'all' or one of "
                     f"{regression.CONFIDENCE_MEASURES}, got {confidence!r}")
  check_scale(scale, "predict: scale", allow_auto=True)
  left, batched = _as_batch(left, "left")
  right, _ = _as_batch(right, "right")
  if left.shape != right.shape:
    raise ValueError(f"left and right images differ in shape: {left.shape} vs {right.shape}")
  max_disp, scales = choose_range(left, right, max_disp, scale, trained_max_disp)
  # Several scales need every pass's "std" confidence to pick between them.
  with_measures = bool(measure) or len(scales) > 1
  runs = [_at_scale(variables, left, right, s, max_disp, with_measures, model_options)
          for s in scales]
  disparity, measures = runs[0]
  if len(runs) > 1:
    narrowest = np.stack([m["std"] for _, m in runs]).argmax(0)[None]  # 1 / (1 + sigma)
    pick = lambda maps: np.take_along_axis(np.stack(maps), narrowest, 0)[0]
    disparity = pick([d for d, _ in runs])
    measures = {k: pick([m[k] for _, m in runs]) for k in measures}
  unbatch = lambda x: x if batched else x[0]
  if not measure:
    return unbatch(disparity)
  if measure == "all":
    return unbatch(disparity), {k: unbatch(m) for k, m in measures.items()}
  return unbatch(disparity), unbatch(measures[measure])


def _at_scale(variables, left, right, scale, max_disp, confidence, model_options):
  """`_run` on the (B, H, W, 3) pair resized by `scale` (bicubic) with the range max_disp *
  scale (rounded up to a multiple of 4); the outputs resized back to (B, H, W) (bilinear), the
  disparity divided by the factor and the "std" confidence in the original pixels."""
  if scale == 1:
    return _run(variables, left, right, max_disp, confidence, model_options)
  _, h, w, _ = left.shape
  size = (max(1, round(w * scale)), max(1, round(h * scale)))
  factor = size[0] / w
  resize = lambda images: np.stack([cv2.resize(x, size, interpolation=cv2.INTER_CUBIC)
                                    for x in images])
  disparity, measures = _run(variables, resize(left), resize(right),
                             4 * math.ceil(max_disp * factor / 4), confidence, model_options)
  back = lambda maps: np.stack([cv2.resize(m, (w, h), interpolation=cv2.INTER_LINEAR)
                                for m in maps])
  if measures is not None:
    measures = {k: back(m) for k, m in measures.items()}
    measures["std"] = _std_in_pixels(measures["std"], factor)
  return back(disparity) / factor, measures


def _run(variables, left, right, max_disp, confidence, model_options):
  """The network on a (B, H, W, 3) uint8 pair: standardised, zero-padded at the top and left
  to `srhnet.padded_size`, cropped back. Returns (disparity (B, H, W), {measure: (B, H, W)}
  with confidence, else None)."""
  _, h, w, _ = left.shape
  ph, pw = srhnet.padded_size(h, w)
  pad = ((0, 0), (ph - h, 0), (pw - w, 0), (0, 0))
  left = np.pad(transforms.standardize(left), pad)
  right = np.pad(transforms.standardize(right), pad)
  out = _jitted_apply(confidence, max_disp=max_disp, **model_options)(variables, left, right)
  crop = lambda x: np.asarray(x)[:, ph - h:, pw - w:]
  if not confidence:
    return crop(out), None
  disparity, measures = out
  return crop(disparity), {name: crop(m) for name, m in measures.items()}


def right_disparity(variables, left, right, **predict_options):
  """Disparity of the right view: the network on the mirrored pair (the right image flipped
  horizontally as the left view, the left flipped as the right), flipped back.

  Args:
    variables, left, right: as for `predict`.
    **predict_options: `predict`'s keywords (max_disp, confidence, model fields).

  Returns:
    what `predict` returns, for the right view: d_right(x) is the disparity of the right
    image's pixel x, whose match in the left image is at x + d_right(x).
  """
  mirror = lambda image: np.flip(np.asarray(image), axis=-2 if np.ndim(image) >= 3 else -1)
  out = predict(variables, mirror(right), mirror(left), **predict_options)
  flip = lambda x: np.ascontiguousarray(x[..., ::-1])
  if not isinstance(out, tuple):
    return flip(out)
  disparity, measures = out
  return flip(disparity), jax.tree.map(flip, measures)


def predict_with_checks(variables, left, right, *, lr_threshold=None, **predict_options):
  """The disparity with its confidence and, given lr_threshold, the left-right check.

  Args:
    variables, left, right: as for `predict`.
    lr_threshold: None, or the largest disagreement (px) `geometry.lr_consistency` passes
      between the left view's disparity and `right_disparity` (one more network pass).
    **predict_options: `predict`'s keywords (max_disp, confidence: True or a measure, model
      fields).

  Returns:
    {"disparity", "confidence" (as `predict` returns them), and with lr_threshold
    "lr_consistent" (bool, True where the views agree)}, each of the disparity's shape.
  """
  predict_options.setdefault("confidence", True)
  disparity, confidence = predict(variables, left, right, **predict_options)
  out = {"disparity": disparity, "confidence": confidence}
  if lr_threshold is not None:
    # With the same options the mirrored pair reuses the left view's compiled function.
    d_right, _ = right_disparity(variables, left, right, **predict_options)
    out["lr_consistent"] = geometry.lr_consistency(disparity, d_right, lr_threshold)
  return out
