"""The released SRH-Net as a PyTorch module, for the whole-network parity test.

Written from docs/architecture.md (the pipeline, the feature extractor, the ConvGRU cell and
the aggregation step's table, rows 1-16) with the module names of the release's state_dict
(srh_jax/checkpoints/reference/srhnet_pytorch_state_dict.txt), so `load_state_dict(strict=True)` takes a
release checkpoint's keys as they are. Not the release's code, and independent of
`srh_jax.checkpoints.pytorch`'s tables: the parity test converts this module's state_dict with
the converter and compares the two networks end to end.

  model = release_torch.ReleaseSRHNet(max_disp=48)
  model.load_state_dict(release_torch.random_state_dict(model), strict=True)
  disparity = release_torch.predict(model, left, right)  # uint8 (H, W, 3) pair -> (H, W)
  loss, d1, d2, grads = release_torch.training_pass(model, left, right, gt, (0.4, 1.2))

The release's two modules that its forward pass never calls (`conv_start`, `gru_f.conv_start`)
are here for the state_dict's sake and never called either. `our_training_pass` is the
same pass on our side. Used by tests/test_release_parity.py and benchmarks/release_parity.py.
"""

import copy

import jax
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from srh_jax.checkpoints import pytorch
from srh_jax.train import losses


def _convbn(in_channels, out_channels, kernel, stride=1, padding=1, dilation=1):
  """The feature extractor's convolution (docs/architecture.md): conv without bias, then BatchNorm (eps 1e-5).

  Keys: `0.weight` (the conv), `1.*` (the BatchNorm).
  """
  return nn.Sequential(
      nn.Conv2d(in_channels, out_channels, kernel, stride, padding, dilation, bias=False),
      nn.BatchNorm2d(out_channels, eps=1e-5, momentum=0.1))


class BasicBlock(nn.Module):
  """conv3x3-BN-ReLU, conv3x3-BN, plus the shortcut; no ReLU after the addition."""

  def __init__(self, in_channels, out_channels, stride, dilation, downsample):
    super().__init__()
    self.conv1 = nn.Sequential(_convbn(in_channels, out_channels, 3, stride, dilation, dilation),
                               nn.ReLU())
    self.conv2 = _convbn(out_channels, out_channels, 3, 1, dilation, dilation)
    # The 1x1 conv + BN shortcut where the stride or the width changes.
    self.downsample = nn.Sequential(
        nn.Conv2d(in_channels, out_channels, 1, stride, bias=False),
        nn.BatchNorm2d(out_channels)) if downsample else None

  def forward(self, x):
    shortcut = x if self.downsample is None else self.downsample(x)
    return self.conv2(self.conv1(x)) + shortcut


def _layer(blocks, in_channels, out_channels, stride=1, dilation=1):
  downsample = stride != 1 or in_channels != out_channels
  return nn.Sequential(*[
      BasicBlock(in_channels if b == 0 else out_channels, out_channels,
                 stride if b == 0 else 1, dilation, downsample and b == 0)
      for b in range(blocks)])


class FeatureExtraction(nn.Module):
  """PSMNet's features (docs/architecture.md): (B, 3, H, W) -> (B, 32, H/4, W/4)."""

  def __init__(self):
    super().__init__()
    self.firstconv = nn.Sequential(_convbn(3, 32, 3, 2), nn.ReLU(), _convbn(32, 32, 3), nn.ReLU(),
                                   _convbn(32, 32, 3), nn.ReLU())
    self.layer1 = _layer(3, 32, 32)
    self.layer2 = _layer(16, 32, 64, stride=2)
    self.layer3 = _layer(3, 64, 128)
    self.layer4 = _layer(3, 128, 128, dilation=2)
    # branch1 .. branch4 pool over windows of 64, 32, 16, 8 (kernel = stride).
    for j, size in enumerate((64, 32, 16, 8), 1):
      setattr(self, f"branch{j}", nn.Sequential(
          nn.AvgPool2d(size, size), _convbn(128, 32, 1, padding=0), nn.ReLU()))
    self.lastconv = nn.Sequential(_convbn(320, 128, 3), nn.ReLU(),
                                  nn.Conv2d(128, 32, 1, bias=False))

  def forward(self, x):
    raw = self.layer2(self.layer1(self.firstconv(x)))
    skip = self.layer4(self.layer3(raw))
    size = skip.shape[-2:]
    pooled = [F.interpolate(getattr(self, f"branch{j}")(skip), size, mode="bilinear",
                            align_corners=False) for j in (4, 3, 2, 1)]
    return self.lastconv(torch.cat([raw, skip] + pooled, 1))


