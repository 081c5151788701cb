"""Tests for srh_jax.data.datasets on small trees written in the official layouts."""

import os

import cv2
import numpy as np
import pytest

from configs import default
from srh_jax.data import datasets
from srh_jax.data import readers
from srh_jax.data import synthetic

H, W = 8, 12


def _image(path, value, channels=3):
  os.makedirs(os.path.dirname(path), exist_ok=True)
  shape = (H, W, channels) if channels > 1 else (H, W)
  cv2.imwrite(str(path), np.full(shape, value, np.uint8))


def _pfm(path, value, invalid_corner=False):
  os.makedirs(os.path.dirname(path), exist_ok=True)
  disparity = np.full((H, W), value, np.float32)
  if invalid_corner:
    disparity[0, 0] = np.inf
  readers.write_pfm(path, disparity)


def _kitti_png(path, value):
  os.makedirs(os.path.dirname(path), exist_ok=True)
  valid = np.ones((H, W), bool)
  valid[0] = False
  readers.write_kitti_disparity(path, np.full((H, W), value), valid)


def _config(name, root, **fields):
  config = default.get_config().data
  config.name, config.root = name, str(root)
  config.update(fields)
  return config


def _sceneflow_tree(root):
  """FT3D TRAIN: 3 pairs, TEST: 2; Driving: 1; Monkaa: 2."""
  pairs = [
      ("FlyingThings3D", "TRAIN/A/0000", "0006"),
      ("FlyingThings3D", "TRAIN/A/0000", "0007"),
      ("FlyingThings3D", "TRAIN/B/0001", "0006"),
      ("FlyingThings3D", "TEST/A/0000", "0006"),
      ("FlyingThings3D", "TEST/C/0002", "0015"),
      ("Driving", "15mm_focallength/scene_forwards/fast", "0001"),
      ("Monkaa", "a_rain_of_stones_x2", "0000"),
      ("Monkaa", "eating_x2", "0003"),
  ]
  for i, (subset, folder, frame) in enumerate(pairs):
    for pass_name in ("cleanpass", "finalpass"):
      for side in ("left", "right"):
        _image(root / subset / f"frames_{pass_name}" / folder / side / f"{frame}.png", 10 * i)
    _pfm(root / subset / "disparity" / folder / "left" / f"{frame}.pfm", i + 0.5)


def test_sceneflow_splits_counts_and_contents(tmp_path):
  _sceneflow_tree(tmp_path)
  train = datasets.build(_config("sceneflow", tmp_path), "train")
  assert len(train) == 3 + 1 + 2
  names = [e.name for e in train.entries]
  assert names[0] == "FlyingThings3D/TRAIN/A/0000/0006"
  assert "Driving/15mm_focallength/scene_forwards/fast/0001" in names
  sample = train[names.index("Monkaa/eating_x2/0003")]
  assert sample["left"].shape == (H, W, 3) and sample["left"].dtype == np.uint8
  np.testing.assert_array_equal(sample["disparity"], 7.5)
  assert sample["valid"].all()
  assert "cleanpass" in train.entries[0].left

  test = datasets.build(_config("sceneflow", tmp_path), "test")
  assert len(test) == 2 and "finalpass" in test.entries[0].left
  val = datasets.build(_config("sceneflow", tmp_path, sceneflow_val_size=1), "val")
  assert len(val) == 1


def test_sceneflow_flattened_layout(tmp_path):
  _sceneflow_tree(tmp_path / "official")
  for subset in ("FlyingThings3D", "Driving", "Monkaa"):
    os.rename(tmp_path / "official" / subset / "frames_cleanpass",
              tmp_path / f"{subset.lower()}_frames_cleanpass")
    os.rename(tmp_path / "official" / subset / "disparity",
              tmp_path / f"{subset.lower()}_disparity")
  assert len(datasets.build(_config("sceneflow", tmp_path), "train")) == 6


