"""Stereo evaluation metrics on numpy arrays: those stereo benchmarks report (KITTI, Middlebury).

With e = |pred - gt| over the pixels of a mask:
  * "epe": mean e (end-point error, px);
  * "bad1", "bad2", "bad3": percentage of pixels with e > 1, 2, 3 px;
  * "d1": KITTI 2015 D1, percentage of pixels with e > 3 px and e > 5% of gt.
Keys without a prefix are on the all-valid mask (`valid`, and gt < max_disp when given); the same
metrics on the non-occluded mask (`valid & nocc`) carry the prefix "noc/" ("noc/epe", "noc/d1",
...). A mask without pixels gives nan.

`compute` pools over every pixel it is given. `Accumulator` collects images one at a time and
reports both aggregates, named as such: `pooled()` (every pixel of every image weighted equally,
KITTI's D1 convention) and `mean_over_images()` (per-image figures averaged, KITTI 2012 / Middlebury
convention); `records` keeps the per-image figures for a CSV.

Reliability (`Accumulator.update(..., confidence=, lr_consistent=)`, `reliability()`), on the
all-valid mask, pooled over the pixels of all images:
  * the sparsification curve: EPE of the pixels kept after removing the fraction f of least
    confident ones, f in SPARSIFICATION_FRACTIONS; its area (trapezoids over f) beside the
    oracle's (removing the largest errors first), the lower bound for any confidence;
  * the left-right check: EPE of the pixels it keeps and of those it drops.

Example:
  acc = metrics.Accumulator()
  for sample, pred in ...:
    acc.update(pred, sample["disparity"], sample["valid"], nocc=sample.get("nocc"),
               name=sample["name"])
  print(acc.pooled()["d1"], acc.mean_over_images()["epe"])
"""

import numpy as np

BAD_THRESHOLDS = (1, 2, 3)
NOC_PREFIX = "noc/"
_METRIC_NAMES = ("epe",) + tuple(f"bad{t}" for t in BAD_THRESHOLDS) + ("d1",)
SPARSIFICATION_FRACTIONS = tuple(i / 10 for i in range(10))  # 0, 0.1, .., 0.9


def _check(pred, gt, valid, nocc):
  pred = np.asarray(pred, np.float64)
  gt = np.asarray(gt, np.float64)
  valid = np.asarray(valid, bool)
  shapes = {"pred": pred.shape, "gt": gt.shape, "valid": valid.shape}
  if nocc is not None:
    nocc = np.asarray(nocc, bool)
    shapes["nocc"] = nocc.shape
  if len(set(shapes.values())) != 1:
    raise ValueError(f"metrics: pred, gt and masks must have the same shape, got {shapes}")
  return pred, gt, valid, nocc


def _masks(gt, valid, nocc, max_disp):
  """{prefix: bool mask} for the all-valid and (if given) non-occluded regions."""
  mask = valid & np.isfinite(gt)
  if max_disp is not None:
    mask &= gt < max_disp
  masks = {"": mask}
  if nocc is not None:
    masks[NOC_PREFIX] = mask & nocc
  return masks


def _counts(error, gt):
  """Sums over the given pixels: {"n", "epe" (sum of e), "bad<t>" (count), "d1" (count)}."""
  counts = {"n": error.size, "epe": float(error.sum())}
  for t in BAD_THRESHOLDS:
    counts[f"bad{t}"] = int(np.count_nonzero(error > t))
  counts["d1"] = int(np.count_nonzero((error > 3) & (error > 0.05 * np.abs(gt))))
  return counts


def _from_counts(counts, prefix):
  """Metrics (epe in px, others in percent) from summed counts; nan without pixels."""
  n = counts["n"]
  out = {}
  for name in _METRIC_NAMES:
    if n == 0:
      out[prefix + name] = float("nan")
    elif name == "epe":
      out[prefix + name] = counts[name] / n
    else:
      out[prefix + name] = 100.0 * counts[name] / n
  return out


