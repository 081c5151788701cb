"""Where each real stereo dataset keeps its files: one `Entry` per sample, found from the
official directory layouts (srh_jax/data/datasets.py lists the accepted roots and reads them).

  entries, description = folders.FINDERS["kitti2015"](config.data, "val")
"""

import dataclasses
import os
import re

from absl import logging
import numpy as np

KITTI2015_VAL = tuple(f"{i:06d}" for i in (1, 6, 26, 38, 43, 49, 67, 81, 89, 109, 122, 129, 132,
                                           141, 152, 159, 171, 179, 184, 187))
KITTI2012_VAL = tuple(f"{i:06d}" for i in range(180, 194))
_KITTI = {
    # name: (left, right, disparity occ, disparity noc, number of training pairs, validation ids)
    "kitti2015": ("image_2", "image_3", "disp_occ_0", "disp_noc_0", 200, KITTI2015_VAL),
    "kitti2012": ("colored_0", "colored_1", "disp_occ", "disp_noc", 194, KITTI2012_VAL),
}
_SCENEFLOW_PASSES = ("cleanpass", "finalpass")
_MIDDLEBURY_RESOLUTIONS = ("Q", "H", "F", "full")
_IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")
_DISPARITY_EXTENSIONS = (".pfm", ".png", ".npy")


@dataclasses.dataclass(frozen=True)
class Entry:
  """The files of one sample.

  Attributes:
    name: sample name, unique within the dataset (e.g. "FlyingThings3D/TRAIN/A/0000/0006").
    left, right: image paths.
    disparity: path of the left disparity, or None without ground truth.
    nocc: path of the occlusion information, or None.
    nocc_kind: how to read `nocc`: "mask0nocc" (255 = non-occluded), "occlusion_map" (non-zero
      = occluded) or "kitti_noc" (pixels with ground truth in KITTI's noc map).
    calib: path of a Middlebury / ETH3D calib.txt, or None.
  """
  name: str
  left: str
  right: str
  disparity: str | None = None
  nocc: str | None = None
  nocc_kind: str = ""
  calib: str | None = None


def _require_dir(path, what):
  if not os.path.isdir(path):
    raise FileNotFoundError(f"{what}: expected the directory {path}")
  return path


def _first_dir(candidates, what):
  """The first existing directory of candidates; the error lists all of them."""
  for path in candidates:
    if os.path.isdir(path):
      return path
  raise FileNotFoundError(f"{what}: expected one of the directories " + ", ".join(candidates))


def _require_file(path, owner):
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{owner} has no counterpart: expected the file {path}")
  return path


def _files(directory, extensions):
  """Sorted file names in directory with one of the extensions (case-insensitive)."""
  return sorted(f for f in os.listdir(directory) if os.path.splitext(f)[1].lower() in extensions)


def _sceneflow_entries(root, subset, split_folder, pass_name):
  """Entries of one Scene Flow sub-dataset; split_folder is "TRAIN"/"TEST" or None."""
  lower = subset.lower()
  frames = _first_dir([
      os.path.join(root, subset, f"frames_{pass_name}"),
      os.path.join(root, f"{lower}_frames_{pass_name}", f"frames_{pass_name}"),
      os.path.join(root, f"{lower}_frames_{pass_name}")
  ], f"Scene Flow {subset} {pass_name} images")
  disparity = _first_dir([
      os.path.join(root, subset, "disparity"),
      os.path.join(root, f"{lower}_disparity", "disparity"),
      os.path.join(root, f"{lower}_disparity")
  ], f"Scene Flow {subset} disparities")
  if split_folder is not None:
    frames = _require_dir(os.path.join(frames, split_folder),
                          f"FlyingThings3D {split_folder} images")
    disparity = _require_dir(os.path.join(disparity, split_folder),
                             f"FlyingThings3D {split_folder} disparities")
  entries = []
  for directory, subdirs, files in os.walk(frames):
    subdirs.sort()
    if os.path.basename(directory) != "left":
      continue
    relative_dir = os.path.relpath(os.path.dirname(directory), frames)
    for name in sorted(f for f in files if f.lower().endswith(".png")):
      left = os.path.join(directory, name)
      stem = os.path.splitext(name)[0]
      folders = relative_dir.split(os.sep) if relative_dir != "." else []
      parts = [subset, split_folder, *folders, stem]
      entries.append(
          Entry(name="/".join(p for p in parts if p),
                left=left,
                right=_require_file(os.path.join(os.path.dirname(directory), "right", name),
                                    f"Left image {left}"),
                disparity=_require_file(
                    os.path.join(disparity, relative_dir, "left", stem + ".pfm"),
                    f"Left image {left}")))
  if not entries:
    raise FileNotFoundError(f"Scene Flow {subset}: no left/*.png images under {frames}")
  return sorted(entries, key=lambda e: e.name)


