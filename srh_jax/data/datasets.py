"""Stereo datasets found from their official directory layouts, as random-access sequences.

Every dataset is a sequence (len / [i]) of sample dicts:
  "left", "right": uint8 (H, W, 3) RGB; "disparity": float32 (H, W) left-view disparity (0 where
  unknown); "valid": bool (H, W), True where ground truth exists; "name": str; plus "nocc": bool
  (H, W), True on non-occluded pixels, where the dataset has an occlusion mask; and "ndisp",
  "focal_length" (px), "baseline" (mm), "doffs" (px) for Middlebury and ETH3D (from calib.txt).
Samples without ground truth (benchmark test splits) have valid all False.

`build(config.data, split)` makes one from the `data` section of the config (its fields and
defaults: configs/default.py). The roots it accepts:
  sceneflow: holds FlyingThings3D/, Driving/, Monkaa/ side by side, each with
    frames_{cleanpass,finalpass}/ and disparity/ (flattened releases with
    flyingthings3d_frames_cleanpass/, flyingthings3d_disparity/, ... also work).
  flyingthings_subset: FlyingThings3D_subset/ or its parent.
  kitti2015, kitti2012: the folder holding training/ (and testing/).
  middlebury: MiddEval3/ or its parent (MiddEval3/training{Q,H,F}/<scene>/); for resolution
    "full", the folder of the full-size 2014 <Scene>-perfect/ scenes.
  eth3d: holds two_view_training/, two_view_training_gt/ (and two_view_test/).
  folder: holds left/, right/ and optionally disparity/ (or <split>/left/, ...); images are
    .png/.jpg, disparities .pfm/.png (KITTI encoding)/.npy with the image's file stem.

Splits:
  synthetic: train, val and test in the training style (with config.data's generator options);
    val_ood (synthetic only) in the held-out style of the synthetic generator (photographs,
    procedural textures and layouts that train never uses), validation that predicts transfer
    better than val does; val_detail (synthetic only) in the held-out "detail" style (held-out
    photographs on cluttered layouts with many small and thin objects and fine relief, a mostly
    matched camera pair), on which StereoSGBM scores about as on real pairs.
  sceneflow: train = FlyingThings3D TRAIN + Driving + Monkaa (35,454); val, test = FlyingThings3D
    TEST (see sceneflow_val_size). flyingthings_subset: train = train/, val and test = val/.
  kitti: train, val = the fixed split of `folders.KITTI2015_VAL` / `KITTI2012_VAL`; test = testing/ (no ground truth).
  middlebury, eth3d: train and val = the training scenes (the usual evaluation set); test = the
    benchmark's test scenes (no ground truth). folder: every split is the whole folder unless
    <root>/<split>/ exists.

Evaluation iterates a dataset directly (see pipeline.py).

Example:
  config = default.get_config().data   # configs/default.py
  config.name, config.root = "kitti2015", "/data/kitti2015"
  val = datasets.build(config, "val")   # 20 samples
"""

import os

from absl import logging
import numpy as np

from srh_jax.data import folders
from srh_jax.data import readers
from srh_jax.data import synthetic
from srh_jax.data import transforms

NAMES = ("synthetic", "sceneflow", "flyingthings_subset", "kitti2015", "kitti2012", "middlebury",
         "eth3d", "folder")
SPLITS = ("train", "val", "test")
# The synthetic data's extra splits: validation in the held-out style ("val_ood") and in the
# held-out real-scene-structure style ("val_detail"); synthetic.STYLES.
SYNTHETIC_SPLITS = SPLITS + ("val_ood", "val_detail")
# Style of each synthetic split; the generator options of config.data (synthetic_small_objects,
# ...) change the training style's splits only, so the held-out ones stay fixed benchmarks.
_SYNTHETIC_STYLES = {"val_ood": "out_of_style", "val_detail": "detail"}