def test_sceneflow_errors_name_the_expected_path(tmp_path):
  _sceneflow_tree(tmp_path)
  os.remove(tmp_path / "Monkaa/frames_cleanpass/eating_x2/right/0003.png")
  with pytest.raises(FileNotFoundError,
                     match=r"eating_x2/left/0003.png has no counterpart: expected the file "
                     r".*Monkaa/frames_cleanpass/eating_x2/right/0003.png"):
    datasets.build(_config("sceneflow", tmp_path), "train")
  os.remove(tmp_path / "FlyingThings3D/disparity/TEST/A/0000/left/0006.pfm")
  with pytest.raises(FileNotFoundError,
                     match=r"expected the file .*disparity/TEST/A/0000/left/0006.pfm"):
    datasets.build(_config("sceneflow", tmp_path), "test")
  empty = tmp_path / "empty"
  empty.mkdir()
  with pytest.raises(
      FileNotFoundError,
      match=r"expected one of the directories .*empty/FlyingThings3D/frames_cleanpass"):
    datasets.build(_config("sceneflow", empty), "train")


def test_flyingthings_subset_with_occlusion_masks(tmp_path):
  base = tmp_path / "FlyingThings3D_subset"
  for split, count in (("train", 3), ("val", 2)):
    for i in range(count):
      name = f"{i:07d}"
      for side in ("left", "right"):
        _image(base / split / "image_clean" / side / f"{name}.png", i)
      _pfm(base / split / "disparity" / "left" / f"{name}.pfm", 4.0)
      occlusion = np.zeros((H, W), np.uint8)
      occlusion[:, :3] = 255
      os.makedirs(base / split / "disparity_occlusions" / "left", exist_ok=True)
      cv2.imwrite(str(base / split / "disparity_occlusions" / "left" / f"{name}.png"), occlusion)
  train = datasets.build(_config("flyingthings_subset", tmp_path, sceneflow_pass="cleanpass"),
                         "train")
  assert len(train) == 3
  sample = train[1]
  assert sample["name"] == "FlyingThings3D_subset/train/0000001"
  assert not sample["nocc"][:, :3].any() and sample["nocc"][:, 3:].all()
  val = datasets.build(_config("flyingthings_subset", tmp_path, sceneflow_eval_pass="cleanpass"),
                       "val")
  assert len(val) == 2
  with pytest.raises(FileNotFoundError, match="image_final"):
    datasets.build(_config("flyingthings_subset", tmp_path), "val")  # final pass not written


_KITTI_LAYOUT = {
    2015: ("image_2", "image_3", "disp_occ_0", "disp_noc_0", 200),
    2012: ("colored_0", "colored_1", "disp_occ", "disp_noc", 194),
}


def _kitti_tree(root, year):
  left, right, occ, noc, count = _KITTI_LAYOUT[year]
  for i in range(count):
    name = f"{i:06d}_10.png"
    _image(root / "training" / left / name, i)
    _image(root / "training" / right / name, i)
    _kitti_png(root / "training" / occ / name, 2.0)
    _kitti_png(root / "training" / noc / name, 2.0)
  for i in range(3):
    _image(root / "testing" / left / f"{i:06d}_10.png", i)
    _image(root / "testing" / right / f"{i:06d}_10.png", i)


