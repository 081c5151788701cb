"""One pass of two commits (or a commit and the working tree), alternating fresh processes.

For changes that `ab.py`'s variants cannot express (a kernel, a layer's form): --a and --b
are git revisions, checked out as temporary worktrees, or "." for the working tree. Each
round runs one fresh process per side (the order flips every round) that compiles the
pass, runs it once, then --runs timed times, and prints its median; then the per-round
ratios and their median. Each tree builds its own oneDNN library (the cache keys on the
source). The pass is `benchmarks.common`'s, compiled as the project compiles it
(`common.compile_pass`), with its defaults (conv_backend "auto", regression "streaming";
training with remat "step" and, unless --remat_features 0, feature remat) at --max_disp.

  PYTHONPATH=. python benchmarks/ab_commits.py --a HEAD~1 --b . --mode eval --rounds 4
  # configs/pretrain.py's step (256x256, max_disp 64, remat "step", no feature remat):
  PYTHONPATH=. python benchmarks/ab_commits.py --a HEAD~1 --b . --mode train --size 256x256 \
      --max_disp 64 --remat_features 0
"""

import argparse
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile

# Run in each tree with its own benchmarks.common: prints the median wall seconds.
WORKER = """
import sys
from benchmarks import common, speed
from srh_jax.models import srhnet
mode, size, runs, max_disp, remat_features = sys.argv[1:]
height, width = common.parse_size(size)
train = mode == "train"
model = srhnet.SRHNet(max_disp=int(max_disp), regression="streaming",
                      remat="step" if train else "none",
                      remat_features=train and remat_features == "1")
fn, args = common.pass_args(model, mode, 1, height, width, common.init_variables(model))
compiled = common.compile_pass(fn, args, mode)
print(speed.timed(compiled, args, 1, int(runs))[0])
"""


def run_side(tree, args):
  env = dict(os.environ, PYTHONPATH=str(tree))
  result = subprocess.run([sys.executable, "-c", WORKER, args.mode, args.size, str(args.runs),
                           str(args.max_disp), str(args.remat_features)], cwd=tree, env=env,
                          capture_output=True, text=True)
  if result.returncode:
    raise RuntimeError(f"the pass in {tree} failed:\n{result.stderr[-3000:]}")
  return float(result.stdout.split()[-1])


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--a", default="HEAD~1", help='a git revision, or "." (working tree)')
  parser.add_argument("--b", default=".")
  parser.add_argument("--mode", default="eval", choices=("eval", "train"))
  parser.add_argument("--size", default="256x512")
  parser.add_argument("--max_disp", type=int, default=192)
  parser.add_argument("--remat_features", type=int, default=1, choices=(0, 1),
                      help="training: rematerialise the feature extractor's blocks")
  parser.add_argument("--runs", type=int, default=3)
  parser.add_argument("--rounds", type=int, default=4)
  args = parser.parse_args()
  root = pathlib.Path(subprocess.check_output(["git", "rev-parse", "--show-toplevel"],
                                              text=True).strip())
  with tempfile.TemporaryDirectory() as tmp:
    trees = {}
    try:
      for side, rev in (("a", args.a), ("b", args.b)):
        if rev == ".":
          trees[side] = root
        else:
          trees[side] = pathlib.Path(tmp) / side
          subprocess.run(["git", "-C", str(root), "worktree", "add", "--detach", "-q",
                          str(trees[side]), rev], check=True)
      walls = {"a": [], "b": []}
      print(f"a = {args.a}, b = {args.b}: {args.mode} {args.size}, max_disp {args.max_disp}, "
            f"median of {args.runs} runs per process")
      for r in range(args.rounds):
        for side in ("ab" if r % 2 else "ba"):
          walls[side].append(run_side(trees[side], args))
        print(f"round {r}: a {walls['a'][-1]:.3f} s, b {walls['b'][-1]:.3f} s, "
              f"b / a {walls['b'][-1] / walls['a'][-1]:.3f}", flush=True)
      ratios = [b / a for a, b in zip(walls["a"], walls["b"])]
      print(f"median a {statistics.median(walls['a']):.3f} s, b "
            f"{statistics.median(walls['b']):.3f} s; ratio median "
            f"{statistics.median(ratios):.3f} ({sum(x < 1 for x in ratios)} of {args.rounds} "
            "below 1)")
    finally:
      for tree in trees.values():
        if tree != root:
          subprocess.run(["git", "-C", str(root), "worktree", "remove", "--force", str(tree)],
                         check=False)
      subprocess.run(["git", "-C", str(root), "worktree", "prune"], check=False)


if __name__ == "__main__":
  main()
