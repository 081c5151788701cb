"""Tests for srh_jax.checkpoints.pytorch.

A synthetic state_dict with exactly the release's keys and shapes (the reference list) and
random values is converted; the tree must be SRHNet's, and single layers (conv, transposed
conv, BatchNorm in inference mode, ConvGRU cell, head) applied with the converted weights
must match the same layers built in PyTorch from the original weights. The whole network
against the release is tests/test_release_parity.py; reading and writing .pth files and the
conversion's command line are tests/test_checkpoints.py.
"""


import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from srh_jax.checkpoints import pytorch
from srh_jax.models import aggregation
from srh_jax.models import convgru
from srh_jax.models import features
from srh_jax.models import layers
from srh_jax.models import srhnet



def _random_state_dict(seed=0):
  """numpy state_dict with the release's keys ('module.' prefixed) and shapes."""
  rng = np.random.default_rng(seed)
  state_dict = {}
  for key, shape in pytorch.reference_shapes().items():
    if key.endswith("num_batches_tracked"):
      value = np.array(1000, np.int64)
    elif key.endswith("running_var"):
      value = rng.uniform(0.5, 2.0, shape).astype(np.float32)
    else:
      value = rng.standard_normal(shape).astype(np.float32)
    state_dict["module." + key] = value
  return state_dict


@pytest.fixture(scope="module")
def converted():
  state_dict = _random_state_dict()
  variables, dropped = pytorch.convert_state_dict(state_dict)
  return state_dict, variables, dropped


def test_reference_list_holds_the_release_s_parameters():
  # docs/architecture.md: 4,700,514 parameters, the unused modules included; BatchNorm's
  # running statistics and counters are buffers.
  buffers = ("running_mean", "running_var", "num_batches_tracked")
  shapes = pytorch.reference_shapes()
  assert sum(int(np.prod(s)) for k, s in shapes.items() if not k.endswith(buffers)) == 4_700_514


def test_tree_is_srhnets(converted):
  _, variables, dropped = converted
  image = jax.ShapeDtypeStruct((1, 256, 256, 3), jnp.float32)
  expected = jax.eval_shape(srhnet.SRHNet().init, jax.random.key(0), image, image)
  assert jax.tree.structure(variables) == jax.tree.structure(expected)
  assert jax.tree.map(np.shape, variables) == jax.tree.map(lambda s: s.shape, expected)
  # The release's counts (docs/architecture.md): used parameters, and the two unused modules.
  assert sum(v.size for v in jax.tree.leaves(variables["params"])) == 4_641_938
  assert dropped == {"conv_start": 5_136, "gru_f.conv_start": 53_440}


def test_prefix_and_batch_counters_are_optional(converted):
  state_dict, variables, _ = converted
  bare = {k[len("module."):]: v for k, v in state_dict.items()
          if not k.endswith("num_batches_tracked")}
  again, _ = pytorch.convert_state_dict(bare)
  jax.tree.map(np.testing.assert_array_equal, again, variables)


def test_mismatches_are_listed(converted):
  state_dict = dict(converted[0])
  del state_dict["module.gru_f.gru2b.gn.bias"]
  del state_dict["module.feature.layer4.2.conv2.0.weight"]
  state_dict["module.gru_f.extra.weight"] = np.zeros(3, np.float32)
  state_dict["module.feature.lastconv.2.weight"] = np.zeros((32, 128, 3, 3), np.float32)
  with pytest.raises(pytorch.CheckpointMismatchError) as error:
    pytorch.convert_state_dict(state_dict)
  message = str(error.value)
  for expected in ("2 missing keys", "gru_f.gru2b.gn.bias", "feature.layer4.2.conv2.0.weight",
                   "1 unknown keys", "gru_f.extra.weight", "1 shape mismatches",
                   "feature.lastconv.2.weight: expected (32, 128, 1, 1), got (32, 128, 3, 3)"):
    assert expected in message


# Single layers against PyTorch.


def _close(actual, expected):
  """Agreement to ~1e-5 relative to the output's scale."""
  expected = np.asarray(expected)
  np.testing.assert_allclose(np.asarray(actual), expected, rtol=1e-5,
                             atol=1e-5 * np.abs(expected).max())


@pytest.fixture(scope="module")
def torch_side(converted):
  torch = pytest.importorskip("torch")
  state_dict = {k[len("module."):]: torch.from_numpy(np.array(v))
                for k, v in converted[0].items()}

  def load(module, prefix):
    """Loads the release's weights under prefix into a PyTorch module, strictly."""
    module.load_state_dict({k[len(prefix):]: v for k, v in state_dict.items()
                            if k.startswith(prefix)})
    return module.eval()

  return torch, load


def _nchw(x):
  return np.ascontiguousarray(x.transpose(0, 3, 1, 2))


def _nhwc(x):
  return x.detach().numpy().transpose(0, 2, 3, 1)


def test_conv(converted, torch_side):
  torch, load = torch_side
  conv = load(torch.nn.Conv2d(32, 48, 3, 2, 1, bias=False), "gru_f.conv1a.conv.")
  x = np.random.default_rng(1).standard_normal((2, 16, 20, 32)).astype(np.float32)
  params = converted[1]["params"]["aggregator"]["conv1a"]["conv"]
  ours = layers.Conv(48, (3, 3), 2, 1).apply({"params": params}, x)
  with torch.no_grad():
    _close(ours, _nhwc(conv(torch.from_numpy(_nchw(x)))))


