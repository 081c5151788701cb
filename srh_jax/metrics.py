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


class Accumulator:
  """Collects per-image metrics and reports pooled and mean-over-images aggregates.

  Args:
    max_disp: if given, only pixels with gt < max_disp count.
  """

  def __init__(self, max_disp=None):
    self.max_disp = max_disp
    self.records = []
    self._totals = {}

  def update(self, pred, gt, valid, nocc=None, name=None):
    """Adds one image, or a batch of images.

    Args:
      pred, gt: (H, W) disparities, or (B, H, W) for a batch.
      valid: bool of the same shape.
      nocc: optional bool of the same shape.
      name: the image's name (str), or a sequence of B names for a batch; defaults to its index.
    """
    pred, gt, valid, nocc = _check(pred, gt, valid, nocc)
    if pred.ndim == 3:
      names = [None] * len(pred) if name is None else list(name)
      if len(names) != len(pred):
        raise ValueError(f"Accumulator.update: {len(pred)} images but {len(names)} names")
      for i in range(len(pred)):
        self.update(pred[i], gt[i], valid[i], None if nocc is None else nocc[i], names[i])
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