def _region_counts(pred, gt, valid, nocc, max_disp):
  regions = {}
  for prefix, mask in _masks(gt, valid, nocc, max_disp).items():
    regions[prefix] = _counts(np.abs(pred[mask] - gt[mask]), gt[mask])
  return regions


def compute(pred, gt, valid, *, nocc=None, max_disp=None):
  """Stereo metrics pooled over all the pixels given.

  Args:
    pred: predicted disparity, any shape, e.g. (H, W) or (B, H, W).
    gt: ground-truth disparity, same shape.
    valid: bool, same shape; True where gt exists.
    nocc: optional bool, same shape; True where the pixel is not occluded.
    max_disp: if given, only pixels with gt < max_disp count (e.g. 192 for Scene Flow).

  Returns:
    dict of floats: "epe" (px), "bad1", "bad2", "bad3", "d1" (percent) on the valid mask and,
    given nocc, the same keys prefixed "noc/" on valid & nocc.
  """
  pred, gt, valid, nocc = _check(pred, gt, valid, nocc)
  out = {}
  for prefix, counts in _region_counts(pred, gt, valid, nocc, max_disp).items():
    out.update(_from_counts(counts, prefix))
  return out


def sparsification(error, confidence, fractions=SPARSIFICATION_FRACTIONS):
  """EPE of the pixels kept after removing each fraction of the least confident ones.

  Args:
    error: (N,) absolute errors (any shape, flattened).
    confidence: (N,) confidences, higher = more confident (ties removed in pixel order).
    fractions: fractions in [0, 1) of the pixels to remove.

  Returns:
    float64 (len(fractions),) EPE of the round((1 - f) N) most confident pixels; nan without
    pixels.
  """
  error = np.asarray(error, np.float64).ravel()
  confidence = np.asarray(confidence, np.float64).ravel()
  if error.shape != confidence.shape:
    raise ValueError(f"sparsification: error and confidence differ in size: {error.size} vs "
                     f"{confidence.size}")
  if error.size == 0:
    return np.full(len(fractions), np.nan)
  ordered = error[np.argsort(confidence, kind="stable")]
  # tail[i] = sum of ordered[i:]: the kept pixels' error sum after removing the first i.
  tail = np.concatenate([np.cumsum(ordered[::-1])[::-1], [0.0]])
  removed = np.round(np.asarray(fractions) * error.size).astype(int)
  return tail[removed] / np.maximum(error.size - removed, 1)


def area_under(curve, fractions=SPARSIFICATION_FRACTIONS):
  """Area under a sparsification curve by the trapezoid rule over its fractions."""
  curve, fractions = np.asarray(curve, np.float64), np.asarray(fractions, np.float64)
  return float(np.sum((curve[1:] + curve[:-1]) / 2 * np.diff(fractions)))


def _ratio(a, b):
  """a / b as a float; nan where b is 0 or either is nan."""
  return float(a / b) if b > 0 else float("nan")


