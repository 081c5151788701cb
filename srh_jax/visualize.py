"""Colour maps for disparity and error images (TensorBoard, evaluation outputs, the predict CLI).

  rgb = visualize.colorize_disparity(disparity, vmin=0, vmax=192)       # (H, W, 3) uint8
  rgb = visualize.colorize_error(prediction, gt, valid)                 # (H, W, 3) uint8
  visualize.write_png(path, rgb)
  visualize.write_mask(path, agree)                                     # 255 / 0 grey PNG
  visualize.plot_sparsification(path, fractions, {"confidence": curve, "oracle": oracle})
  visualize.reliability_figure(path, left, disparity, confidence, agree, max_disp)
  visualize.comparison_figure(path, left, gt, valid, {"SRH-Net": (disparity, "EPE 1.2 px")}, 192)
"""

import cv2
import matplotlib
import matplotlib.figure
import numpy as np

# KITTI devkit's error colour scale: (upper bound in units of the 3 px / 5 % tolerance, colour).
_ERROR_BINS = (
    (0.0625, (49, 54, 149)), (0.125, (69, 117, 180)), (0.25, (116, 173, 209)),
    (0.5, (171, 217, 233)), (1.0, (224, 243, 248)), (2.0, (254, 224, 144)),
    (4.0, (253, 174, 97)), (8.0, (244, 109, 67)), (16.0, (215, 48, 39)),
    (np.inf, (165, 0, 38)))


def colorize_disparity(disparity, vmin=None, vmax=None, cmap="magma"):
  """Maps a disparity image to colours (near = bright).

  Args:
    disparity: (H, W) array; non-finite values are drawn black.
    vmin, vmax: the range mapped onto the colour map; by default the finite min and max.
    cmap: a matplotlib colour map name.

  Returns:
    (H, W, 3) uint8 RGB image.
  """
  disparity = np.asarray(disparity, np.float32)
  if disparity.ndim != 2:
    raise ValueError(f"colorize_disparity expects an (H, W) disparity, got shape {disparity.shape}")
  finite = np.isfinite(disparity)
  values = disparity[finite]
  if vmin is None:
    vmin = float(values.min()) if values.size else 0.0
  if vmax is None:
    vmax = float(values.max()) if values.size else vmin + 1.0
  scaled = np.clip((np.where(finite, disparity, vmin) - vmin) / max(vmax - vmin, 1e-6), 0, 1)
  rgb = matplotlib.colormaps[cmap](scaled)[..., :3]
  rgb[~finite] = 0
  return np.round(rgb * 255).astype(np.uint8)


def colorize_error(prediction, gt, valid=None, abs_thresh=3.0, rel_thresh=0.05):
  """Colours the disparity error as the KITTI devkit does (blue = small, red = large).

  The error is measured in units of the outlier tolerance max(abs_thresh, rel_thresh * gt), so
  colours above the middle (yellow to red) are D1 outliers. Pixels without ground truth are black.

  Args:
    prediction, gt: (H, W) disparities.
    valid: (H, W) bool, True where ground truth exists; by default finite gt > 0.
    abs_thresh, rel_thresh: the outlier tolerance (3 px and 5 % for KITTI D1).

  Returns:
    (H, W, 3) uint8 RGB image.
  """
  prediction = np.asarray(prediction, np.float32)
  gt = np.asarray(gt, np.float32)
  if prediction.shape != gt.shape or prediction.ndim != 2:
    raise ValueError(f"colorize_error expects two (H, W) arrays of one shape, got "
                     f"{prediction.shape} and {gt.shape}")
  valid = np.isfinite(gt) & (gt > 0) if valid is None else np.asarray(valid, bool)
  with np.errstate(invalid="ignore"):
    error = np.abs(prediction - gt) / np.maximum(abs_thresh, rel_thresh * np.abs(gt))
  rgb = np.zeros(gt.shape + (3,), np.uint8)
  lower = 0.0
  for upper, colour in _ERROR_BINS:
    rgb[valid & (error >= lower) & (error < upper)] = colour
    lower = upper
  rgb[valid & ~np.isfinite(error)] = _ERROR_BINS[-1][1]
  return rgb


def write_png(path, rgb):
  """Writes an (H, W, 3) uint8 RGB image as PNG (raises OSError if it cannot be written)."""
  rgb = np.asarray(rgb)
  if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[-1] != 3:
    raise ValueError(f"write_png expects an (H, W, 3) uint8 image, got {rgb.dtype} {rgb.shape}")
  if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
    raise OSError(f"could not write {path}")


