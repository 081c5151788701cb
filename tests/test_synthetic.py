"""Tests for srh_jax.data.synthetic (and its layouts, textures, photometry): determinism, ranges,
stereo geometry of both views, the held-out style's sources."""

import dataclasses

import cv2
import numpy as np
import pytest

from srh_jax.data import synthetic
from srh_jax.data.synthetic import layouts
from srh_jax.data.synthetic import textures


def _warp_right_to_left(right, disparity):
  """Bilinear sample of right at (x - d, y): the left view as the right camera saw it."""
  height, width = disparity.shape
  map_x = np.arange(width, dtype=np.float32)[None, :] - disparity
  map_y = np.repeat(np.arange(height, dtype=np.float32)[:, None], width, axis=1)
  return cv2.remap(right.astype(np.float32),
                   map_x,
                   map_y,
                   cv2.INTER_LINEAR,
                   borderMode=cv2.BORDER_REPLICATE)


@pytest.mark.parametrize("style", synthetic.STYLES)
def test_deterministic_per_seed_index_and_style(style):
  a = synthetic.generate(3, 5, 48, 64, 32, style=style)
  b = synthetic.generate(3, 5, 48, 64, 32, style=style)
  for key in ("left", "right", "disparity", "valid", "nocc"):
    np.testing.assert_array_equal(a[key], b[key])
  assert a["name"] == b["name"]
  assert not np.array_equal(a["left"], synthetic.generate(3, 6, 48, 64, 32, style=style)["left"])
  assert not np.array_equal(a["left"], synthetic.generate(4, 5, 48, 64, 32, style=style)["left"])


def test_styles_differ_for_the_same_seed_and_index():
  a = synthetic.generate(3, 5, 48, 64, 32)
  b = synthetic.generate(3, 5, 48, 64, 32, style="out_of_style")
  assert not np.array_equal(a["disparity"], b["disparity"])
  assert a["name"] != b["name"]


@pytest.mark.parametrize("style", synthetic.STYLES)
@pytest.mark.parametrize("height, width, max_disp", [(37, 61, 16), (64, 96, 48), (96, 192, 96)])
def test_shapes_dtypes_and_disparity_range(style, height, width, max_disp):
  for index in range(3):
    sample = synthetic.generate(0, index, height, width, max_disp, style=style)
    assert sample["left"].shape == sample["right"].shape == (height, width, 3)
    assert sample["left"].dtype == sample["right"].dtype == np.uint8
    assert sample["disparity"].shape == (height, width) and sample["disparity"].dtype == np.float32
    assert sample["valid"].dtype == sample["nocc"].dtype == bool
    assert sample["valid"].all()
    assert sample["disparity"].min() >= 0 and sample["disparity"].max() < max_disp


def _uniform(ids):
  """bool (H, W): the pixel and its 8 neighbours show the same surface; False at the frame's
  border, beyond which a surface's edge may lie."""
  padded = np.pad(ids, 1, constant_values=-2)
  height, width = ids.shape
  return np.all([
      padded[1 + dy:1 + dy + height, 1 + dx:1 + dx + width] == ids
      for dy in (-1, 0, 1)
      for dx in (-1, 0, 1)
  ], axis=0)


@pytest.mark.parametrize("style", synthetic.STYLES)
def test_integer_mode_right_view_matches_left_exactly_on_non_occluded_pixels(style):
  height, width, max_disp = 80, 144, 48
  rows = np.arange(height)[:, None]
  for index in range(5):
    scene = synthetic.render(np.random.default_rng(index), layouts.LAYOUTS[style],
                             textures.STYLES[style], height, width, max_disp, integer=True)
    disparity = scene["disparity"]
    np.testing.assert_array_equal(disparity, np.round(disparity))
    x_right = np.arange(width)[None, :] - disparity.astype(int)
    at = np.clip(x_right, 0, width - 1)
    seen = (x_right >= 0) & (scene["layer_right"][rows, at] == scene["layer_left"])
    # Away from edges, where anti-aliasing blends in whatever lies behind in each view.
    interior = seen & _uniform(scene["layer_left"]) & _uniform(scene["layer_right"])[rows, at]
    assert interior.mean() > 0.25
    np.testing.assert_array_equal(scene["right"][rows, at][interior], scene["left"][interior])


