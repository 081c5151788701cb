"""Imports the authors' released PyTorch checkpoints as this project's variables checkpoint.

  python -m srh_jax.checkpoints SRHNet_kitti.pth converted/kitti   # writes a variables checkpoint
  srh-predict left.png right.png --checkpoint converted/kitti --pfm

A release checkpoint is a dict whose 'state_dict' holds the keys of
srh_jax/checkpoints/reference/srhnet_pytorch_state_dict.txt, each prefixed 'module.' (saved from
DataParallel). The conversion moves convolution weights from (out, in, kh, kw) to
(kh, kw, in, out); transposed-convolution weights from (in, out, kh, kw) to
(kh, kw, in, out), unflipped, since `ops.conv.conv_transpose` flips the kernel itself;
BatchNorm running statistics to `batch_stats`. The heads (as the release's forward applies them):
`gru_f.cov_prob1` becomes `aggregator/head1`, applied to rem1 (the first hourglass), whose
output is the first training disparity and is not computed in evaluation;
`gru_f.cov_prob` (no suffix) becomes `aggregator/head2`, applied to g (the second
hourglass), the evaluation disparity and the second training one. Both have the same
shapes, so a swapped pairing would load silently. The two modules the release's forward
pass never calls (`conv_start` and `gru_f.conv_start`) are dropped and reported.

torch is an optional extra (`pip install .[torch]`), imported only to read the .pth file;
`convert_state_dict` itself takes any mapping of arrays.
"""

import importlib.resources
import re

import numpy as np

REFERENCE = "reference/srhnet_pytorch_state_dict.txt"
# Modules of the release that its forward pass never calls.
UNUSED_MODULES = ("conv_start", "gru_f.conv_start")
# The number of steps the release's aggregation was trained with: D = 192.
RELEASE_MAX_DISP = 192

# Release module path (a regular expression) -> our module path. In the release's convbn
# Sequentials index 0 is the convolution and index 1 the BatchNorm.
_MODULE_RULES = (
    (r"feature\.firstconv\.(\d+)\.([01])",
     lambda m: f"feature/firstconv_{int(m[1]) // 2}/{_CONV_BN[m[2]]}"),
    (r"feature\.(layer\d)\.(\d+)\.conv1\.0\.([01])",
     lambda m: f"feature/{m[1]}_{m[2]}/conv1/{_CONV_BN[m[3]]}"),
    (r"feature\.(layer\d)\.(\d+)\.(conv2|downsample)\.([01])",
     lambda m: f"feature/{m[1]}_{m[2]}/{m[3]}/{_CONV_BN[m[4]]}"),
    (r"feature\.(branch\d)\.1\.([01])", lambda m: f"feature/{m[1]}/{_CONV_BN[m[2]]}"),
    (r"feature\.lastconv\.0\.([01])", lambda m: f"feature/lastconv/{_CONV_BN[m[1]]}"),
    (r"feature\.lastconv\.2", lambda m: "feature/lastconv_1"),
    (r"gru_f\.(gru\d[ab])\.(ConvGates|Conv_ct|gn)", lambda m: f"aggregator/{m[1]}/{m[2]}"),
    (r"gru_f\.(conv[12]a)\.(conv|gn)", lambda m: f"aggregator/{m[1]}/{m[2]}"),
    # Conv2x: the first BasicConv of the deconv* modules is a transposed convolution.
    (r"gru_f\.(deconv\w+)\.conv1\.conv", lambda m: f"aggregator/{m[1]}/conv1/deconv"),
    (r"gru_f\.(deconv\w+|conv[12]b)\.(conv[12])\.(conv|gn)",
     lambda m: f"aggregator/{m[1]}/{m[2]}/{m[3]}"),
    # cov_prob1 is the release's head on rem1 (our head1), cov_prob its head on g (head2).
    (r"gru_f\.cov_prob(1?)\.0\.(conv|gn)", lambda m: f"aggregator/{_HEADS[m[1]]}/basic/{m[2]}"),
    (r"gru_f\.cov_prob(1?)\.1", lambda m: f"aggregator/{_HEADS[m[1]]}/conv"),
)
_HEADS = {"1": "head1", "": "head2"}
_CONV_BN = {"0": "conv", "1": "bn"}


class CheckpointMismatchError(ValueError):
  """A state_dict whose keys or shapes are not those of the released SRH-Net."""


def reference_shapes():
  """The release's state_dict keys (without 'module.') and shapes, in file order.

  Returns:
    dict key -> shape tuple, read from the packaged reference list.
  """
  text = importlib.resources.files("srh_jax.checkpoints").joinpath(REFERENCE).read_text()
  shapes = {}
  for line in text.splitlines():
    key, shape, _ = re.fullmatch(r"(\S+) \(([\d, ]*)\) (\w+)", line.strip()).groups()
    shapes[key] = tuple(int(n) for n in shape.replace(",", " ").split())
  return shapes


