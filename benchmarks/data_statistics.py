"""Scene statistics that matter for the network's 1/4-resolution grid, per procedural split, beside
the bundled photographs (image statistics only: they have no disparity), and StereoSGBM's bad-2 on
the same pairs.

Per split, on --pairs pairs rendered as datasets.build(config.data, split) renders them
(configs/default.py's data section at --height x --width, disparities below --max_disp):
  surface patches: connected regions of the left disparity map, 4-neighbours joined where their
    disparities differ by at most 1 px (so slanted and curved surfaces stay whole and every jump
    > 1 px splits); the median and 10th percentile region area (px, over regions), the share of
    regions smaller than 256 px, the area of a 4x4 cell of the 1/4 grid (16x16 px), and the share
    of pixels that lie in such regions (%);
  thin parts: pixels of those regions that no 5x5 square inside their region covers (parts at
    most 4 px wide), per 100x100 px;
  disparity gradients: percentiles of |dD/dx| between horizontal neighbours, jumps > 1 px left out;
  discontinuities: horizontal jumps > 1 px per row;
  image structure (also on the photographs): Canny edge pixels (thresholds 100, 200 on the grey
    image) per 100x100 px, and Felzenszwalb segments of the image (scale 300, sigma 0.8, min size
    16): the median area of the segment a random pixel lies in, and thin-segment pixels (as
    above) per 100x100 px;
  StereoSGBM (srh_jax.evaluation.baselines, the project's fixed parameters, holes filled): bad-2
    in % over all valid pixels with gt < max_disp, pooled over the pairs, and on non-occluded ones.

Run (from the repository root; about two minutes on one core):
  PYTHONPATH=. python benchmarks/data_statistics.py
  PYTHONPATH=. python benchmarks/data_statistics.py --set=synthetic_small_objects=20
The --set fields change config.data for an extra row, "train (--set)", drawn from the train split.
"""

import sys

from absl import app
from absl import flags
import cv2
import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import skimage.segmentation

from configs import default
from srh_jax.data import datasets
from srh_jax.data.synthetic import textures
from srh_jax.evaluation import baselines
from srh_jax.evaluation import metrics

_PAIRS = flags.DEFINE_integer("pairs", 32, "Pairs per split.")
_HEIGHT = flags.DEFINE_integer("height", 288, "Pair height (the pretraining recipe's).")
_WIDTH = flags.DEFINE_integer("width", 352, "Pair width (the pretraining recipe's).")
_MAX_DISP = flags.DEFINE_integer("max_disp", 64, "synthetic_max_disp, and SGBM's range.")
_SPLITS = flags.DEFINE_list("splits", list(datasets.SYNTHETIC_SPLITS), "Splits to measure.")
_SET = flags.DEFINE_list(
    "set", [], "field=value pairs of config.data for an extra train row (e.g. "
    "synthetic_small_objects=40); '' for none.")
_OUTPUT = flags.DEFINE_string("output", "benchmarks/results/data_statistics.md",
                              "Markdown file for the table ('' for none).")

JUMP = 1.0  # px: a larger difference between neighbours is a discontinuity
CELL_AREA = 16 * 16  # px: a 4x4 cell of the 1/4-resolution grid
THIN = 5  # px: parts narrower than this square are thin (width <= 4 px)


def disparity_regions(disparity):
  """Labels of the connected regions of a disparity map split at jumps > JUMP.

  Args:
    disparity: float32 (H, W).

  Returns:
    (labels int32 (H, W), count).
  """
  height, width = disparity.shape
  index = np.arange(height * width).reshape(height, width)
  rows, cols = [], []
  for a, b, da, db in ((index[:, :-1], index[:, 1:], disparity[:, :-1], disparity[:, 1:]),
                       (index[:-1], index[1:], disparity[:-1], disparity[1:])):
    joined = np.abs(da - db) <= JUMP
    rows.append(a[joined])
    cols.append(b[joined])
  rows, cols = np.concatenate(rows), np.concatenate(cols)
  graph = scipy.sparse.coo_matrix((np.ones(rows.size, np.int8), (rows, cols)),
                                  shape=(height * width,) * 2)
  count, labels = scipy.sparse.csgraph.connected_components(graph, directed=False)
  return labels.reshape(height, width).astype(np.int32), count


def thin_pixels(labels):
  """bool (H, W): pixels that no THIN x THIN square lying inside their own region covers."""
  kernel = np.ones((THIN, THIN), np.uint8)
  values = labels.astype(np.float32)  # labels < 2^24 are exact in float32
  low = cv2.erode(values, kernel, borderType=cv2.BORDER_REPLICATE)
  high = cv2.dilate(values, kernel, borderType=cv2.BORDER_REPLICATE)
  uniform = (low == high).astype(np.uint8)  # the square centred here lies in one region
  return cv2.dilate(uniform, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0) == 0


def image_statistics(image):
  """Edge and segment statistics of one uint8 RGB image."""
  grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
  edges = cv2.Canny(grey, 100, 200)
  segments = skimage.segmentation.felzenszwalb(image, scale=300, sigma=0.8, min_size=16)
  return {
      "edges": (edges > 0).mean() * 1e4,
      "segment_areas": np.bincount(segments.ravel())[segments.ravel()],
      "segment_thin": thin_pixels(segments).mean() * 1e4,
  }