def load_entry(entry):
  """Reads the files of one entry into a sample dict (keys: see the module docstring)."""
  left, right = readers.read_image(entry.left), readers.read_image(entry.right)
  if left.shape != right.shape:
    raise readers.FormatError(f"{entry.left} is {left.shape[:2]} but {entry.right} is {right.shape[:2]}")
  shape = left.shape[:2]
  if entry.disparity is None:
    disparity, valid = np.zeros(shape, np.float32), np.zeros(shape, bool)
  else:
    disparity, valid = readers.read_disparity(entry.disparity)
    if disparity.shape != shape:
      raise readers.FormatError(
          f"{entry.disparity} is {disparity.shape} but the image {entry.left} is {shape}")
  sample = {
      "left": left,
      "right": right,
      "disparity": disparity,
      "valid": valid,
      "name": entry.name
  }
  if entry.nocc is not None:
    if entry.nocc_kind == "kitti_noc":
      _, nocc = readers.read_kitti_disparity(entry.nocc)
    elif entry.nocc_kind == "mask0nocc":
      nocc = readers.read_mask(entry.nocc) == 255
    elif entry.nocc_kind == "occlusion_map":
      nocc = readers.read_mask(entry.nocc) == 0
    else:
      raise ValueError(f"Entry {entry.name}: unknown nocc_kind {entry.nocc_kind!r}")
    if nocc.shape != shape:
      raise readers.FormatError(f"{entry.nocc} is {nocc.shape} but the image {entry.left} is {shape}")
    sample["nocc"] = nocc
  if entry.calib is not None:
    calib = readers.read_calib(entry.calib)
    sample.update({k: calib[k] for k in ("ndisp", "focal_length", "baseline", "doffs")})
  return sample


class StereoDataset:
  """A random-access sequence of samples read from a list of `Entry`s.

  Args:
    entries: sequence of Entry.
    description: what was found where, for logs and repr.
  """

  def __init__(self, entries, description):
    self.entries = tuple(entries)
    self.description = description

  def __len__(self):
    return len(self.entries)

  def __getitem__(self, index):
    return load_entry(self.entries[int(index)])

  def __repr__(self):
    return f"StereoDataset({self.description}: {len(self)} samples)"


def build(config, split):
  """Makes the dataset that the `data` config section describes.

  Args:
    config: the config's `data` section (configs/default.py; at least `name` and `root`).
    split: "train", "val" or "test"; for synthetic data also "val_ood" and "val_detail".

  Returns:
    a sequence of sample dicts: `StereoDataset`, or `synthetic.SyntheticDataset`.

  Raises:
    ValueError: unknown name, split or option; empty data.root.
    FileNotFoundError: data.root, a sub-folder or a file it needs does not exist (the message
      says which path was expected).
  """
  folders.check_choice(config.name, NAMES, "data.name")
  if config.name == "synthetic":
    folders.check_choice(split, SYNTHETIC_SPLITS, "split")
    length = config.synthetic_length if split == "train" else config.synthetic_val_length
    style = _SYNTHETIC_STYLES.get(split, "train")
    options = {}
    if style == "train":
      options = {
          "small_objects": config.synthetic_small_objects,
          "scale_jitter": config.synthetic_scale_jitter,
          "relief": config.synthetic_relief,
          "occluders": config.synthetic_occluders,
      }
    dataset = synthetic.SyntheticDataset(
        seed=config.synthetic_seed + SYNTHETIC_SPLITS.index(split),
        length=length,
        height=config.synthetic_height,
        width=config.synthetic_width,
        max_disp=config.synthetic_max_disp,
        style=style,
        integer_disparity=config.synthetic_integer_disparity,
        photometry_effects=config.synthetic_photometry,
        noise_std=config.synthetic_noise_std,
        **options)
    logging.info("Synthetic %s split: %r", split, dataset)
    return dataset
  if split in _SYNTHETIC_STYLES:
    raise ValueError(f"split {split!r} exists for data.name = 'synthetic' only, not "
                     f"{config.name!r}; use 'val' or 'test'")
  folders.check_choice(split, SPLITS, "split")
  if not config.root:
    raise ValueError(
        f"data.root is empty: set --config.data.root to the directory of the {config.name} dataset")
  if not os.path.isdir(config.root):
    raise FileNotFoundError(f"data.root = {config.root!r} does not exist or is not a directory")
  entries, description = folders.FINDERS[config.name](config, split)
  if not entries:
    raise FileNotFoundError(f"{description}: no samples found under data.root = {config.root}")
  dataset = StereoDataset(entries, f"{description} under {config.root}")
  logging.info("Found %d samples: %s", len(dataset), dataset.description)
  return dataset