def test_transposed_conv(converted, torch_side):
  torch, load = torch_side
  deconv = load(torch.nn.ConvTranspose2d(64, 48, 4, 2, 1, bias=False), "gru_f.deconv2.conv1.conv.")
  x = np.random.default_rng(2).standard_normal((2, 6, 7, 64)).astype(np.float32)
  params = converted[1]["params"]["aggregator"]["deconv2"]["conv1"]["deconv"]
  ours = layers.ConvTranspose(48).apply({"params": params}, x)
  assert ours.shape == (2, 12, 14, 48)
  with torch.no_grad():
    _close(ours, _nhwc(deconv(torch.from_numpy(_nchw(x)))))


def test_batchnorm_inference(converted, torch_side):
  torch, load = torch_side
  bn = load(torch.nn.BatchNorm2d(128), "feature.layer3.0.downsample.1.")
  x = np.random.default_rng(3).standard_normal((2, 5, 6, 128)).astype(np.float32) * 3 + 1
  variables = converted[1]
  ours = nn.BatchNorm(use_running_average=True, epsilon=1e-5).apply(
      {"params": variables["params"]["feature"]["layer3_0"]["downsample"]["bn"],
       "batch_stats": variables["batch_stats"]["feature"]["layer3_0"]["downsample"]["bn"]}, x)
  with torch.no_grad():
    _close(ours, _nhwc(bn(torch.from_numpy(_nchw(x)))))


def test_conv_bn_relu(converted, torch_side):
  torch, load = torch_side
  nn_ = torch.nn
  block = load(nn_.Sequential(nn_.Conv2d(3, 32, 3, 2, 1, bias=False), nn_.BatchNorm2d(32),
                              nn_.ReLU()), "feature.firstconv.0.")
  x = np.random.default_rng(4).standard_normal((2, 16, 18, 3)).astype(np.float32)
  variables = converted[1]
  ours = features.ConvBN(32, 3, 2).apply(
      {"params": variables["params"]["feature"]["firstconv_0"],
       "batch_stats": variables["batch_stats"]["feature"]["firstconv_0"]}, x, False)
  with torch.no_grad():
    _close(ours, _nhwc(block(torch.from_numpy(_nchw(x)))))


def _torch_gru(torch, cx, ch):
  """The release's ConvGRU cell written from docs/architecture.md: one GroupNorm applied three times."""

  class ConvGRUCell(torch.nn.Module):

    def __init__(self):
      super().__init__()
      self.ConvGates = torch.nn.Conv2d(cx + ch, 2 * ch, 3, padding=1)
      self.Conv_ct = torch.nn.Conv2d(cx + ch, ch, 3, padding=1)
      self.gn = torch.nn.GroupNorm(ch // 8, ch)

    def forward(self, x, h):
      reset, update = self.ConvGates(torch.cat([x, h], 1)).chunk(2, 1)
      reset, update = torch.sigmoid(self.gn(reset)), torch.sigmoid(self.gn(update))
      candidate = torch.tanh(self.gn(self.Conv_ct(torch.cat([x, reset * h], 1))))
      return update * h + (1 - update) * candidate

  return ConvGRUCell()


def test_convgru_cell(converted, torch_side):
  torch, load = torch_side
  cell = load(_torch_gru(torch, 48, 48), "gru_f.gru3a.")
  rng = np.random.default_rng(5)
  x = rng.standard_normal((2, 8, 10, 48)).astype(np.float32)
  h = np.tanh(rng.standard_normal((2, 8, 10, 48))).astype(np.float32)
  params = converted[1]["params"]["aggregator"]["gru3a"]
  ours = convgru.ConvGRU(48).apply({"params": params}, x, h)
  with torch.no_grad():
    _close(ours, _nhwc(cell(torch.from_numpy(_nchw(x)), torch.from_numpy(_nchw(h)))))


# Rows 9 and 16 of the aggregation step (docs/architecture.md): cov_prob1 is applied to rem1 (our head1, the first training output),
# cov_prob to g (our head2, the evaluation output). tests/test_release_parity.py checks the
# wiring through the whole network.
@pytest.mark.parametrize("release, ours", [("cov_prob1", "head1"), ("cov_prob", "head2")])
def test_heads(converted, torch_side, release, ours):
  torch, load = torch_side
  nn_ = torch.nn

  class BasicConv(nn_.Module):

    def __init__(self):
      super().__init__()
      self.conv = nn_.Conv2d(32, 8, 3, padding=1, bias=False)
      self.gn = nn_.GroupNorm(1, 8)

    def forward(self, x):
      return torch.relu(self.gn(self.conv(x)))

  head = load(nn_.Sequential(BasicConv(), nn_.Conv2d(8, 1, 3, padding=1)), f"gru_f.{release}.")
  x = np.random.default_rng(6).standard_normal((2, 8, 10, 32)).astype(np.float32)
  params = converted[1]["params"]["aggregator"][ours]
  out = aggregation.Head().apply({"params": params}, x)
  with torch.no_grad():
    _close(out, _nhwc(head(torch.from_numpy(_nchw(x))))[..., 0])