def _evenly_spaced(entries, count):
  if count <= 0 or count >= len(entries):
    return list(entries)
  return [entries[i] for i in np.linspace(0, len(entries) - 1, count).round().astype(int)]


def _sceneflow(config, split):
  pass_name = config.sceneflow_pass if split == "train" else config.sceneflow_eval_pass
  check_choice(pass_name, _SCENEFLOW_PASSES,
                "data.sceneflow_pass" if split == "train" else "data.sceneflow_eval_pass")
  if split == "train":
    entries = (_sceneflow_entries(config.root, "FlyingThings3D", "TRAIN", pass_name) +
               _sceneflow_entries(config.root, "Driving", None, pass_name) +
               _sceneflow_entries(config.root, "Monkaa", None, pass_name))
  else:
    entries = _sceneflow_entries(config.root, "FlyingThings3D", "TEST", pass_name)
    if split == "val":
      entries = _evenly_spaced(entries, config.sceneflow_val_size)
  return entries, f"Scene Flow {split} ({pass_name})"


def _flyingthings_subset(config, split):
  pass_name = config.sceneflow_pass if split == "train" else config.sceneflow_eval_pass
  check_choice(pass_name, _SCENEFLOW_PASSES,
                "data.sceneflow_pass" if split == "train" else "data.sceneflow_eval_pass")
  base = _first_dir([os.path.join(config.root, "FlyingThings3D_subset"), config.root],
                    "FlyingThings3D_subset")
  folder = _require_dir(os.path.join(base, "train" if split == "train" else "val"),
                        "FlyingThings3D_subset split")
  images = _require_dir(os.path.join(folder, "image_" + pass_name[:-4]),
                        "FlyingThings3D_subset images")
  left_dir = _require_dir(os.path.join(images, "left"), "FlyingThings3D_subset left images")
  occlusions = os.path.join(folder, "disparity_occlusions", "left")
  entries = []
  for name in _files(left_dir, (".png",)):
    stem, left = os.path.splitext(name)[0], os.path.join(left_dir, name)
    occlusion = os.path.join(occlusions, name)
    entries.append(
        Entry(name=f"FlyingThings3D_subset/{os.path.basename(folder)}/{stem}",
              left=left,
              right=_require_file(os.path.join(images, "right", name), f"Left image {left}"),
              disparity=_require_file(os.path.join(folder, "disparity", "left", stem + ".pfm"),
                                      f"Left image {left}"),
              nocc=occlusion if os.path.isfile(occlusion) else None,
              nocc_kind="occlusion_map"))
  return entries, f"FlyingThings3D_subset {split} ({pass_name})"


def _kitti(config, split):
  left_name, right_name, occ_name, noc_name, count, val_ids = _KITTI[config.name]
  check_choice(config.kitti_gt, ("occ", "noc"), "data.kitti_gt")
  year = config.name[-4:]
  folder = _require_dir(os.path.join(config.root, "testing" if split == "test" else "training"),
                        f"KITTI {year}")
  left_dir = _require_dir(os.path.join(folder, left_name), f"KITTI {year} left images")
  ids = [f[:6] for f in _files(left_dir, (".png",)) if re.fullmatch(r"\d{6}_10\.png", f)]
  if split != "test" and len(ids) != count:
    logging.warning("KITTI %s: %d training pairs in %s, the benchmark has %d", year, len(ids),
                    left_dir, count)
  if split == "val":
    missing = sorted(set(val_ids) - set(ids))
    if missing:
      raise FileNotFoundError(f"KITTI {year} validation images missing: expected " +
                              ", ".join(os.path.join(left_dir, f"{i}_10.png") for i in missing))
    ids = list(val_ids)
  elif split == "train" and config.kitti_val_holdout:
    ids = [i for i in ids if i not in val_ids]
  entries = []
  for i in ids:
    left = os.path.join(left_dir, f"{i}_10.png")
    has_gt = split != "test"
    entries.append(
        Entry(name=f"kitti{year}/{i}_10",
              left=left,
              right=_require_file(os.path.join(folder, right_name, f"{i}_10.png"),
                                  f"Left image {left}"),
              disparity=_require_file(
                  os.path.join(folder, occ_name if config.kitti_gt == "occ" else noc_name,
                               f"{i}_10.png"), f"Left image {left}") if has_gt else None,
              nocc=_require_file(os.path.join(folder, noc_name, f"{i}_10.png"),
                                 f"Left image {left}") if has_gt else None,
              nocc_kind="kitti_noc"))
  return entries, f"KITTI {year} {split} ({config.kitti_gt} ground truth)"


def _scene_dirs(folder, required_file):
  """Sorted subdirectories of folder that hold required_file."""
  return sorted(
      d for d in os.listdir(folder) if os.path.isfile(os.path.join(folder, d, required_file)))