def test_kitti2015_splits(tmp_path):
  _kitti_tree(tmp_path, 2015)
  val = datasets.build(_config("kitti2015", tmp_path), "val")
  expected_val = [
      "000001", "000006", "000026", "000038", "000043", "000049", "000067", "000081", "000089",
      "000109", "000122", "000129", "000132", "000141", "000152", "000159", "000171", "000179",
      "000184", "000187"
  ]
  assert [e.name for e in val.entries] == [f"kitti2015/{i}_10" for i in expected_val]
  train = datasets.build(_config("kitti2015", tmp_path), "train")
  assert len(train) == 180
  assert not {e.name for e in train.entries} & {e.name for e in val.entries}
  assert len(datasets.build(_config("kitti2015", tmp_path, kitti_val_holdout=False),
                            "train")) == 200
  sample = val[0]
  assert sample["name"] == "kitti2015/000001_10"
  np.testing.assert_array_equal(sample["disparity"][1:], 2.0)
  assert not sample["valid"][0].any() and sample["valid"][1:].all()
  np.testing.assert_array_equal(sample["nocc"], sample["valid"])
  test = datasets.build(_config("kitti2015", tmp_path), "test")
  assert len(test) == 3 and not test[0]["valid"].any()
  assert "disp_noc_0" in datasets.build(_config("kitti2015", tmp_path, kitti_gt="noc"),
                                        "val").entries[0].disparity
  with pytest.raises(ValueError, match="data.kitti_gt = 'all'"):
    datasets.build(_config("kitti2015", tmp_path, kitti_gt="all"), "val")


def test_kitti2012_splits_and_missing_validation_image(tmp_path):
  _kitti_tree(tmp_path, 2012)
  val = datasets.build(_config("kitti2012", tmp_path), "val")
  assert [e.name[-9:-3] for e in val.entries] == [f"{i:06d}" for i in range(180, 194)]
  assert len(datasets.build(_config("kitti2012", tmp_path), "train")) == 180
  os.remove(tmp_path / "training" / "colored_0" / "000185_10.png")
  with pytest.raises(FileNotFoundError,
                     match=r"validation images missing: expected .*colored_0/000185_10.png"):
    datasets.build(_config("kitti2012", tmp_path), "val")
  os.remove(tmp_path / "training" / "colored_1" / "000003_10.png")
  with pytest.raises(
      FileNotFoundError,
      match=r"colored_0/000003_10.png has no counterpart: .*colored_1/000003_10.png"):
    datasets.build(_config("kitti2012", tmp_path), "train")


def _calib(path, ndisp):
  path.write_text(
      f"cam0=[1000.5 0 6; 0 1000.5 4; 0 0 1]\ncam1=[1000.5 0 7; 0 1000.5 4; 0 0 1]\n"
      f"doffs=1.25\nbaseline=176.2\nwidth={W}\nheight={H}\nndisp={ndisp}\nvmin=1\nvmax=20\n")


def _gt_scene(directory, gt_directory, grey=False):
  _image(directory / "im0.png", 50, channels=1 if grey else 3)
  _image(directory / "im1.png", 60, channels=1 if grey else 3)
  _calib(directory / "calib.txt", 64)
  _pfm(gt_directory / "disp0GT.pfm", 3.0, invalid_corner=True)
  mask = np.full((H, W), 255, np.uint8)
  mask[:, -2:] = 128
  mask[0, 0] = 0
  cv2.imwrite(str(gt_directory / "mask0nocc.png"), mask)


def test_middlebury_calib_and_masks(tmp_path):
  for scene in ("Adirondack", "Jadeplant"):
    directory = tmp_path / "MiddEval3" / "trainingQ" / scene
    _gt_scene(directory, directory)
  dataset = datasets.build(_config("middlebury", tmp_path, middlebury_resolution="Q"), "val")
  assert [e.name for e in dataset.entries] == ["middleburyQ/Adirondack", "middleburyQ/Jadeplant"]
  sample = dataset[0]
  assert sample["ndisp"] == 64 and sample["focal_length"] == 1000.5
  assert sample["baseline"] == 176.2 and sample["doffs"] == 1.25
  assert not sample["valid"][0, 0] and sample["valid"].sum() == H * W - 1
  assert not sample["nocc"][:, -2:].any() and sample["nocc"][1:, :-2].all()
  with pytest.raises(FileNotFoundError, match="trainingH"):
    datasets.build(_config("middlebury", tmp_path, middlebury_resolution="H"), "val")


