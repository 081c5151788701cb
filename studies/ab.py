"""Two compilations of one pass (--a, --b: convolutions, scheduler, feature remat), one process.

Compiles the pass once per variant, prints XLA's buffer total of each, runs each once, then
alternates them for --rounds rounds (the order flips every round) and prints each round's
wall times, the medians and the paired ratios. The variants:

  default      XLA's convolutions, XLA:CPU's default scheduler (evaluation as the project runs it)
  memory       XLA's convolutions, the memory-optimised scheduler
  concurrency  XLA's convolutions, the concurrency-optimised scheduler
  onednn       oneDNN's 2-D convolutions (`srh_jax.ops.onednn`), default scheduler
  onednn_memory  oneDNN's, memory-optimised scheduler (training as train.py runs it on CPU)
  onednn_memory_features  the same, with the feature extractor rematerialised (remat_features)

  PYTHONPATH=. python studies/ab.py --mode train --a memory --b onednn_memory --rounds 5
  PYTHONPATH=. python studies/ab.py --mode eval --a default --b onednn --rounds 8
  PYTHONPATH=. python studies/ab.py --mode eval --a default --b concurrency --rounds 8
"""

import argparse
import time

import jax
import numpy as np

from benchmarks import common
from srh_jax.models import srhnet
from srh_jax.train import host_memory

_CONCURRENCY = {"xla_cpu_scheduler_type": "CPU_SCHEDULER_TYPE_CONCURRENCY_OPTIMIZED"}
_MEMORY = host_memory.CPU_MEMORY_SCHEDULER
# name -> (conv backend, compiler options, remat_features)
VARIANTS = {"default": ("xla", None, False), "memory": ("xla", _MEMORY, False),
            "concurrency": ("xla", _CONCURRENCY, False), "onednn": ("onednn", None, False),
            "onednn_memory": ("onednn", _MEMORY, False),
            "onednn_memory_features": ("onednn", _MEMORY, True)}


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--mode", default="train", choices=("eval", "train"))
  parser.add_argument("--size", default="256x512")
  parser.add_argument("--max_disp", type=int, default=192)
  parser.add_argument("--regression", default="streaming", choices=("volume", "streaming"))
  parser.add_argument("--dtype", default="float32", choices=srhnet.DTYPES)
  parser.add_argument("--a", default="default", choices=sorted(VARIANTS))
  parser.add_argument("--b", default="memory", choices=sorted(VARIANTS))
  parser.add_argument("--rounds", type=int, default=7)
  args = parser.parse_args()

  height, width = common.parse_size(args.size)
  remat = "step" if args.mode == "train" else "none"
  compiled, fargs = {}, None
  for name in (args.a, args.b):
    backend, options, remat_features = VARIANTS[name]
    model = srhnet.SRHNet(max_disp=args.max_disp, regression=args.regression, remat=remat,
                          dtype=args.dtype, remat_features=remat_features and args.mode == "train",
                          conv_backend=backend)
    fn, fargs = common.pass_args(model, args.mode, 1, height, width,
                                 common.init_variables(model))
    compiled[name] = jax.jit(fn, compiler_options=options).lower(*fargs).compile()
    total = common.memory_analysis(compiled[name])["total"]
    print(f"{name}: XLA total {total / 2 ** 20:.1f} MiB", flush=True)
    jax.block_until_ready(compiled[name](*fargs))
  a, b = args.a, args.b
  walls = {name: [] for name in compiled}
  print(f"| round | {a} s | {b} s |\n|---|---|---|")
  for round_ in range(args.rounds):
    for name in list(compiled)[::1 if round_ % 2 == 0 else -1]:
      start = time.perf_counter()
      jax.block_until_ready(compiled[name](*fargs))
      walls[name].append(time.perf_counter() - start)
    print(f"| {round_ + 1} | {walls[a][-1]:.2f} | {walls[b][-1]:.2f} |", flush=True)
  ratios = np.array(walls[b]) / np.array(walls[a])
  print(f"\nmedian: {a} {np.median(walls[a]):.2f} s, {b} {np.median(walls[b]):.2f} s; "
        f"{b} / {a} per round: median {np.median(ratios):.3f}, "
        f"{int(np.sum(ratios < 1))} of {len(ratios)} rounds below 1")


if __name__ == "__main__":
  main()