def _middlebury(config, split):
  resolution = config.middlebury_resolution
  check_choice(resolution, _MIDDLEBURY_RESOLUTIONS, "data.middlebury_resolution")
  if resolution == "full":
    if split == "test":
      raise ValueError(
          "data.middlebury_resolution='full' has no test split; use Q, H or F for MiddEval3 test")
    folder = config.root
    scenes = [s for s in _scene_dirs(folder, "im0.png") if s.endswith("-perfect")]
    gt_name, mask_name = "disp0.pfm", None
  else:
    part = ("test" if split == "test" else "training") + resolution
    folder = _first_dir(
        [os.path.join(config.root, part),
         os.path.join(config.root, "MiddEval3", part)], f"Middlebury {part}")
    scenes = _scene_dirs(folder, "im0.png")
    gt_name, mask_name = "disp0GT.pfm", "mask0nocc.png"
  entries = []
  for scene in scenes:
    directory = os.path.join(folder, scene)
    left = os.path.join(directory, "im0.png")
    has_gt = split != "test"
    entries.append(
        Entry(name=f"middlebury{resolution}/{scene}",
              left=left,
              right=_require_file(os.path.join(directory, "im1.png"), f"Left image {left}"),
              disparity=_require_file(os.path.join(directory, gt_name), f"Left image {left}")
              if has_gt else None,
              nocc=_require_file(os.path.join(directory, mask_name), f"Left image {left}")
              if has_gt and mask_name else None,
              nocc_kind="mask0nocc",
              calib=_require_file(os.path.join(directory, "calib.txt"), f"Left image {left}")))
  if not entries:
    raise FileNotFoundError(f"Middlebury: no <scene>/im0.png under {folder}")
  return entries, f"Middlebury {resolution} {split}"


def _eth3d(config, split):
  folder = _require_dir(
      os.path.join(config.root, "two_view_test" if split == "test" else "two_view_training"),
      "ETH3D two-view")
  has_gt = split != "test"
  gt_folder = _require_dir(os.path.join(config.root, "two_view_training_gt"),
                           "ETH3D ground truth") if has_gt else None
  entries = []
  for scene in _scene_dirs(folder, "im0.png"):
    left = os.path.join(folder, scene, "im0.png")
    entries.append(
        Entry(name=f"eth3d/{scene}",
              left=left,
              right=_require_file(os.path.join(folder, scene, "im1.png"), f"Left image {left}"),
              disparity=_require_file(os.path.join(gt_folder, scene, "disp0GT.pfm"),
                                      f"Left image {left}") if has_gt else None,
              nocc=_require_file(os.path.join(gt_folder, scene, "mask0nocc.png"),
                                 f"Left image {left}") if has_gt else None,
              nocc_kind="mask0nocc",
              calib=_require_file(os.path.join(folder, scene, "calib.txt"), f"Left image {left}")))
  if not entries:
    raise FileNotFoundError(f"ETH3D: no <scene>/im0.png under {folder}")
  return entries, f"ETH3D {split}"


def _with_any_extension(directory, stem, extensions):
  for ext in extensions:
    for candidate in (stem + ext, stem + ext.upper()):
      if os.path.isfile(os.path.join(directory, candidate)):
        return os.path.join(directory, candidate)
  return None


def _folder(config, split):
  base = os.path.join(config.root, split) if os.path.isdir(os.path.join(config.root, split,
                                                                        "left")) else config.root
  left_dir = _require_dir(os.path.join(base, "left"), "Folder dataset left images")
  right_dir = _require_dir(os.path.join(base, "right"), "Folder dataset right images")
  disparity_dir = os.path.join(base, "disparity")
  has_gt = os.path.isdir(disparity_dir)
  entries = []
  for name in _files(left_dir, _IMAGE_EXTENSIONS):
    stem, left = os.path.splitext(name)[0], os.path.join(left_dir, name)
    right = _with_any_extension(right_dir, stem, _IMAGE_EXTENSIONS)
    if right is None:
      raise FileNotFoundError(
          f"Left image {left} has no counterpart: expected {os.path.join(right_dir, stem)}"
          f"{{{','.join(_IMAGE_EXTENSIONS)}}}")
    disparity = _with_any_extension(disparity_dir, stem, _DISPARITY_EXTENSIONS) if has_gt else None
    if has_gt and disparity is None:
      raise FileNotFoundError(
          f"Left image {left} has no disparity: expected {os.path.join(disparity_dir, stem)}"
          f"{{{','.join(_DISPARITY_EXTENSIONS)}}}")
    entries.append(Entry(name=stem, left=left, right=right, disparity=disparity))
  return entries, f"folder {base}"


def check_choice(value, choices, field):
  if value not in choices:
    raise ValueError(f"{field} = {value!r}; expected one of {', '.join(map(repr, choices))}")


FINDERS = {
    "sceneflow": _sceneflow,
    "flyingthings_subset": _flyingthings_subset,
    "kitti2015": _kitti,
    "kitti2012": _kitti,
    "middlebury": _middlebury,
    "eth3d": _eth3d,
    "folder": _folder,
}
