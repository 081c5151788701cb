"""Shared pieces of the benchmark scripts: models, inputs, the passes, XLA analyses.

Not a script: `memory_scaling.py` and `speed.py` import it (run them from the
repository root with PYTHONPATH=.). XLA reads XLA_FLAGS when jax is first imported,
so the scripts set it from their --xla_flags option before importing this module.

A training step here is the gradient of the training loss (`train_step.compute_loss`, the
loss train.py optimises) with respect to the parameters, BatchNorm statistics updated; no
optimiser update. Models are built as everywhere else: `srhnet.SRHNet(max_disp=..., **fields)`.
"""

import datetime
import os
import platform
import sys
import resource
import subprocess

import flax
import jax
import jax.numpy as jnp
import numpy as np

from srh_jax.models import aggregation
from srh_jax.models import cost
from srh_jax.models import srhnet
from srh_jax.ops import conv
from srh_jax.train import host_memory
from srh_jax.train import step as train_step

GIB = 2.0 ** 30


def parse_size(text):
  """'256x512' -> (256, 512)."""
  try:
    h, w = (int(v) for v in text.lower().split("x"))
  except ValueError:
    raise ValueError(f"image size {text!r} is not of the form HEIGHTxWIDTH, e.g. 256x512")
  return h, w


def csv(kind):
  """An argparse type for comma-separated lists of `kind`."""
  return lambda text: [kind(v) for v in text.split(",") if v]


def init_variables(model, seed=0):
  """Random variables of `model`. The weights do not depend on image size or max_disp,
  so they are created at the smallest size and range (a cheap compile)."""
  small = model.clone(max_disp=16)
  left, right = image_pair(1, 256, 256, seed)
  return jax.jit(small.init)(jax.random.key(seed), left, right)


def image_pair(batch, height, width, seed=0):
  keys = jax.random.split(jax.random.key(seed + 1))
  return tuple(jax.random.normal(k, (batch, height, width, 3), jnp.float32) for k in keys)


def ground_truth(batch, height, width, max_disp, seed=0):
  """Uniform disparities in [0, max_disp], so some pixels fall outside the loss mask."""
  return jax.random.uniform(jax.random.key(seed + 2), (batch, height, width), jnp.float32,
                            0.0, float(max_disp))


def eval_fn(model):
  """(variables, left, right) -> (B, H, W) disparity."""
  return lambda variables, left, right: model.apply(variables, left, right)


def train_fn(model, distribution_weight=0.0):
  """(variables, left, right, gt) -> ((loss, aux), grads w.r.t. params) of
  `train_step.compute_loss` (with the distribution loss at this weight), every pixel's ground
  truth valid (the loss still covers only 0 < gt < max_disp)."""
  weights = srhnet.LOSS_WEIGHTS[model.aggregation]

  def loss_fn(params, batch_stats, left, right, gt):
    batch = {"left": left, "right": right, "disparity": gt, "valid": jnp.ones(gt.shape, bool)}
    return train_step.compute_loss(params, batch_stats, batch, model=model,
                                  max_disp=model.max_disp, loss_weights=weights,
                                  distribution_weight=distribution_weight)

  grad = jax.value_and_grad(loss_fn, has_aux=True)
  return lambda variables, left, right, gt: grad(variables["params"], variables["batch_stats"],
                                                 left, right, gt)


def pass_args(model, mode, batch, height, width, variables, distribution_weight=0.0):
  left, right = image_pair(batch, height, width)
  if mode == "eval":
    return eval_fn(model), (variables, left, right)
  if mode == "train":
    return train_fn(model, distribution_weight), (variables, left, right,
                             ground_truth(batch, height, width, model.max_disp))
  raise ValueError(f"mode must be 'eval' or 'train', got {mode!r}")


def compile_pass(fn, args, mode):
  """Compiles a pass as the project's programs do: a training step as train.py compiles it
  on CPU (XLA's memory-optimised scheduler; the freed heap handed back after compiling)."""
  if mode != "train":
    return jax.jit(fn).lower(*args).compile()
  options = host_memory.scheduler_options(jax.default_backend())
  return host_memory.compile_and_release_heap(jax.jit(fn, compiler_options=options), *args)


def memory_analysis(compiled):
  """XLA's compile-time buffer sizes of a compiled function, in bytes."""
  m = compiled.memory_analysis()
  out = {"temp": m.temp_size_in_bytes, "arguments": m.argument_size_in_bytes,
         "outputs": m.output_size_in_bytes, "aliased": m.alias_size_in_bytes,
         "code": m.generated_code_size_in_bytes}
  out["total"] = out["temp"] + out["arguments"] + out["outputs"] - out["aliased"]
  return out


