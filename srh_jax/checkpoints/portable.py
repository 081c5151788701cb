"""A training run's state as one file to commit: how a long run outlives the machine it ran on.

  python -m srh_jax.checkpoints.portable save WORKDIR campaign/state.npz
  python -m srh_jax.checkpoints.portable restore campaign/state.npz WORKDIR
  python train.py --config=configs/campaign.py --workdir=WORKDIR      # goes on from that step

`save` packs the workdir's latest checkpoint: the step, the parameters and BatchNorm statistics
rounded to 24-bit floats (15 stored mantissa bits: an error of at most 2^-16 = 1.5e-5 of the
value, for a weight of 0.01 1.5 % of one Adam step at the campaign's lowest rate, 1e-5), Adam's
second moment in bfloat16, the config, the data iterator's position and the run's metrics.jsonl
and eval_metrics.jsonl. Adam's first moment (a mean over the last ten or so gradients) is left
out: it starts again from zero, while the step count and so the learning-rate schedule go on.
About 16 MiB for SRH-Net (zlib on the byte planes), against 56 MB for the float32 checkpoint.
`restore` writes it back as a training checkpoint of a new workdir, from which train.py resumes
with the batches the run would have drawn next.
"""

import argparse
import json
import os

import jax
import ml_collections
import numpy as np

from srh_jax.checkpoints import formats
from srh_jax.train import sharding
from srh_jax.train import step as train_step

FORMAT = "srh-jax portable state 1"
_LOGS = ("metrics.jsonl", "eval_metrics.jsonl")
# Bytes kept of each float32 leaf (from the most significant): 3 for what the model computes
# with, 2 (bfloat16) for Adam's second moment; Adam's first moment is not kept.
_PARAM_BYTES, _MOMENT_BYTES = 3, 2


def round_float32(values, keep_bytes):
  """float32 `values` rounded to nearest on their top `keep_bytes` bytes (sign, exponent and
  8 * keep_bytes - 9 mantissa bits), as the (keep_bytes, n) uint8 byte planes of those bytes.

  Planes compress better than interleaved bytes: the sign and exponent byte of a weight tensor
  takes few values.
  """
  bits = np.ascontiguousarray(values, np.float32).reshape(-1).view(np.uint32)
  drop = 8 * (4 - keep_bytes)
  if drop:
    # Round half up in magnitude; a carry into the exponent is the right rounding too.
    bits = (bits.astype(np.uint64) + (1 << (drop - 1))).astype(np.uint32) >> drop
  return np.stack([(bits >> (8 * i)).astype(np.uint8) for i in range(keep_bytes)])


def unround_float32(planes, shape):
  """Inverse of `round_float32`: the float32 array of `shape` the planes stand for."""
  keep_bytes = planes.shape[0]
  bits = np.zeros(planes.shape[1], np.uint32)
  for i in range(keep_bytes):
    bits |= planes[i].astype(np.uint32) << (8 * i)
  bits <<= 8 * (4 - keep_bytes)
  return bits.view(np.float32).reshape(shape)


def _part(path):
  """"params", "batch_stats", "mu", "nu", "count" or "step": what a TrainState leaf is."""
  names = [getattr(k, "name", getattr(k, "key", getattr(k, "idx", None))) for k in path]
  for name in ("mu", "nu", "params", "batch_stats"):
    if name in names:
      return name
  return "count" if "count" in names else "step"


def _abstract_state(config):
  """The TrainState structure, shapes and shardings the config trains."""
  mesh = sharding.make_mesh()
  # The schedule is no part of the state: any steps_per_epoch gives its structure.
  programs = train_step.make_programs(config, 1, mesh)
  replicated = sharding.replicated(mesh)
  return jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=replicated),
                      jax.eval_shape(programs.init, jax.random.key(config.seed, impl="rbg")))