def test_middlebury_full_size_2014_layout(tmp_path):
  for scene in ("Backpack-perfect", "Backpack-imperfect"):
    _image(tmp_path / scene / "im0.png", 1)
    _image(tmp_path / scene / "im1.png", 2)
    _calib(tmp_path / scene / "calib.txt", 32)
    _pfm(tmp_path / scene / "disp0.pfm", 5.0)
  dataset = datasets.build(_config("middlebury", tmp_path, middlebury_resolution="full"), "train")
  assert len(dataset) == 1
  assert dataset[0]["name"] == "middleburyfull/Backpack-perfect" and "nocc" not in dataset[0]


def test_eth3d_grey_images_and_separate_ground_truth(tmp_path):
  for scene in ("delivery_area_1l", "electro_1l", "facade_1s"):
    directory = tmp_path / "two_view_training" / scene
    gt_directory = tmp_path / "two_view_training_gt" / scene
    os.makedirs(gt_directory)
    _gt_scene(directory, gt_directory, grey=True)
  dataset = datasets.build(_config("eth3d", tmp_path), "train")
  assert len(dataset) == 3
  sample = dataset[2]
  assert sample["left"].shape == (H, W, 3) and (sample["left"] == 50).all()
  assert sample["ndisp"] == 64
  os.remove(tmp_path / "two_view_training_gt" / "electro_1l" / "disp0GT.pfm")
  with pytest.raises(FileNotFoundError, match=r"two_view_training_gt/electro_1l/disp0GT.pfm"):
    datasets.build(_config("eth3d", tmp_path), "train")


def test_folder_dataset_with_and_without_disparity(tmp_path):
  for name in ("a", "b"):
    _image(tmp_path / "left" / f"{name}.png", 1)
    _image(tmp_path / "right" / f"{name}.jpg", 2)
  dataset = datasets.build(_config("folder", tmp_path), "test")
  assert [e.name for e in dataset.entries] == ["a", "b"] and not dataset[0]["valid"].any()
  os.makedirs(tmp_path / "disparity")
  np.save(tmp_path / "disparity" / "a.npy", np.full((H, W), 1.5, np.float32))
  with pytest.raises(
      FileNotFoundError,
      match=r"left/b.png has no disparity: expected .*disparity/b\{.pfm,.png,.npy\}"):
    datasets.build(_config("folder", tmp_path), "test")
  np.save(tmp_path / "disparity" / "b.npy", np.full((H, W), 2.5, np.float32))
  np.testing.assert_array_equal(
      datasets.build(_config("folder", tmp_path), "test")[1]["disparity"], 2.5)
  os.remove(tmp_path / "right" / "a.jpg")
  with pytest.raises(FileNotFoundError,
                     match=r"left/a.png has no counterpart: expected .*right/a\{.png,.jpg,.jpeg\}"):
    datasets.build(_config("folder", tmp_path), "test")


def test_mismatched_sizes_are_reported(tmp_path):
  _image(tmp_path / "left" / "a.png", 1)
  os.makedirs(tmp_path / "right")
  cv2.imwrite(str(tmp_path / "right" / "a.png"), np.zeros((H + 1, W, 3), np.uint8))
  with pytest.raises(readers.FormatError,
                     match=r"left/a.png is \(8, 12\) but .*right/a.png is \(9, 12\)"):
    datasets.build(_config("folder", tmp_path), "train")[0]


def test_synthetic_build_and_split_seeds():
  config = _config("synthetic",
                   "",
                   synthetic_length=5,
                   synthetic_val_length=2,
                   synthetic_height=32,
                   synthetic_width=48,
                   synthetic_max_disp=16)
  train, val = datasets.build(config, "train"), datasets.build(config, "val")
  assert len(train) == 5 and len(val) == 2
  assert train[0]["left"].shape == (32, 48, 3)
  assert not np.array_equal(train[0]["left"], val[0]["left"])