def test_integer_mode_of_generate_has_integer_disparities():
  sample = synthetic.generate(7, 0, 48, 64, 32, integer_disparity=True)
  np.testing.assert_array_equal(sample["disparity"], np.round(sample["disparity"]))


@pytest.mark.parametrize("style", synthetic.STYLES)
def test_nocc_is_false_where_the_left_pixel_maps_outside_the_right_frame(style):
  for index in range(4):
    sample = synthetic.generate(1, index, 48, 80, 40, style=style)
    outside = np.arange(80)[None, :] - sample["disparity"] < 0
    assert outside.any()
    assert not sample["nocc"][outside].any()


def _assert_right_view_warps_to_left(sample):
  """The right view sampled at x - disparity is the left view on non-occluded pixels, and
  far closer to it than the right view unshifted."""
  left = sample["left"].astype(np.float32)
  # Keep pixels whose 3x3 neighbourhood is non-occluded: bilinear sampling mixes neighbours.
  inner = cv2.erode(sample["nocc"].astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
  error = np.abs(_warp_right_to_left(sample["right"], sample["disparity"]) - left)[inner]
  no_shift = np.abs(
      _warp_right_to_left(sample["right"], np.zeros_like(sample["disparity"])) - left)[inner]
  assert inner.mean() > 0.3
  assert np.median(error) < 2.0
  assert np.median(error) * 4 < np.median(no_shift)


def test_slanted_and_curved_surfaces_warp_close_to_left_view():
  _assert_right_view_warps_to_left(
      synthetic.generate(11, 0, 128, 256, 64, photometry_effects=False))


def test_the_two_views_agree_on_the_disparity_of_curved_surfaces():
  # Curved fields only, so that the right view's disparity comes from inverting a nonlinear map.
  curved = dataclasses.replace(layouts.LAYOUTS["train"],
                               fields=(("dome", 1.0), ("cylinder", 1.0), ("saddle", 1.0),
                                       ("wave", 1.0)))
  height, width, max_disp = 64, 128, 48
  for index in range(4):
    scene = synthetic.render(np.random.default_rng(index), curved, textures.STYLES["train"],
                             height, width, max_disp, integer=False)
    disparity, right_disparity = scene["disparity"], scene["disparity_right"]
    # The background covers every pixel of both views (no hole in either z-buffer).
    assert (scene["layer_left"] >= 0).all() and (scene["layer_right"] >= 0).all()
    x_right = np.arange(width)[None, :] - disparity
    rows = np.arange(height)[:, None]
    floor = np.floor(x_right).astype(int)
    inside = (floor >= 0) & (floor + 1 < width)
    floor = np.clip(floor, 0, width - 2)
    same = ((scene["layer_right"][rows, floor] == scene["layer_left"]) &
            (scene["layer_right"][rows, floor + 1] == scene["layer_left"]) & inside)
    assert same.mean() > 0.3
    fraction = x_right - floor
    seen = (right_disparity[rows, floor] * (1 - fraction) +
            right_disparity[rows, floor + 1] * fraction)
    # The surface point at left pixel x is seen at x - d in the right view with the same d, up
    # to interpolating a curved field between neighbouring pixels (largest at the kinks where a
    # field is clipped to the range); a misplaced right view would be off by up to |dD/dx| = 0.5
    # per pixel of misplacement.
    error = np.abs(seen[same] - disparity[same])
    assert np.median(error) < 0.005 and error.max() < 0.15, (np.median(error), error.max())


def test_right_view_coordinates_invert_a_linear_field():
  # D(x) = a + b x over canvas columns x0 .. x0 + w - 1: x_r = x - D = (1 - b) x - a, so the
  # column seen at x_r is x = (x_r + a) / (1 - b).
  a, b, x0, w = 5.0, 0.3, 10, 40
  xs = np.arange(x0, x0 + w, dtype=np.float64)
  disparity = np.repeat((a + b * xs)[None, :], 2, axis=0).astype(np.float32)
  u0, position, inside = synthetic.right_view_coordinates(disparity, x0, width=64)
  expected_first = int(np.ceil((1 - b) * x0 - a))
  assert u0 == expected_first
  columns = u0 + np.arange(position.shape[1])
  expected = (columns + a) / (1 - b) - x0
  np.testing.assert_allclose(position[0][inside[0]], expected[inside[0]], atol=1e-4)
  np.testing.assert_array_equal(inside[0], expected <= w - 1 + 1e-9)


def test_fit_field_bounds_the_slope_and_the_range():
  rng = np.random.default_rng(0)
  ys, xs = np.mgrid[0:20, 0:30].astype(np.float64)
  mask = np.zeros((20, 30), bool)
  mask[5:15, 5:25] = True
  # A steep ramp (slope 3 px/px) is scaled to slope MAX_DX; it then spans 0.5 * 29 = 14.5 px,
  # which fits [2, 40], so only an offset moves it to the target at variation 0.
  field = layouts.fit_field(3.0 * (xs - 10), mask, target=20.0, low=2.0, high=40.0)
  np.testing.assert_allclose(np.diff(field, axis=1), layouts.MAX_DX, atol=1e-5)
  np.testing.assert_allclose(field[:, 10], 20.0, atol=1e-5)
  # Random bumps never break the bounds.
  for _ in range(5):
    variation = rng.normal(0, 50, (20, 30))
    field = layouts.fit_field(variation, mask, target=rng.uniform(0, 60), low=0.5, high=31.5)
    assert np.abs(np.diff(field, axis=1)).max() <= layouts.MAX_DX + 1e-5
    assert field.min() >= 0.5 and field.max() <= 31.5


def test_disparity_histogram_covers_the_range():
  max_disp = 48
  for style in synthetic.STYLES:
    values = np.concatenate([
        synthetic.generate(5, i, 48, 96, max_disp, style=style,
                           photometry_effects=False)["disparity"].ravel() for i in range(20)
    ])
    counts, _ = np.histogram(values, bins=8, range=(0, max_disp))
    fractions = counts / counts.sum()
    # Every eighth of the range is represented and no band dominates.
    assert fractions.min() > 0.01, (style, fractions)
    assert fractions.max() < 0.6, (style, fractions)


@pytest.mark.parametrize("style", ["out_of_style", "detail"])
def test_held_out_styles_never_use_a_training_texture_source(monkeypatch, style):
  train, held_out = textures.STYLES["train"], textures.STYLES[style]
  train_sources = set(train.photos) | {name for name, _ in train.families}
  used = []
  original = textures.random_texture

  def recording(rng, style, height, width, scale=1.0):
    texture, source = original(rng, style, height, width, scale)
    used.append(source)
    return texture, source

  monkeypatch.setattr(textures, "random_texture", recording)
  for index in range(6):
    synthetic.generate(2, index, 48, 64, 32, style=style)
  assert used and not set(used) & train_sources
  allowed = set(held_out.photos) | {name for name, _ in held_out.families}
  assert set(used) <= allowed


def test_no_texture_source_is_stereo_data():
  # scikit-image bundles a Middlebury stereo pair (motorcycle_*): it must never be a source.
  for package, argument in textures.PHOTOS.values():
    assert "motorcycle" not in argument and "disp" not in argument


def test_every_photograph_loads_from_its_package_offline():
  for name in textures.PHOTOS:
    image = textures.photo(name)
    assert image.ndim == 3 and image.shape[-1] == 3 and min(image.shape[:2]) >= 150, name


def test_photographs_load_as_float32_once():
  image = textures.photo("astronaut")
  assert image.dtype == np.float32 and image.ndim == 3 and image.shape[-1] == 3
  assert 0 <= image.min() and image.max() <= 255 and image.max() > 200
  assert textures.photo("astronaut") is image
  # A pyramid level is the low-passed half-size image: its mean colour is the original's.
  half = textures.photo("astronaut", 1)
  assert half.shape == ((image.shape[0] + 1) // 2, (image.shape[1] + 1) // 2, 3)
  np.testing.assert_allclose(half.mean(axis=(0, 1)), image.mean(axis=(0, 1)), atol=1.0)
  with pytest.raises(ValueError, match="unknown photograph 'nope'"):
    textures.photo("nope")


def test_photometry_leaves_ground_truth_unchanged_and_differs_between_views():
  height, width = 64, 96
  rows = np.arange(height)[:, None]

  def mismatch(sample):
    """Mean |left - right warped by the ground truth| over non-occluded pixels."""
    x_right = np.arange(width)[None, :] - sample["disparity"].astype(int)
    warped = sample["right"][rows, np.clip(x_right, 0, width - 1)].astype(float)
    return np.abs(warped - sample["left"])[sample["nocc"]].mean()

  raised = 0
  for index in range(4):
    effects = synthetic.generate(2, index, height, width, 32, integer_disparity=True)
    clean = synthetic.generate(2, index, height, width, 32, integer_disparity=True,
                               photometry_effects=False)
    np.testing.assert_array_equal(effects["disparity"], clean["disparity"])
    np.testing.assert_array_equal(effects["nocc"], clean["nocc"])
    # Clean views differ only at anti-aliased edges; the camera effects differ everywhere.
    raised += mismatch(effects) > mismatch(clean) + 2.0
  # A few percent of pairs are clean by design; most are not.
  assert raised >= 3


def test_dataset_sequence():
  dataset = synthetic.SyntheticDataset(seed=1, length=3, height=32, width=48, max_disp=16,
                                       style="out_of_style")
  assert len(dataset) == 3
  np.testing.assert_array_equal(dataset[2]["left"],
                                synthetic.generate(1, 2, 32, 48, 16, style="out_of_style")["left"])
  np.testing.assert_array_equal(dataset[-1]["left"], dataset[2]["left"])
  with pytest.raises(IndexError, match="index 3 out of range for length 3"):
    dataset[3]


def test_bad_arguments():
  with pytest.raises(ValueError, match="height and width must be positive"):
    synthetic.generate(0, 0, 0, 32, 16)
  with pytest.raises(ValueError, match="max_disp must be at least"):
    synthetic.generate(0, 0, 32, 32, 2)
  with pytest.raises(ValueError, match="style = 'night'; expected one of"):
    synthetic.generate(0, 0, 32, 32, 16, style="night")
  with pytest.raises(ValueError, match="length must be positive"):
    synthetic.SyntheticDataset(0, 0, 32, 32, 16)


def _objects_only(**fields):
  """The training layout with no ground, wall or regular objects, plus the given fields."""
  return dataclasses.replace(layouts.LAYOUTS["train"], objects=(0, 1), ground_probability=0.0,
                             wall_probability=0.0, **fields)


def test_small_objects_are_small_and_as_many_as_asked():
  height, width, max_disp, mean = 96, 128, 32, 10
  layout = _objects_only(small_objects=mean)
  counts, areas = [], []
  for index in range(30):
    layers = layouts.random_layers(np.random.default_rng(index), layout, height, width,
                                   max_disp, integer=False)
    objects = layers[1:]  # after the background
    counts.append(len(objects))
    areas += [int(layer.mask.sum()) for layer in objects]
  # Uniform on 0 .. 2 * mean per scene (mean 10), less the few that fall off the canvas.
  assert 0.7 * mean < np.mean(counts) <= mean + 1.5 and max(counts) <= 2 * mean
  # Radius at most 8 * 1.5 = 12 px (a disc of at most ~450 px) or a 1-2 px twig of at most
  # 0.35 * 1.2 * 96 = 40 px; a regular object here is up to 0.3 * sqrt(96 * 128) * 1.5 = 50 px.
  assert max(areas) < 700 and np.median(areas) < 150
  # Without the option the same layout has the background only.
  assert len(layouts.random_layers(np.random.default_rng(0), _objects_only(), height, width,
                                   max_disp, integer=False)) == 1


def test_relief_varies_disparity_inside_flat_objects_within_the_slope_bound():
  # Planar fields only: without relief each object's field is its own best plane.
  height, width, max_disp = 96, 128, 48
  rough, smooth = [], []
  for relief, out in ((1.0, rough), (0.0, smooth)):
    layout = dataclasses.replace(layouts.LAYOUTS["train"], fields=(("plane", 1.0),),
                                 shapes=(("ellipse", 1.0), ("box", 1.0)), objects=(6, 7),
                                 ground_probability=0.0, relief=relief)
    for index in range(6):
      for layer in layouts.random_layers(np.random.default_rng(index), layout, height, width,
                                         max_disp, integer=False)[1:]:
        ys, xs = np.nonzero(layer.mask)
        if xs.size < 200:
          continue
        values = layer.disparity[ys, xs].astype(np.float64)
        design = np.stack([xs, ys, np.ones_like(xs)], 1).astype(np.float64)
        residual = values - design @ np.linalg.lstsq(design, values, rcond=None)[0]
        out.append(residual.std())
        assert np.abs(np.diff(layer.disparity, axis=1)).max() <= layouts.MAX_DX + 1e-5
  assert np.median(smooth) < 0.01  # planes (a few clipped at the range's ends)
  # Bumps of std 0.2-1.5 px (less where the slope bound scales them): well above float
  # rounding, below a pixel-scale step.
  assert 0.05 < np.median(rough) < 1.5, np.median(rough)


def test_relief_and_small_objects_keep_the_two_views_consistent():
  sample = synthetic.generate(11, 0, 128, 256, 64, photometry_effects=False, small_objects=20,
                              relief=1.0, scale_jitter=1.0)
  _assert_right_view_warps_to_left(sample)


def test_scale_jitter_shrinks_objects():
  height, width, max_disp = 96, 128, 32

  def median_area(scale_jitter):
    layout = dataclasses.replace(layouts.LAYOUTS["train"], shapes=(("ellipse", 1.0),),
                                 objects=(8, 9), ground_probability=0.0,
                                 scale_jitter=scale_jitter)
    areas, scales = [], []
    for index in range(25):
      layers = layouts.random_layers(np.random.default_rng(index), layout, height, width,
                                     max_disp, integer=False)
      scales.append(layers[0].scale)
      areas += [layer.mask.sum() for layer in layers[1:]]
    return np.median(areas), scales

  full, scales = median_area(0.0)
  assert set(scales) == {1.0}
  half, scales = median_area(1.0)
  assert 0.5 <= min(scales) and max(scales) < 1.0
  # Areas scale with the square of a log-uniform factor in [1/2, 1): about 0.5 on the median.
  assert 0.3 < half / full < 0.75, half / full


def test_occluders_hide_one_view_and_mark_what_they_hide_invalid():
  height, width, max_disp = 64, 96, 32
  rows = np.arange(height)[:, None]
  some_hidden = 0
  for index in range(6):
    options = dict(integer_disparity=True, photometry_effects=False)
    clear = synthetic.generate(3, index, height, width, max_disp, **options)
    covered = synthetic.generate(3, index, height, width, max_disp, occluders=1.0, **options)
    # The ground truth is the scene's, whatever covers a view.
    np.testing.assert_array_equal(covered["disparity"], clear["disparity"])
    assert clear["valid"].all()
    at = np.clip(np.arange(width)[None, :] - clear["disparity"].astype(int), 0, width - 1)
    changed_left = np.any(covered["left"] != clear["left"], axis=-1)
    changed_match = np.any(covered["right"][rows, at] != clear["right"][rows, at], axis=-1)
    changed_match &= np.arange(width)[None, :] - clear["disparity"] >= 0
    # Every pixel that a patch changed, in the left view or at its match, is invalid ...
    assert not covered["valid"][changed_left | changed_match].any()
    # ... and valid pixels see exactly the clear scene in both views.
    assert not (covered["nocc"] & ~clear["nocc"]).any()
    assert not (covered["nocc"] & ~covered["valid"]).any()
    hidden = ~covered["valid"]
    some_hidden += hidden.any()
    assert hidden.mean() < 0.5
  assert some_hidden >= 5  # 1-3 patches per pair; one may fall outside what is matched


def test_options_at_zero_are_the_original_scenes():
  for style in synthetic.STYLES:
    plain = synthetic.generate(5, 2, 48, 64, 32, style=style)
    zero = synthetic.generate(5, 2, 48, 64, 32, style=style, occluders=0.0)
    for key in ("left", "right", "disparity", "valid", "nocc"):
      np.testing.assert_array_equal(plain[key], zero[key])
  train = synthetic.generate(5, 2, 48, 64, 32, small_objects=0, scale_jitter=0.0, relief=0.0)
  np.testing.assert_array_equal(train["left"], synthetic.generate(5, 2, 48, 64, 32)["left"])
  with pytest.raises(ValueError, match="occluders is a probability"):
    synthetic.generate(0, 0, 32, 32, 16, occluders=1.5)


def test_detail_style_has_more_small_parts_than_train():
  def jumps(style):
    """Mean horizontal disparity jumps > 1 px per row."""
    counts = []
    for index in range(8):
      disparity = synthetic.generate(9, index, 96, 128, 32, style=style,
                                     photometry_effects=False)["disparity"]
      counts.append((np.abs(np.diff(disparity, axis=1)) > 1).sum(axis=1).mean())
    return np.mean(counts)

  assert jumps("detail") > 1.3 * jumps("train")