def _unused_module(key):
  """The unused module a release key belongs to, or None."""
  return next((m for m in UNUSED_MODULES if key.startswith(m + ".")), None)


def _target(key):
  """Maps a used release key to (collection, our path tuple, kind), None for a BN counter.

  kind is "conv", "deconv" or "vector" and decides how the value is laid out.
  """
  module, leaf = key.rsplit(".", 1)
  for pattern, rule in _MODULE_RULES:
    match = re.fullmatch(pattern, module)
    if match:
      path = tuple(rule(match).split("/"))
      break
  else:
    raise KeyError(key)
  if path[-1] == "bn":
    if leaf == "num_batches_tracked":
      return None
    collection = "batch_stats" if leaf.startswith("running_") else "params"
    name = {"weight": "scale", "bias": "bias", "running_mean": "mean", "running_var": "var"}[leaf]
    return collection, path + (name,), "vector"
  if path[-1] == "gn":
    return "params", path + ({"weight": "scale", "bias": "bias"}[leaf],), "vector"
  if leaf == "bias":
    return "params", path + ("bias",), "vector"
  return "params", path + ("kernel",), "deconv" if path[-1] == "deconv" else "conv"


def _to_numpy(value):
  """A torch tensor or array-like -> numpy array (torch is not imported here)."""
  if hasattr(value, "detach"):
    value = value.detach().cpu().numpy()
  return np.asarray(value)


def convert_state_dict(state_dict):
  """Converts the release's state_dict to SRH-Net variables.

  Args:
    state_dict: mapping from the release's keys (with or without the 'module.' prefix) to
      torch tensors or arrays. `num_batches_tracked` entries are optional: nothing uses them.

  Returns:
    (variables, dropped): variables {"params", "batch_stats"} as nested dicts of float32
    numpy arrays in the layout of `SRHNet().init`; dropped maps each unused module name
    to its number of parameters.

  Raises:
    CheckpointMismatchError: keys missing, unknown or of the wrong shape, all listed.
  """
  reference = reference_shapes()
  given = {}
  for key, value in state_dict.items():
    given[key[len("module."):] if key.startswith("module.") else key] = _to_numpy(value)
  missing = [k for k in reference if k not in given and not k.endswith(".num_batches_tracked")]
  unknown = sorted(k for k in given if k not in reference)
  mismatched = [f"{k}: expected {reference[k]}, got {given[k].shape}" for k in reference
                if k in given and given[k].shape != reference[k]]
  if missing or unknown or mismatched:
    problems = []
    for title, keys in (("missing keys", missing), ("unknown keys", unknown),
                        ("shape mismatches", mismatched)):
      if keys:
        problems.append(f"{len(keys)} {title}:\n  " + "\n  ".join(keys))
    raise CheckpointMismatchError(
        "the state_dict is not the released SRH-Net's (see srh_jax/checkpoints/" + REFERENCE + "):\n"
        + "\n".join(problems))

  variables = {"params": {}, "batch_stats": {}}
  dropped = {m: 0 for m in UNUSED_MODULES}
  for key, value in given.items():
    module = _unused_module(key)
    if module is not None:
      dropped[module] += value.size
      continue
    target = _target(key)
    if target is None:
      continue
    collection, path, kind = target
    if kind == "conv":  # (out, in, kh, kw) -> (kh, kw, in, out)
      value = value.transpose(2, 3, 1, 0)
    elif kind == "deconv":  # (in, out, kh, kw) -> (kh, kw, in, out); the flip is in the layer
      value = value.transpose(2, 3, 0, 1)
    node = variables[collection]
    for name in path[:-1]:
      node = node.setdefault(name, {})
    node[path[-1]] = np.ascontiguousarray(value, np.float32)
  return variables, dropped


def load_torch_checkpoint(path):
  """Reads a released .pth file (needs torch) and returns its state_dict.

  Args:
    path: a file holding {'state_dict': {...}, ...} or a bare state_dict.

  Returns:
    the state_dict mapping.
  """
  try:
    import torch  # pylint: disable=import-outside-toplevel
  except ImportError:
    raise ImportError("reading PyTorch checkpoints needs torch: pip install 'srh-jax[torch]'") \
        from None
  checkpoint = torch.load(path, map_location="cpu", weights_only=True)
  if not isinstance(checkpoint, dict):
    raise CheckpointMismatchError(f"{path}: expected a dict, got {type(checkpoint).__name__}")
  return checkpoint.get("state_dict", checkpoint)