def test_synthetic_out_of_style_split():
  config = _config("synthetic",
                   "",
                   synthetic_val_length=2,
                   synthetic_height=32,
                   synthetic_width=48,
                   synthetic_max_disp=16)
  val_ood = datasets.build(config, "val_ood")
  assert len(val_ood) == 2
  # The held-out style, at its own seed (synthetic_seed + 3).
  expected = synthetic.generate(config.synthetic_seed + 3, 1, 32, 48, 16, style="out_of_style")
  np.testing.assert_array_equal(val_ood[1]["left"], expected["left"])
  np.testing.assert_array_equal(val_ood[1]["disparity"], expected["disparity"])
  with pytest.raises(ValueError, match="split 'val_ood' exists for data.name = 'synthetic' only"):
    datasets.build(_config("kitti2015", "/nowhere"), "val_ood")


def test_synthetic_detail_split_and_generator_options():
  config = _config("synthetic",
                   "",
                   synthetic_length=2,
                   synthetic_val_length=2,
                   synthetic_height=32,
                   synthetic_width=48,
                   synthetic_max_disp=16)
  # The real-scene-structure split, in its own style at its own seed (synthetic_seed + 4).
  expected = synthetic.generate(config.synthetic_seed + 4, 1, 32, 48, 16, style="detail")
  np.testing.assert_array_equal(datasets.build(config, "val_detail")[1]["left"], expected["left"])
  assert "val_detail" in datasets.SYNTHETIC_SPLITS
  with pytest.raises(ValueError, match="split 'val_detail' exists for data.name = 'synthetic'"):
    datasets.build(_config("kitti2015", "/nowhere"), "val_detail")
  # The default options are the original scenes.
  np.testing.assert_array_equal(datasets.build(config, "train")[0]["left"],
                                synthetic.generate(config.synthetic_seed, 0, 32, 48, 16)["left"])
  # The options change the training style's splits, not the held-out ones.
  config.synthetic_small_objects, config.synthetic_occluders = 5, 0.5
  options = dict(small_objects=5, scale_jitter=0.0, relief=0.0, occluders=0.5)
  np.testing.assert_array_equal(
      datasets.build(config, "val")[1]["disparity"],
      synthetic.generate(config.synthetic_seed + 1, 1, 32, 48, 16, **options)["disparity"])
  np.testing.assert_array_equal(datasets.build(config, "val_detail")[1]["left"], expected["left"])
  np.testing.assert_array_equal(
      datasets.build(config, "val_ood")[0]["left"],
      synthetic.generate(config.synthetic_seed + 3, 0, 32, 48, 16, style="out_of_style")["left"])


def test_synthetic_photometry_switch():
  config = _config("synthetic",
                   "",
                   synthetic_val_length=1,
                   synthetic_height=32,
                   synthetic_width=48,
                   synthetic_max_disp=16,
                   synthetic_photometry=False)
  sample = datasets.build(config, "val")[0]
  expected = synthetic.generate(config.synthetic_seed + 1, 0, 32, 48, 16,
                                photometry_effects=False)
  np.testing.assert_array_equal(sample["right"], expected["right"])


def test_config_errors(tmp_path):
  with pytest.raises(ValueError, match="data.root is empty"):
    datasets.build(_config("kitti2015", ""), "train")
  with pytest.raises(FileNotFoundError, match=r"data.root = '.*nowhere' does not exist"):
    datasets.build(_config("kitti2015", tmp_path / "nowhere"), "train")
  with pytest.raises(ValueError, match="data.name = 'kitty'; expected one of"):
    datasets.build(_config("kitty", tmp_path), "train")
  with pytest.raises(ValueError, match="split = 'training'"):
    datasets.build(_config("synthetic", ""), "training")
  with pytest.raises(FileNotFoundError, match=r"KITTI 2015: expected the directory .*training"):
    datasets.build(_config("kitti2015", tmp_path), "train")


def test_default_config_fields():
  config = default.get_config().data
  for field in ("name", "root", "sceneflow_pass", "kitti_gt", "middlebury_resolution",
                "synthetic_height", "augment"):
    assert field in config
  for switch in ("photometric", "scaling", "occlusion"):
    assert not config.augment[switch]  # the release's random crop only