def write_mask(path, mask):
  """Writes an (H, W) bool mask as an 8-bit grey PNG: 255 where True, 0 elsewhere."""
  mask = np.asarray(mask)
  if mask.dtype != bool or mask.ndim != 2:
    raise ValueError(f"write_mask expects an (H, W) bool mask, got {mask.dtype} {mask.shape}")
  if not cv2.imwrite(str(path), mask.astype(np.uint8) * 255):
    raise OSError(f"could not write {path}")


def plot_sparsification(path, fractions, curves, title=None):
  """Writes sparsification curves (EPE of the pixels kept against the fraction removed) as PNG.

  Args:
    path: the PNG to write.
    fractions: (F,) fractions of pixels removed.
    curves: {label: (F,) EPE}, e.g. {"confidence": ..., "oracle": ...}.
    title: optional figure title.
  """
  # matplotlib.figure.Figure without pyplot: no global state, no display backend.
  fig = matplotlib.figure.Figure(figsize=(5, 3.5), dpi=100, layout="constrained")
  ax = fig.add_subplot()
  for label, curve in curves.items():
    ax.plot(fractions, curve, marker="o", label=label)
  ax.set_xlabel("fraction of pixels removed (least confident first)")
  ax.set_ylabel("EPE of the pixels kept (px)")
  ax.set_ylim(bottom=0)
  ax.grid(alpha=0.3)
  ax.legend()
  if title:
    ax.set_title(title)
  fig.savefig(path)


def reliability_figure(path, left, disparity, confidence, agree, max_disp, title=None):
  """Writes the left image, its disparity, confidence and left-right mask side by side as PNG.

  Args:
    path: the PNG to write.
    left: uint8 (H, W, 3) RGB left image.
    disparity: (H, W) disparity, drawn over [0, max_disp] with a colour bar.
    confidence: (H, W) confidence in [0, 1], drawn over its own range with a colour bar (an
      untrained network's confidences crowd near 0).
    agree: (H, W) bool, the left-right check (white = the views agree).
    max_disp: the top of the disparity colour scale.
    title: optional figure title.
  """
  h, w = np.shape(disparity)
  fig = matplotlib.figure.Figure(figsize=(4 * 3.4, 3.4 * h / w + 0.6), dpi=100,
                                 layout="constrained")
  axes = fig.subplots(1, 4)
  axes[0].imshow(left)
  shown = axes[1].imshow(disparity, cmap="magma", vmin=0, vmax=max_disp)
  fig.colorbar(shown, ax=axes[1], shrink=0.8, label="px")
  shown = axes[2].imshow(confidence, cmap="viridis")
  fig.colorbar(shown, ax=axes[2], shrink=0.8)
  axes[3].imshow(np.asarray(agree, bool), cmap="gray", vmin=0, vmax=1)
  for ax, name in zip(axes, ("left image", "disparity", "confidence",
                             f"left-right check ({100 * np.mean(agree):.0f} % agree)")):
    ax.set_title(name)
    ax.axis("off")
  if title:
    fig.suptitle(title)
  fig.savefig(path)


def comparison_figure(path, left, gt, valid, predictions, max_disp, title=None):
  """Writes a pair's left image and ground truth, then each method's disparity and error, as PNG.

  Args:
    path: the PNG to write.
    left: uint8 (H, W, 3) RGB left image.
    gt: (H, W) ground-truth disparity; valid: (H, W) bool, where it exists.
    predictions: {method name: ((H, W) disparity, caption)}, drawn one row each in order; the
      caption (e.g. its EPE and bad-2) follows the name.
    max_disp: the top of the disparity colour scale (shared by every panel).
    title: optional figure title.
  """
  h, w = np.shape(gt)
  rows = 1 + len(predictions)
  fig = matplotlib.figure.Figure(figsize=(2 * 4.0, rows * 4.0 * h / w + 0.8), dpi=100,
                                 layout="constrained")
  axes = fig.subplots(rows, 2, squeeze=False)
  axes[0, 0].imshow(left)
  axes[0, 0].set_title("left image")
  axes[0, 1].imshow(np.where(valid, gt, np.nan), cmap="magma", vmin=0, vmax=max_disp)
  axes[0, 1].set_title("ground truth")
  for row, (name, (disparity, caption)) in enumerate(predictions.items(), start=1):
    axes[row, 0].imshow(disparity, cmap="magma", vmin=0, vmax=max_disp)
    axes[row, 0].set_title(f"{name}: {caption}")
    axes[row, 1].imshow(colorize_error(disparity, gt, valid))
    axes[row, 1].set_title(f"{name}: error (warm: over 3 px and 5 %)")
  for ax in axes.flat:
    ax.axis("off")
  if title:
    fig.suptitle(title)
  fig.savefig(path)
