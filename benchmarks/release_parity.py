"""Parity with the authors' release: the same random weights on both sides.

The release is srh_jax/checkpoints/release_torch.py (its network in PyTorch, written from
docs/architecture.md with its
state_dict keys), loaded strictly with a random state_dict (BatchNorm statistics included)
that `pytorch.convert_state_dict` converts for ours. Rows, each ours against the
release:
- evaluation: `srh_jax.predict` on a uint8 pair of --size (no padding) against the release's
  float64 standardisation and network;
- training heads 1 and 2: one training pass (batch statistics, the training config's model)
  on a standardised random pair of --size with random ground truth;
- predict at --predict_size against the release's test recipe (zeros on top and left to a
  multiple of 16, the crop back);
- the 0.4 / 1.2 smooth-L1 loss, and its gradient as relative L2 errors: over all
  parameters, and the median and largest over the parameter tensors (the heads' output
  biases left out: their exact gradient is zero). With --float64, the release's own
  float32 gradient against the release in float64 too: the float32 noise floor.

  PYTHONPATH=. python benchmarks/release_parity.py              # 256x512, 500x741, D = 192
  PYTHONPATH=. python benchmarks/release_parity.py --size 256x256 --predict_size 250x301 \\
      --max_disp 32 --batch 2 --float64 --out benchmarks/results/release_parity_small.md

Slow on a CPU (the release runs its 49-step loop in eager PyTorch): minutes at 256x512.
"""

import argparse
import copy
import datetime
import os
import sys
import time

import jax
import numpy as np
import torch

from benchmarks import common
from configs import default
from srh_jax.checkpoints import pytorch
import srh_jax
from srh_jax.checkpoints import release_torch
from srh_jax.models import srhnet

# The release's loss weights (docs/architecture.md, Training).
RELEASE_LOSS_WEIGHTS = srhnet.LOSS_WEIGHTS["srh"]
# Their exact gradient is zero (a constant added to every cost cancels in the softmax).
ZERO_GRADIENT = ("['aggregator']['head1']['conv']['bias']",
                 "['aggregator']['head2']['conv']['bias']")


def _abs_diff(ours, theirs):
  error = np.abs(np.asarray(ours, np.float64) - np.asarray(theirs, np.float64))
  return f"{error.max():.2e} px", f"{error.mean():.2e} px"