def flops_of(fn, *args):
  """FLOPs of one call of `fn` from XLA's cost analysis of its compiled form.

  XLA counts the body of a while loop (a scan) once, whatever its trip count.
  """
  return compiled_flops(jax.jit(fn).lower(*args).compile())


def compiled_flops(compiled):
  """FLOPs of a compiled function from XLA's cost analysis (scan bodies counted once)."""
  analysis = compiled.cost_analysis()
  if isinstance(analysis, (list, tuple)):
    analysis = analysis[0]
  return float(analysis.get("flops", 0.0))


def step_module(model):
  return srhnet.AGGREGATORS[model.aggregation](model.dtype)


def pass_flops(model, mode, batch, height, width, variables, compiled=None):
  """FLOPs of one pass, counting every disparity step of the recurrent sweep.

  The whole pass is compiled once; since XLA counts a scan body once, (steps - 1)
  times the FLOPs of one step compiled on its own are added: for evaluation one
  forward step; for training the step's forward plus backward (jax.vjp), plus one
  more forward where the step is rematerialised (remat "step"). Returns None for
  remat "nested" (two nested loops) only. `compiled`, the pass already compiled, saves
  compiling it again. XLA's cost analysis does not see into custom calls, so the FLOPs
  are those of the same pass on XLA's convolutions.
  """
  if model.conv_backend != "xla":
    model, compiled = model.clone(conv_backend="xla"), None
  if compiled is None:
    fn, args = pass_args(model, mode, batch, height, width, variables)
    compiled = compile_pass(fn, args, mode)
  total = compiled_flops(compiled)
  if model.aggregation == "cnn3d":
    return total
  if mode == "train" and model.remat == "nested":
    return None
  steps = model.max_disp // 4 + 1
  step = step_module(model)
  train = mode == "train"
  h, w = height // 4, width // 4
  f = jnp.zeros((batch, h, w, 32), model.dtype)
  padded = cost.pad_right_features(f, steps)
  state = step.initial_state(f)
  params = {"params": variables["params"]["aggregator"]}
  # What the sweep's step reads: the first ConvGRU's cost-map convolutions by parts.
  inputs, at = aggregation.cost_inputs(step, params["params"], f, padded)

  def one_step(p, s, inputs):
    return step.apply(p, s, at(inputs, steps // 2), train)

  if not train:
    return total + (steps - 1) * flops_of(one_step, params, state, inputs)

  def step_vjp(p, s, inputs):
    out, back = jax.vjp(one_step, p, s, inputs)
    return back(jax.tree.map(jnp.ones_like, out))

  body = flops_of(step_vjp, params, state, inputs)
  if model.remat == "step":
    body += flops_of(one_step, params, state, inputs)
  return total + (steps - 1) * body


def with_conv_backend(fn, backend):
  """`fn` traced under `conv.conv_backend(backend)` (for functions that do not go through
  `SRHNet.__call__`, which sets it)."""
  def wrapped(*args):
    with conv.conv_backend(backend):
      return fn(*args)
  return wrapped


def peak_rss_bytes():
  """Peak resident set size of this process so far."""
  return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def available_bytes():
  """MemAvailable from /proc/meminfo."""
  with open("/proc/meminfo") as f:
    for line in f:
      if line.startswith("MemAvailable:"):
        return int(line.split()[1]) * 1024
  raise RuntimeError("MemAvailable missing from /proc/meminfo")


def load_average():
  with open("/proc/loadavg") as f:
    return [float(v) for v in f.read().split()[:3]]


def machine():
  """A short description of the machine and the software."""
  cpu = platform.processor()
  try:
    out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    fields = dict(line.split(":", 1) for line in out.splitlines() if ":" in line)
    cpu = fields.get("Model name", cpu).strip()
  except (OSError, subprocess.CalledProcessError):
    pass
  return {"cpu": cpu, "cores": len(os.sched_getaffinity(0)),
          "memory_gib": round(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") / GIB, 1),
          "jax": jax.__version__, "flax": flax.__version__, "numpy": np.__version__,
          "python": platform.python_version()}


def report_header(script, argv):
  """The first line of a report: the UTC time and the command, e.g.
  "2026-12-18 14:04 UTC, `python benchmarks/speed.py --checkpoint=...`"."""
  command = " ".join(["python", script] + list(argv if argv is not None else sys.argv[1:]))
  return f"{datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC, `{command}`"


def append_report(path, lines):
  """Appends a report's lines and a blank line to `path` (nothing when path is empty)."""
  if path:
    with open(path, "a") as f:
      f.write("\n".join(lines) + "\n\n")