def pair_statistics(sample):
  """Every statistic of one procedural pair (dict of per-pair values or arrays)."""
  disparity = sample["disparity"]
  labels, count = disparity_regions(disparity)
  areas = np.bincount(labels.ravel(), minlength=count)
  stats = {"areas": areas[areas > 0], "pixel_areas": areas[labels.ravel()],
           "thin": thin_pixels(labels).mean() * 1e4}
  dx = np.abs(np.diff(disparity, axis=1))
  stats["gradients"] = dx[dx <= JUMP]
  stats["jumps"] = (dx > JUMP).sum(axis=1).mean()
  stats.update(image_statistics(sample["left"]))
  return stats


def _row(label, count, per_pair, sgbm=None):
  """A table row from the per-pair statistics (and the SGBM accumulator, if any)."""
  cat = lambda key: np.concatenate([s[key] for s in per_pair])
  mean = lambda key: float(np.mean([s[key] for s in per_pair]))
  row = {"what": label, "pairs": count}
  if "areas" in per_pair[0]:
    areas, gradients = cat("areas"), cat("gradients")
    row.update({
        "median area": np.median(areas),
        "p10 area": np.percentile(areas, 10),
        "px in regions < 16x16": 100 * np.mean(cat("pixel_areas") < CELL_AREA),
        "regions < 16x16": 100 * np.mean(areas < CELL_AREA),
        "thin px /1e4": mean("thin"),
        "|dD/dx| p50": np.percentile(gradients, 50),
        "p90": np.percentile(gradients, 90),
        "p99": np.percentile(gradients, 99),
        "jumps/row": mean("jumps"),
    })
  row.update({
      "edges /1e4": mean("edges"),
      "segment at a pixel": np.median(cat("segment_areas")),
      "seg. thin /1e4": mean("segment_thin"),
  })
  if sgbm is not None:
    pooled = sgbm.pooled()
    row["SGBM bad-2"] = pooled["bad2"]
    row["noc bad-2"] = pooled.get("noc/bad2", float("nan"))
  return row


def measure_split(config, split, pairs, max_disp):
  """(statistics per pair, SGBM accumulator) for the first `pairs` pairs of a split."""
  dataset = datasets.build(config, split)
  accumulator = metrics.Accumulator(max_disp=max_disp)
  per_pair = []
  for i in range(min(pairs, len(dataset))):
    sample = dataset[i]
    per_pair.append(pair_statistics(sample))
    prediction = baselines.sgbm(sample["left"], sample["right"], max_disp=max_disp)
    accumulator.update(prediction, sample["disparity"], sample["valid"], sample.get("nocc"))
  return per_pair, accumulator


def measure_photos():
  """Image statistics of every bundled photograph, at its own size."""
  return [image_statistics(textures.photo(name).astype(np.uint8)) for name in textures.PHOTOS]


_COLUMNS = ("what", "pairs", "median area", "p10 area", "regions < 16x16",
            "px in regions < 16x16", "thin px /1e4", "|dD/dx| p50", "p90", "p99", "jumps/row",
            "edges /1e4", "segment at a pixel", "seg. thin /1e4", "SGBM bad-2", "noc bad-2")


def _format(value):
  if isinstance(value, str):
    return value
  if isinstance(value, (int, np.integer)):
    return str(value)
  return f"{value:.3g}" if abs(value) < 1 else f"{value:.1f}"


def _parse(text):
  """A config value from its text: int, float, bool or str."""
  for kind in (int, float):
    try:
      return kind(text)
    except ValueError:
      pass
  return {"true": True, "false": False}.get(text.lower(), text)


def main(argv):
  del argv
  cv2.setNumThreads(1)
  config = default.get_config().data
  config.synthetic_height, config.synthetic_width = _HEIGHT.value, _WIDTH.value
  config.synthetic_max_disp = _MAX_DISP.value
  config.synthetic_val_length = config.synthetic_length = max(_PAIRS.value, 1)
  rows = []
  for split in [split for split in _SPLITS.value if split]:
    per_pair, sgbm = measure_split(config, split, _PAIRS.value, _MAX_DISP.value)
    rows.append(_row(split, len(per_pair), per_pair, sgbm))
    print(rows[-1], flush=True)
  settings = [item for item in _SET.value if item]
  if settings:
    changed = config.copy_and_resolve_references()
    for item in settings:
      field, value = item.split("=", 1)
      if field not in changed:
        raise ValueError(f"--set names {field!r}, not a field of config.data "
                         "(configs/default.py)")
      changed[field] = _parse(value)
    per_pair, sgbm = measure_split(changed, "train", _PAIRS.value, _MAX_DISP.value)
    rows.append(_row(f"train ({', '.join(settings)})", len(per_pair), per_pair, sgbm))
    print(rows[-1], flush=True)
  photos = measure_photos()
  rows.append(_row("bundled photographs (image statistics)", len(photos), photos))

  lines = [
      f"`PYTHONPATH=. python benchmarks/data_statistics.py {' '.join(sys.argv[1:])}`", "",
      f"Procedural pairs at {_HEIGHT.value}x{_WIDTH.value}, disparities below {_MAX_DISP.value}; "
      "areas in px; densities per 100x100 px; gradients in px/px; SGBM bad-2 in % (all valid "
      "pixels and non-occluded ones, pooled). Definitions: the script's docstring.", "",
      "| " + " | ".join(_COLUMNS) + " |", "|---|" + "---:|" * (len(_COLUMNS) - 1)
  ]
  for row in rows:
    lines.append("| " + " | ".join(_format(row[c]) if c in row else "" for c in _COLUMNS) + " |")
  text = "\n".join(lines) + "\n"
  print("\n" + text)
  if _OUTPUT.value:
    with open(_OUTPUT.value, "w") as f:
      f.write(text)


if __name__ == "__main__":
  app.run(main)
