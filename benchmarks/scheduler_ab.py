"""XLA:CPU's default scheduler against another one (--scheduler), on the same pass in one process.

Compiles the pass twice (`compiler_options={"xla_cpu_scheduler_type": ...}` or none), prints
XLA's buffer total of each, runs each once, then alternates them for --rounds rounds (the
order flips every round) and prints each round's wall times, the medians and the paired
ratios. train.py compiles its training step with the memory-optimised scheduler
(`srh_jax.host_memory`); evaluation keeps the default (docs/benchmarks.md has the comparisons).

  PYTHONPATH=. python benchmarks/scheduler_ab.py --mode train --size 256x512 --rounds 7
  PYTHONPATH=. python benchmarks/scheduler_ab.py --mode eval --size 256x512 --rounds 8
  PYTHONPATH=. python benchmarks/scheduler_ab.py --mode eval --scheduler concurrency --rounds 8
"""

import argparse
import time

import jax
import numpy as np

from benchmarks import common
from srh_jax import host_memory

SCHEDULERS = {"memory": host_memory.CPU_MEMORY_SCHEDULER,
              "concurrency": {"xla_cpu_scheduler_type": "CPU_SCHEDULER_TYPE_CONCURRENCY_OPTIMIZED"}}


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--mode", default="train", choices=("eval", "train"))
  parser.add_argument("--size", default="256x512")
  parser.add_argument("--max_disp", type=int, default=192)
  parser.add_argument("--regression", default="streaming", choices=("volume", "streaming"))
  parser.add_argument("--scheduler", default="memory", choices=sorted(SCHEDULERS))
  parser.add_argument("--rounds", type=int, default=7)
  args = parser.parse_args()

  height, width = common.parse_size(args.size)
  model = common.make_model("srh", args.max_disp, args.regression,
                            "step" if args.mode == "train" else "none")
  fn, fargs = common.pass_args(model, args.mode, 1, height, width, common.init_variables(model))
  compiled = {}
  other = args.scheduler
  for name, options in (("default", None), (other, SCHEDULERS[other])):
    compiled[name] = jax.jit(fn, compiler_options=options).lower(*fargs).compile()
    total = common.memory_analysis(compiled[name])["total"]
    print(f"{name}: XLA total {total / 2 ** 20:.1f} MiB", flush=True)
    jax.block_until_ready(compiled[name](*fargs))
  walls = {name: [] for name in compiled}
  print(f"| round | default s | {other} s |\n|---|---|---|")
  for round_ in range(args.rounds):
    for name in list(compiled)[::1 if round_ % 2 == 0 else -1]:
      start = time.perf_counter()
      jax.block_until_ready(compiled[name](*fargs))
      walls[name].append(time.perf_counter() - start)
    print(f"| {round_ + 1} | {walls['default'][-1]:.2f} | {walls[other][-1]:.2f} |", flush=True)
  ratios = np.array(walls[other]) / np.array(walls["default"])
  print(f"\nmedian: default {np.median(walls['default']):.2f} s, {other} "
        f"{np.median(walls[other]):.2f} s; {other} / default per round: median "
        f"{np.median(ratios):.3f}, {int(np.sum(ratios < 1))} of {len(ratios)} rounds below 1")


if __name__ == "__main__":
  main()