def save(workdir, path):
  """Packs the latest training checkpoint of `workdir` (and its logs) into the file `path`.

  Returns:
    the step saved.
  """
  workdir = os.path.abspath(os.path.expanduser(workdir))
  config = ml_collections.ConfigDict(formats.load_config(workdir))
  ckpt = formats.Checkpointer(os.path.join(workdir, "checkpoints"))
  try:
    state, _, data_state = ckpt.restore(_abstract_state(config))
  finally:
    ckpt.close()
  arrays = {}
  for key_path, leaf in jax.tree_util.tree_flatten_with_path(state)[0]:
    key, part, value = jax.tree_util.keystr(key_path), _part(key_path), np.asarray(leaf)
    if part == "mu":
      continue
    if part in ("params", "batch_stats", "nu"):
      keep = _MOMENT_BYTES if part == "nu" else _PARAM_BYTES
      arrays[f"planes:{key}"] = round_float32(value, keep)
    else:
      arrays[f"exact:{key}"] = value
  logs = {}
  for name in _LOGS:
    log_path = os.path.join(workdir, name)
    if os.path.exists(log_path):
      with open(log_path) as f:
        logs[name] = f.read()
  meta = {"format": FORMAT, "step": int(state.step), "config": config.to_json_best_effort(),
          "data": formats.encode_data_state(data_state), "logs": logs}
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  partial = f"{path}.partial.npz"
  np.savez_compressed(partial, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8), **arrays)
  os.replace(partial, path)  # a stopped save leaves the previous file whole
  return meta["step"]


def restore(path, workdir):
  """Writes the state in file `path` as the training checkpoint of `workdir`, with its logs.

  Returns:
    the step restored.

  Raises:
    FileExistsError: `workdir` holds a checkpoint already (it is left alone).
    ValueError: the file is not a portable state, or its arrays do not fit the model its
      config describes (the message names the leaf).
  """
  workdir = os.path.abspath(os.path.expanduser(workdir))
  directory = os.path.join(workdir, "checkpoints")
  if os.path.isdir(directory) and any(n.isdigit() for n in os.listdir(directory)):
    raise FileExistsError(f"{directory} holds checkpoints already; restore {path} into a new "
                          "workdir (a run there resumes from its own checkpoints)")
  with np.load(path) as stored:
    if "meta" not in stored.files:
      raise ValueError(f"{path} is not a portable training state (no 'meta' entry)")
    meta = json.loads(stored["meta"].tobytes())
    if meta.get("format") != FORMAT:
      raise ValueError(f"{path} has format {meta.get('format')!r}, expected {FORMAT!r}")
    arrays = {name: stored[name] for name in stored.files if name != "meta"}
  config = ml_collections.ConfigDict(json.loads(meta["config"]))
  abstract = _abstract_state(config)

  def fill(key_path, leaf):
    key, part = jax.tree_util.keystr(key_path), _part(key_path)
    if part == "mu":
      value = np.zeros(leaf.shape, leaf.dtype)
    elif f"planes:{key}" in arrays:
      planes = arrays[f"planes:{key}"]
      if planes.shape[1:] != (int(np.prod(leaf.shape)),):
        raise ValueError(f"{path}: {key} holds {planes.shape[1]} values, but the model of its "
                         f"config has shape {leaf.shape} there")
      value = unround_float32(planes, leaf.shape)
    elif f"exact:{key}" in arrays:
      value = arrays[f"exact:{key}"]
      if value.shape != leaf.shape:
        raise ValueError(f"{path}: {key} has shape {value.shape}, expected {leaf.shape}")
    else:
      raise ValueError(f"{path} holds no {key}: it was saved from another model or optimizer "
                       "than its config describes")
    return jax.device_put(value.astype(leaf.dtype), leaf.sharding)

  state = jax.tree_util.tree_map_with_path(fill, abstract)
  os.makedirs(workdir, exist_ok=True)
  ckpt = formats.Checkpointer(directory)
  try:
    ckpt.save(meta["step"], state, config, formats.decode_data_state(meta["data"]))
  finally:
    ckpt.close()
  for name, text in meta["logs"].items():
    with open(os.path.join(workdir, name), "w") as f:
      f.write(text)
  return meta["step"]


def main(argv=None):
  parser = argparse.ArgumentParser(
      prog="python -m srh_jax.checkpoints.portable",
      description="Packs a training run's latest checkpoint into one file, or unpacks one.")
  commands = parser.add_subparsers(dest="command", required=True)
  packing = commands.add_parser("save", help="workdir -> file")
  packing.add_argument("workdir")
  packing.add_argument("file")
  unpacking = commands.add_parser("restore", help="file -> new workdir")
  unpacking.add_argument("file")
  unpacking.add_argument("workdir")
  args = parser.parse_args(argv)
  try:
    if args.command == "save":
      step = save(args.workdir, args.file)
      print(f"saved step {step} of {args.workdir} to {args.file} "
            f"({os.path.getsize(args.file) / 2**20:.1f} MiB)")
    else:
      step = restore(args.file, args.workdir)
      print(f"restored step {step} into {args.workdir}; resume it with train.py --workdir="
            f"{args.workdir}")
  except (ValueError, OSError) as e:
    parser.exit(2, f"{parser.prog}: error: {e}\n")


if __name__ == "__main__":
  main()