class Accumulator:
  """Collects per-image metrics and reports pooled and mean-over-images aggregates.

  Args:
    max_disp: if given, only pixels with gt < max_disp count.
  """

  def __init__(self, max_disp=None):
    self.max_disp = max_disp
    self.records = []
    self._totals = {}
    # Per image, on the all-valid mask: (errors, confidences) and (errors, lr_consistent).
    self._confidence, self._lr_check = [], []

  def update(self, pred, gt, valid, nocc=None, name=None, confidence=None, lr_consistent=None):
    """Adds one image, or a batch of images.

    Args:
      pred, gt: (H, W) disparities, or (B, H, W) for a batch.
      valid: bool of the same shape.
      nocc: optional bool of the same shape.
      name: the image's name (str), or a sequence of B names for a batch; defaults to its index.
      confidence: optional per-pixel confidence of the same shape, for `reliability`.
      lr_consistent: optional bool of the same shape, the left-right check, for `reliability`.
    """
    pred, gt, valid, nocc = _check(pred, gt, valid, nocc)
    extras = {"confidence": confidence, "lr_consistent": lr_consistent}
    for key, value in extras.items():
      if value is not None and np.shape(value) != pred.shape:
        raise ValueError(f"Accumulator.update: {key} has shape {np.shape(value)}, expected the "
                         f"prediction's {pred.shape}")
    if pred.ndim == 3:
      names = [None] * len(pred) if name is None else list(name)
      if len(names) != len(pred):
        raise ValueError(f"Accumulator.update: {len(pred)} images but {len(names)} names")
      pick = lambda x, i: None if x is None else x[i]
      for i in range(len(pred)):
        self.update(pred[i], gt[i], valid[i], pick(nocc, i), names[i], pick(confidence, i),
                    pick(lr_consistent, i))
      return
    if pred.ndim != 2:
      raise ValueError(
          f"Accumulator.update: expected (H, W) or (B, H, W) arrays, got shape {pred.shape}")
    record = {"name": str(len(self.records)) if name is None else name}
    for prefix, counts in _region_counts(pred, gt, valid, nocc, self.max_disp).items():
      record.update(_from_counts(counts, prefix))
      record[prefix + "pixels"] = counts["n"]
      totals = self._totals.setdefault(prefix, dict.fromkeys(counts, 0))
      for key, value in counts.items():
        totals[key] += value
    self.records.append(record)
    mask = _masks(gt, valid, None, self.max_disp)[""]
    error = np.abs(pred[mask] - gt[mask])
    if confidence is not None:
      self._confidence.append((error, np.asarray(confidence, np.float64)[mask]))
    if lr_consistent is not None:
      self._lr_check.append((error, np.asarray(lr_consistent, bool)[mask]))

  def reliability(self):
    """The confidence's sparsification and the left-right check's split, over all pixels given.

    Returns:
      dict, with confidences: "sparsification" {"fractions", "epe" (the curve), "oracle_epe",
      "auc", "oracle_auc", "epe_ratio_at_50" (EPE of the 50 % most confident / EPE of all)};
      with left-right checks: "lr_check" {"epe_kept", "epe_dropped", "dropped" (percent of
      pixels), "epe_ratio" (dropped / kept)}. Empty without either.
    """
    out = {}
    if self._confidence:
      error = np.concatenate([e for e, _ in self._confidence])
      curve = sparsification(error, np.concatenate([c for _, c in self._confidence]))
      oracle = sparsification(error, -error)
      out["sparsification"] = {
          "fractions": list(SPARSIFICATION_FRACTIONS), "epe": curve.tolist(),
          "oracle_epe": oracle.tolist(), "auc": area_under(curve),
          "oracle_auc": area_under(oracle),
          "epe_ratio_at_50": _ratio(curve[SPARSIFICATION_FRACTIONS.index(0.5)], curve[0])}
    if self._lr_check:
      error = np.concatenate([e for e, _ in self._lr_check])
      kept = np.concatenate([k for _, k in self._lr_check])
      mean = lambda x: float(x.mean()) if x.size else float("nan")
      out["lr_check"] = {"epe_kept": mean(error[kept]), "epe_dropped": mean(error[~kept]),
                         "dropped": 100.0 * mean(~kept),
                         "epe_ratio": _ratio(mean(error[~kept]), mean(error[kept]))}
    return out


  def __len__(self):
    return len(self.records)

  def pooled(self):
    """Metrics over the union of all pixels of all images (each pixel weighs the same).

    Returns:
      dict like `compute`'s; regions (e.g. "noc/") appear once any image had that mask.
    """
    out = {}
    for prefix, totals in self._totals.items():
      out.update(_from_counts(totals, prefix))
    return out

  def mean_over_images(self):
    """Per-image metrics averaged over the images that have pixels in the region.

    Returns:
      dict like `compute`'s.
    """
    out = {}
    for prefix in self._totals:
      for name in _METRIC_NAMES:
        values = [r[prefix + name] for r in self.records if r.get(prefix + "pixels", 0) > 0]
        out[prefix + name] = float(np.mean(values)) if values else float("nan")
    return out
