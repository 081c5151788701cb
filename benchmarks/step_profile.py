"""Where the time of a training step goes: a profile by stage, phase and kind of operation.

  PYTHONPATH=. python benchmarks/step_profile.py [--config=pretrain] [--steps=3] \
      [--out=benchmarks/results/step_profile.md]

Compiles the config's train step as train.py does (random weights, a random batch), runs a
warm-up step, then traces --steps steps with `jax.profiler` and sums the self time of every
XLA operation (thunk) the trace records. Each operation is placed by the `op_name` that JAX
wrote into the compiled program: the stage (feature extractor, the disparity sweep, the
regression, loss and optimizer), the phase (forward; the sweep's recomputation inside the
backward pass, under remat; backward) and the kind (oneDNN's forward, backward-data and
backward-weights convolutions, GroupNorm, element-wise fusions, copies and transposes). Shares
are of the summed operation time: where XLA runs two operations at once the sum exceeds the wall
time, which the table states beside it.
"""

import argparse
import collections
import glob
import gzip
import importlib
import json
import os
import re
import tempfile
import time

import jax
import numpy as np

from benchmarks import common
from srh_jax.ops import conv
from srh_jax.train import host_memory
from srh_jax.train import sharding
from srh_jax.train import step as train_step

_INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = .*?\b([a-z][\w\-]*)\(")


def instructions(hlo_text):
  """{instruction name: (opcode, custom-call target or "", op_name)} of a compiled HLO text."""
  found = {}
  for line in hlo_text.splitlines():
    match = _INSTRUCTION.match(line)
    if not match:
      continue
    op_name = re.search(r'op_name="([^"]*)"', line)
    target = re.search(r'custom_call_target="([^"]*)"', line)
    found[match.group(1)] = (match.group(2), target.group(1) if target else "",
                             op_name.group(1) if op_name else "")
  return found


def self_times(trace_events):
  """{operation name: summed self time in µs} over the thunk events of a perfetto trace: an
  event's duration less that of the events nested in it on its thread (a while loop's body)."""
  by_thread = collections.defaultdict(list)
  for event in trace_events:
    if event.get("ph") == "X" and "hlo_op" in (event.get("args") or {}):
      by_thread[event["tid"]].append(event)
  times = collections.Counter()
  for events in by_thread.values():
    events.sort(key=lambda e: (e["ts"], -e["dur"]))
    stack, children = [], collections.Counter()
    for i, event in enumerate(events):
      while stack and events[stack[-1]]["ts"] + events[stack[-1]]["dur"] <= event["ts"]:
        stack.pop()
      if stack:
        children[stack[-1]] += event["dur"]
      stack.append(i)
    for i, event in enumerate(events):
      times[event["args"]["hlo_op"]] += event["dur"] - children[i]
  return times


def classify(opcode, target, op_name):
  """(stage, phase, kind) of one operation."""
  if "/feature/" in op_name:
    stage = "features"
  elif "/while/" in op_name or "aggregator" in op_name:
    stage = "sweep"
  elif "SRHNet" in op_name:
    stage = "regression, upsampling"
  else:
    stage = "loss, optimizer, metrics"
  if "rematted_computation" in op_name:
    phase = "recompute"
  elif "transpose(" in op_name:
    phase = "backward"
  else:
    phase = "forward"
  last = op_name.split("/")
  if target.startswith("srh_onednn_conv_"):
    kind = "conv " + target[len("srh_onednn_conv_"):].replace("_", " ")
  elif opcode in ("copy", "transpose"):
    kind = "copy, transpose"
  elif "gn" in last or any(part.startswith("GroupNorm") for part in last):
    kind = "GroupNorm"
  elif "cost" in op_name or "conv_at" in op_name:
    kind = "cost maps"
  else:
    kind = "other element-wise"
  return stage, phase, kind


def _table(title, totals, whole, steps):
  lines = [f"| {title} | ms / step | share |", "|---|---:|---:|"]
  for key, value in sorted(totals.items(), key=lambda kv: -kv[1]):
    lines.append(f"| {key} | {value / steps / 1e3:.0f} | {100 * value / whole:.1f} % |")
  return lines


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--config", default="pretrain", help="a module of configs/")
  parser.add_argument("--steps", type=int, default=3)
  parser.add_argument("--out", default="benchmarks/results/step_profile.md")
  args = parser.parse_args()
  config = importlib.import_module(f"configs.{args.config}").get_config()
  mesh = sharding.make_mesh()
  programs = train_step.make_programs(config, 1, mesh)
  state = programs.init(jax.random.key(0, impl="rbg"))
  h, w = config.crop_size
  rng = np.random.default_rng(0)
  batch = sharding.shard_batch({
      "left": rng.normal(size=(config.batch_size, h, w, 3)).astype(np.float32),
      "right": rng.normal(size=(config.batch_size, h, w, 3)).astype(np.float32),
      "disparity": rng.uniform(1, config.max_disp - 1, (config.batch_size, h, w)).astype(
          np.float32),
      "valid": np.ones((config.batch_size, h, w), bool)}, mesh)
  compiled = host_memory.compile_and_release_heap(programs.train_step, state, batch)
  ops = instructions(compiled.as_text())
  state, metrics = compiled(state, batch)
  jax.block_until_ready(metrics)
  walls = []
  with tempfile.TemporaryDirectory() as folder:
    with jax.profiler.trace(folder, create_perfetto_trace=True):
      for _ in range(args.steps):
        start = time.perf_counter()
        state, metrics = compiled(state, batch)
        jax.block_until_ready(metrics)
        walls.append(time.perf_counter() - start)
    path, = glob.glob(os.path.join(folder, "**", "*.trace.json.gz"), recursive=True)
    with gzip.open(path) as f:
      times = self_times(json.load(f)["traceEvents"])
  whole = sum(times.values())
  by = [collections.Counter() for _ in range(4)]
  for name, value in times.items():
    stage, phase, kind = classify(*ops.get(name, ("", "", "")))
    by[0][stage] += value
    by[1][f"{stage}: {phase}"] += value
    by[2][kind] += value
    by[3][f"{phase}: {kind}"] += value
  steps = args.steps
  cpu = common.machine()
  lines = [common.report_header("benchmarks/step_profile.py", None) +
           f"; {cpu['cpu']}, {cpu['cores']} cores, jax {cpu['jax']}", "",
           f"Training step of configs/{args.config}.py: crop {h}x{w}, max_disp {config.max_disp}, batch "
           f"{config.batch_size}, remat {config.model.remat!r}, {config.model.dtype}, "
           f"convolutions {conv.resolve_conv_backend(config.model.conv_backend)}. Wall time per traced step: "
           f"{', '.join(f'{t:.2f}' for t in walls)} s; operations' summed self time "
           f"{whole / steps / 1e3:.0f} ms per step ({whole / steps / 1e6 / min(walls):.2f}x the "
           "fastest wall time: operations that ran at once).", ""]
  for title, totals in zip(("stage", "stage: phase", "kind", "phase: kind"), by):
    lines += _table(title, totals, whole, steps) + [""]
  text = "\n".join(lines)
  print(text)
  if args.out:
    with open(args.out, "w") as f:
      f.write(text)


if __name__ == "__main__":
  main()
