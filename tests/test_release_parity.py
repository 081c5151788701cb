"""Whole-network parity: converted release weights give the release's disparities and gradients.

srh_jax/checkpoints/release_torch.py is the released network in PyTorch, written from
docs/architecture.md with the release's state_dict keys. It is loaded strictly with a random state_dict (BatchNorm
statistics and affines random too), which `pytorch.convert_state_dict` converts;
then both networks run on the same inputs, at the smallest sizes the model takes:
- evaluation, through `srh_jax.predict` at 256x304 (no padding needed);
- `srh_jax.predict` at 250x301 against the release's test-time recipe: float64 numpy
  standardisation, zeros on top and left up to a multiple of 16, the crop back; on a
  uniform-noise pair and a bright low-contrast pair (mean 230, std 0.46), where float32
  statistics (the old `standardize`) moved the disparity by 0.08 px;
- training (batch statistics, the training config's model): both heads, the 0.4 / 1.2
  smooth-L1 loss over 0 < gt < D and its gradient with respect to every parameter.
Disparities must agree within 0.01 px, gradients within float32 noise. A swapped head
import is off by over 10 px here.
"""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

# pylint: disable=wrong-import-position
import jax

import srh_jax
from configs import default
from srh_jax.checkpoints import pytorch
from srh_jax.checkpoints import release_torch
from srh_jax.models import srhnet

MAX_DISP = 32
TOLERANCE_PX = 0.01
# The release's loss weights (docs/architecture.md, Training), written out here rather than read from the
# config under test.
RELEASE_LOSS_WEIGHTS = (0.4, 1.2)

pytestmark = pytest.mark.usefixtures("level_0_compiles")


@pytest.fixture(scope="module")
def release():
  """(the PyTorch model loaded strictly, its state_dict, our converted variables)."""
  torch.manual_seed(0)
  model = release_torch.ReleaseSRHNet(MAX_DISP)
  state_dict = release_torch.random_state_dict(model, seed=0)
  model.load_state_dict(state_dict, strict=True)
  variables, _ = pytorch.convert_state_dict(state_dict)
  return model, state_dict, variables


def test_release_module_has_the_release_keys(release):
  model = release[0]
  expected = pytorch.reference_shapes()
  assert {k: tuple(v.shape) for k, v in model.state_dict().items()} == expected


def _pair(kind, height, width, seed):
  rng = np.random.default_rng(seed)
  shape = (2, height, width, 3)
  if kind == "uniform":
    return rng.integers(0, 256, shape, dtype=np.uint8)
  # Bright and nearly flat: float32 sums get the mean wrong by a visible part of the std.
  return np.where(rng.random(shape) < 0.3, 231, 230).astype(np.uint8)


def _check_disparity(ours, reference):
  error = np.abs(np.asarray(ours, np.float64) - reference)
  # Random weights could give every pixel about D/2 and hide errors; these do not.
  assert reference.std() > 1.0
  assert error.max() < TOLERANCE_PX, (error.max(), error.mean())


def test_evaluation_matches_release(release):
  model, _, variables = release
  left, right = _pair("uniform", 256, 304, seed=1)
  _check_disparity(srh_jax.predict(variables, left, right, max_disp=MAX_DISP),
                   release_torch.predict(model, left, right))


@pytest.mark.parametrize("kind", ["uniform", "low_contrast"])
def test_predict_odd_size_matches_release_padding(release, kind):
  model, _, variables = release
  left, right = _pair(kind, 250, 301, seed=2)
  _check_disparity(srh_jax.predict(variables, left, right, max_disp=MAX_DISP),
                   release_torch.predict(model, left, right))


@pytest.fixture(scope="module")
def training(release):
  """(ours, theirs): loss, both heads' disparities and the gradients of one training pass."""
  model, state_dict, variables = release
  rng = np.random.default_rng(3)
  # Batch 2: PyTorch's training BatchNorm refuses the 1x1 map of the 64-wide pooling branch
  # at batch 1 and 256 pixels.
  left, right = rng.standard_normal((2, 2, 256, 256, 3)).astype(np.float32)
  gt = rng.uniform(-4, MAX_DISP + 8, (2, 256, 256)).astype(np.float32)
  *theirs, grads = release_torch.training_pass(model, left, right, gt, RELEASE_LOSS_WEIGHTS)
  theirs.append(release_torch.gradients_in_our_layout(grads, state_dict))
  # The training configuration's model and loss weights.
  config = default.get_config()
  ours = release_torch.our_training_pass(srhnet.SRHNet(max_disp=MAX_DISP, **config.model),
                                         variables, left, right, gt, config.loss_weights)
  return ours, theirs


def test_training_heads_match_release(training):
  ours, theirs = training
  _check_disparity(ours[1], theirs[1])
  _check_disparity(ours[2], theirs[2])
  assert ours[0] == pytest.approx(theirs[0], rel=1e-5)


# The heads' output biases: a constant added to every disparity's cost cancels in the
# softmax, so their exact gradient is zero and each side's is rounding alone.
_ZERO_GRADIENT = ("head1", "head2")
# Float32 noise, as benchmarks/results/release_parity_256x256.md measured it at this test's
# sizes (other inputs): the release's own float32 gradient is off its float64 one by 3.5e-3
# relative L2 over all parameters and 6.2e-3 in the worst tensor, ours by 4.7e-3 and 1.0e-2;
# ours is off the release's float32 one by 4.8e-3 and 8.7e-3. A swapped head import gives
# 1.1 over all parameters.
GLOBAL_TOLERANCE = 2e-2
TENSOR_TOLERANCE = 5e-2


def test_training_gradient_matches_release(training):
  (*_, ours), (*_, theirs) = training
  flat_ours = dict(jax.tree_util.tree_leaves_with_path(ours))
  flat_theirs = dict(jax.tree_util.tree_leaves_with_path(theirs))
  norm = np.sqrt(sum(np.sum(np.square(g, dtype=np.float64)) for g in flat_theirs.values()))
  errors = {}
  for path, g in flat_theirs.items():
    name = jax.tree_util.keystr(path)
    if any(f"'{h}']['conv']['bias']" in name for h in _ZERO_GRADIENT):
      assert max(np.abs(g).max(), np.abs(flat_ours[path]).max()) < 1e-6 * norm, name
      continue
    errors[name] = np.linalg.norm(flat_ours[path] - g) / np.linalg.norm(g)
  total = np.sqrt(sum(np.sum(np.square(flat_ours[p] - g, dtype=np.float64))
                      for p, g in flat_theirs.items())) / norm
  worst = max(errors, key=errors.get)
  assert total < GLOBAL_TOLERANCE, total
  assert errors[worst] < TENSOR_TOLERANCE, (worst, errors[worst])