def _gradient_errors(ours, reference):
  """(global relative L2 error, median and max over tensors, the worst tensor's name)."""
  flat_ours = {jax.tree_util.keystr(p): g for p, g in jax.tree_util.tree_leaves_with_path(ours)}
  flat_ref = {jax.tree_util.keystr(p): g
              for p, g in jax.tree_util.tree_leaves_with_path(reference)}
  sq = lambda x: float(np.sum(np.square(x, dtype=np.float64)))
  total = np.sqrt(sum(sq(flat_ours[k] - g) for k, g in flat_ref.items())
                  / sum(sq(g) for g in flat_ref.values()))
  per_tensor = {k: np.sqrt(sq(flat_ours[k] - g) / sq(g)) for k, g in flat_ref.items()
                if k not in ZERO_GRADIENT}
  worst = max(per_tensor, key=per_tensor.get)
  return total, float(np.median(list(per_tensor.values()))), per_tensor[worst], worst


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--size", default="256x512", help="evaluation and training size, HxW")
  parser.add_argument("--predict_size", default="500x741", help="odd size for predict, HxW")
  parser.add_argument("--max_disp", type=int, default=192)
  parser.add_argument("--batch", type=int, default=1, help="training batch size")
  parser.add_argument("--float64", action="store_true",
                      help="also run the release in float64 for the gradients' noise floor")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--out", default="", help="also write the table to this markdown file")
  args = parser.parse_args(argv)
  (height, width), (p_height, p_width) = (common.parse_size(s)
                                          for s in (args.size, args.predict_size))
  start = time.time()
  torch.manual_seed(args.seed)
  model = release_torch.ReleaseSRHNet(args.max_disp)
  state_dict = release_torch.random_state_dict(model, seed=args.seed)
  model.load_state_dict(state_dict, strict=True)
  variables, _ = pytorch.convert_state_dict(state_dict)
  rng = np.random.default_rng(args.seed)
  rows = []

  left, right = rng.integers(0, 256, (2, height, width, 3), dtype=np.uint8)
  rows.append((f"evaluation {height}x{width}, max / mean abs diff",
               *_abs_diff(srh_jax.predict(variables, left, right, max_disp=args.max_disp),
                          release_torch.predict(model, left, right))))
  print(rows[-1], flush=True)

  left, right = rng.standard_normal((2, args.batch, height, width, 3)).astype(np.float32)
  gt = rng.uniform(-4, args.max_disp + 8, (args.batch, height, width)).astype(np.float32)
  theirs = release_torch.training_pass(model, left, right, gt, RELEASE_LOSS_WEIGHTS)
  their_grads = release_torch.gradients_in_our_layout(theirs[3], state_dict)
  config = default.get_config()
  ours = release_torch.our_training_pass(
      srhnet.SRHNet(max_disp=args.max_disp, **config.model), variables, left, right, gt,
      config.loss_weights)
  for head in (1, 2):
    rows.append((f"training head {head}, batch {args.batch}, max / mean abs diff",
                 *_abs_diff(ours[head], theirs[head])))
  rows.append(("loss: ours, release (relative diff)", f"{ours[0]:.6f}, {theirs[0]:.6f}",
               f"{abs(ours[0] - theirs[0]) / abs(theirs[0]):.1e}"))
  total, median, worst, name = _gradient_errors(ours[3], their_grads)
  rows.append(("gradient rel. L2 error: all params / median tensor", f"{total:.1e}",
               f"{median:.1e}"))
  rows.append(("gradient rel. L2 error: worst tensor", f"{worst:.1e}", name))
  if args.float64:
    model64 = copy.deepcopy(model).double()
    exact = release_torch.training_pass(model64, left.astype(np.float64),
                                        right.astype(np.float64), gt, RELEASE_LOSS_WEIGHTS)
    exact_grads = release_torch.gradients_in_our_layout(exact[3], state_dict)
    for who, result, grads in (("release float32", theirs, their_grads),
                               ("ours", ours, ours[3])):
      total, median, worst, name = _gradient_errors(grads, exact_grads)
      rows.append((f"vs release float64: {who} gradient, all / median / worst tensor",
                   f"{total:.1e} / {median:.1e} / {worst:.1e}", name))
      rows.append((f"vs release float64: {who} heads 1, 2 max abs diff",
                   *(f"{np.abs(result[j] - exact[j]).max():.2e} px" for j in (1, 2))))
  print(rows[-1], flush=True)

  p_left, p_right = rng.integers(0, 256, (2, p_height, p_width, 3), dtype=np.uint8)
  rows.append((f"predict {p_height}x{p_width} vs the release's padding, max / mean abs diff",
               *_abs_diff(srh_jax.predict(variables, p_left, p_right, max_disp=args.max_disp),
                          release_torch.predict(model, p_left, p_right))))

  title = (f"# Parity with the release: {height}x{width}, max_disp {args.max_disp}, "
           f"predict {p_height}x{p_width}")
  machine = common.machine()
  lines = [title, "", f"{datetime.date.today()}, {machine['cpu']} ({machine['cores']} cores, "
           f"load average {common.load_average()[0]:.1f}), jax {machine['jax']}, torch "
           f"{torch.__version__}; `python {' '.join(sys.argv)}`, {time.time() - start:.0f} s",
           "",
           "| check | value | |", "|---|---|---|"]
  lines += [f"| {a} | {b} | {c} |" for a, b, c in rows]
  text = "\n".join(lines) + "\n"
  print(text)
  if args.out:
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
      f.write(text)


if __name__ == "__main__":
  main()