class BasicConv(nn.Module):
  """conv (no bias) or 'deconv' (transposed conv) -> GroupNorm(out / 8) -> ReLU."""

  def __init__(self, in_channels, out_channels, kernel=3, stride=1, padding=1, deconv=False):
    super().__init__()
    conv = nn.ConvTranspose2d if deconv else nn.Conv2d
    self.conv = conv(in_channels, out_channels, kernel, stride, padding, bias=False)
    self.gn = nn.GroupNorm(out_channels // 8, out_channels, eps=1e-5)

  def forward(self, x):
    return F.relu(self.gn(self.conv(x)))


class Conv2x(nn.Module):
  """[3x3 s2 conv | 4x4 s2 transposed conv] -> GN -> ReLU, concat the skip, 3x3 conv 2b->b."""

  def __init__(self, in_channels, out_channels, deconv):
    super().__init__()
    self.conv1 = BasicConv(in_channels, out_channels, 4 if deconv else 3, 2, 1, deconv)
    self.conv2 = BasicConv(2 * out_channels, out_channels)

  def forward(self, x, skip):
    return self.conv2(torch.cat([self.conv1(x), skip], 1))


class ConvGRUCell(nn.Module):
  """The released cell (docs/architecture.md): one GroupNorm (Ch / 8 groups) applied to both gates and the candidate."""

  def __init__(self, in_channels, hidden):
    super().__init__()
    # The release's attribute names are its state_dict keys.
    # pylint: disable=invalid-name
    self.ConvGates = nn.Conv2d(in_channels + hidden, 2 * hidden, 3, padding=1)
    self.Conv_ct = nn.Conv2d(in_channels + hidden, hidden, 3, padding=1)
    self.gn = nn.GroupNorm(hidden // 8, hidden, eps=1e-5)

  def forward(self, x, h):
    reset, update = self.ConvGates(torch.cat([x, h], 1)).chunk(2, 1)
    reset, update = torch.sigmoid(self.gn(reset)), torch.sigmoid(self.gn(update))
    candidate = torch.tanh(self.gn(self.Conv_ct(torch.cat([x, reset * h], 1))))
    return update * h + (1 - update) * candidate  # u weights the old state


def _head():
  """BasicConv 3x3 32->8 (GroupNorm of 1 group), then a 3x3 conv 8->1 with bias."""
  return nn.Sequential(BasicConv(32, 8), nn.Conv2d(8, 1, 3, padding=1))


class Aggregation(nn.Module):
  """The stacked recurrent hourglass, one disparity per step (docs/architecture.md, rows 1-16)."""

  def __init__(self):
    super().__init__()
    self.conv_start = nn.Sequential(BasicConv(64, 32), BasicConv(32, 32, 5, padding=2),
                                    BasicConv(32, 32))  # never called
    self.gru1a = ConvGRUCell(64, 32)
    self.gru2a = ConvGRUCell(32, 32)
    self.conv1a = BasicConv(32, 48, stride=2)
    self.gru3a = ConvGRUCell(48, 48)
    self.conv2a = BasicConv(48, 64, stride=2)
    self.gru4a = ConvGRUCell(64, 64)
    self.deconv2 = Conv2x(64, 48, deconv=True)
    self.deconv1 = Conv2x(48, 32, deconv=True)
    self.conv1b = Conv2x(32, 48, deconv=False)
    self.gru1b = ConvGRUCell(48, 48)
    self.conv2b = Conv2x(48, 64, deconv=False)
    self.gru2b = ConvGRUCell(64, 64)
    self.deconv4b = Conv2x(64, 48, deconv=True)
    self.deconv3b = Conv2x(48, 32, deconv=True)
    self.cov_prob1 = _head()  # row 9: on rem1, the first training output
    self.cov_prob = _head()  # row 16: on g, the evaluation output

  def forward(self, f_left, f_right, num_steps):
    """(B, 32, h, w) features -> (out1, out2) stacks (B, num_steps, h, w); out1 None in eval."""
    b, _, h, w = f_left.shape
    zeros = lambda c, s: f_left.new_zeros(b, c, h // s, w // s)
    h1a, h2a, h3a, h1b, h4a, h2b = (zeros(32, 1), zeros(32, 1), zeros(48, 2), zeros(48, 2),
                                    zeros(64, 4), zeros(64, 4))
    out1, out2 = [], []
    for i in range(num_steps):
      # C(i): the left features beside the right ones shifted right by i; columns x < i zero.
      cost = torch.cat([f_left[..., i:], f_right[..., :w - i]], 1)
      cost = F.pad(cost, (i, 0))
      h1a = self.gru1a(cost, h1a)
      h2a = self.gru2a(h1a, h2a)
      h3a = self.gru3a(self.conv1a(h2a), h3a)
      h4a = self.gru4a(self.conv2a(h3a), h4a)
      rem0 = self.deconv2(h4a, h3a)
      rem1 = self.deconv1(rem0, h2a)
      if self.training:
        out1.append(self.cov_prob1(rem1))
      h1b = self.gru1b(self.conv1b(rem1, rem0), h1b)
      h2b = self.gru2b(self.conv2b(h1b, h4a), h2b)
      g = self.deconv3b(self.deconv4b(h2b, h1b), rem1)
      out2.append(self.cov_prob(g))
    stack = lambda outs: torch.cat(outs, 1)
    return (stack(out1) if out1 else None), stack(out2)


def regress(costs, max_disp, height, width):
  """(B, D/4 + 1, h, w) costs -> (B, H, W): trilinear upsampling, softmin, expectation."""
  volume = F.interpolate(costs[:, None], (max_disp + 1, height, width), mode="trilinear",
                         align_corners=False)[:, 0]
  p = torch.softmax(-volume, 1)
  k = torch.arange(max_disp + 1, dtype=p.dtype).view(1, -1, 1, 1)
  return (p * k).sum(1)


class ReleaseSRHNet(nn.Module):
  """The release's network: (B, 3, H, W) standardised views -> disparity."""

  def __init__(self, max_disp=192):
    super().__init__()
    self.max_disp = max_disp
    self.conv_start = nn.Sequential(BasicConv(3, 16), BasicConv(16, 32))  # never called
    self.feature = FeatureExtraction()
    self.gru_f = Aggregation()

  def forward(self, left, right):
    """Returns (d1, d2) in training mode, d2 (the evaluation output) otherwise."""
    # Each view separately, so that in training each gets its own BatchNorm statistics.
    f_left, f_right = self.feature(left), self.feature(right)
    out1, out2 = self.gru_f(f_left, f_right, self.max_disp // 4 + 1)
    height, width = left.shape[-2:]
    d2 = regress(out2, self.max_disp, height, width)
    if not self.training:
      return d2
    return regress(out1, self.max_disp, height, width), d2


def random_state_dict(model, seed=0):
  """A state_dict for `model` with every entry random, BatchNorm statistics included.

  Conv weights are scaled by 1/sqrt(fan-in) so activations stay of order one through the
  BatchNorm'd layers, and the heads' last convolutions 4 times more, so that the softmax
  over disparity is sharp and the disparities span the range (a flat one gives every pixel
  about D/2 and hides errors). BatchNorm scales, offsets, means and (positive) variances
  and the GroupNorm affines are random, so a wrongly mapped entry changes the output.

  Args:
    model: a `ReleaseSRHNet`.
    seed: numpy seed.

  Returns:
    dict key -> torch tensor, the model's keys and shapes.
  """
  rng = np.random.default_rng(seed)
  state = {}
  for key, value in model.state_dict().items():
    shape = tuple(value.shape)
    if key.endswith("num_batches_tracked"):
      state[key] = torch.tensor(1000)
      continue
    if key.endswith("running_var"):
      array = rng.uniform(0.5, 2.0, shape)
    elif key.endswith("running_mean"):
      array = rng.normal(0.0, 0.3, shape)
    elif len(shape) == 4:
      fan_in = shape[1] * shape[2] * shape[3]
      if ".conv1.conv." in key and key.startswith("gru_f.deconv"):
        fan_in = shape[0] * shape[2] * shape[3] / 4  # transposed: (in, out, kh, kw), stride 2
      gain = 4.0 if key.startswith("gru_f.cov_prob") and ".1." in key else 1.0
      array = rng.normal(0.0, gain / np.sqrt(fan_in), shape)
    elif key.endswith("weight"):  # norm scales
      array = rng.uniform(0.5, 1.5, shape)
    else:  # norm offsets and conv biases
      array = rng.normal(0.0, 0.2, shape)
    state[key] = torch.from_numpy(array.astype(np.float32))
  return state


def _nchw(x, dtype=torch.float32):
  """(B, H, W, C) array -> (B, C, H, W) tensor of dtype."""
  return torch.from_numpy(np.ascontiguousarray(np.asarray(x).transpose(0, 3, 1, 2))).to(dtype)


def standardize(image):
  """The release's input: per channel, numpy float64 statistics of the raw (H, W, 3) values."""
  x = np.asarray(image, np.float64)
  return (x - x.mean(axis=(0, 1))) / x.std(axis=(0, 1))


def predict(model, left, right):
  """The release's test recipe for one pair: zeros on top and left to a multiple of 16.

  Args:
    model: a `ReleaseSRHNet`.
    left, right: uint8 (H, W, 3) images.

  Returns:
    (H, W) float32 numpy disparity, the padding cropped off.
  """
  h, w = left.shape[:2]
  pad = ((-h % 16, 0), (-w % 16, 0), (0, 0))
  inputs = [_nchw(np.pad(standardize(x), pad)[None]) for x in (left, right)]
  with torch.no_grad():
    disparity = model.eval()(*inputs)[0].numpy()
  return disparity[-h % 16:, -w % 16:]


def training_pass(model, left, right, gt, weights):
  """One training forward and backward pass (batch statistics), the release's loss.

  The loss is sum_j weights[j] * smoothL1(d_j, gt) (beta 1, mean) over the pixels with
  0 < gt < max_disp.

  Args:
    model: a `ReleaseSRHNet` (float32, or float64 for a reference); a copy of it runs, so
      its BatchNorm statistics stay as they were.
    left, right: (B, H, W, 3) standardised float images.
    gt: (B, H, W) ground-truth disparity.
    weights: (w1, w2) for the two heads.

  Returns:
    (loss float, d1, d2 (B, H, W) numpy, gradients: key -> numpy array for every
    parameter, zeros for the modules the forward pass never calls), in the model's dtype.
  """
  model = copy.deepcopy(model).train()
  dtype = next(model.parameters()).dtype
  d1, d2 = model(_nchw(left, dtype), _nchw(right, dtype))
  gt = torch.from_numpy(np.asarray(gt)).to(dtype)
  mask = (gt > 0) & (gt < model.max_disp)
  loss = sum(w * F.smooth_l1_loss(d[mask], gt[mask]) for w, d in zip(weights, (d1, d2)))
  loss.backward()
  grads = {k: (torch.zeros_like(p) if p.grad is None else p.grad).numpy()
           for k, p in model.named_parameters()}
  return loss.item(), d1.detach().numpy(), d2.detach().numpy(), grads


def gradients_in_our_layout(grads, state_dict):
  """`training_pass`'s gradients as a tree like our params (the converter's transposes).

  Args:
    grads: key -> array for every parameter of the release.
    state_dict: the model's state_dict, whose buffers fill in the keys grads lacks.

  Returns:
    nested dict of float32 numpy arrays, the layout of our "params".
  """
  variables, _ = pytorch.convert_state_dict(
      {k: grads.get(k, v) for k, v in state_dict.items()})
  return variables["params"]


def our_training_pass(model, variables, left, right, gt, weights):
  """`training_pass` on our side: SRHNet in training mode and `losses.disparity_loss`.

  What `train_step.compute_loss` computes, keeping both heads' disparities.

  Args:
    model: an `SRHNet` (srh aggregation).
    variables: {"params", "batch_stats"}.
    left, right, gt, weights: as for `training_pass`.

  Returns:
    (loss float, d1, d2 (B, H, W) numpy, gradient tree like variables["params"]).
  """
  def loss_fn(params):
    outs, _ = model.apply({"params": params, "batch_stats": variables["batch_stats"]},
                          left, right, train=True, mutable=["batch_stats"])
    total, _ = losses.disparity_loss(outs, gt, np.ones(np.shape(gt), bool),
                                     max_disp=model.max_disp, weights=tuple(weights))
    return total, outs

  (loss, (d1, d2)), grads = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))(
      variables["params"])
  return float(loss), np.asarray(d1), np.asarray(d2), jax.tree.map(np.asarray, grads)
