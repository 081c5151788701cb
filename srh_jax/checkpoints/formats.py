"""Every checkpoint format of srh-jax, and one loader of model variables for all of them.

  variables, model_config = formats.load_variables(path)       # any format below
  model = SRHNet(max_disp=..., aggregation=model_config.get("aggregation", "srh"))
  ckpt = formats.Checkpointer(workdir + "/checkpoints", keep=3)  # training
  ckpt.save(step, state, config, data_state)
  state, config_dict, data_state = ckpt.restore(abstract_state)       # latest step

  python -m srh_jax.checkpoints SRHNet_kitti.pth converted/kitti     # .pth -> variables

The formats:
- A training checkpoint (`Checkpointer`): a run's workdir/checkpoints/<step>/ with three
  orbax items: "state" (the train state pytree), "config" (the run's ConfigDict as JSON) and
  "data" (every process's input iterator get_state(), as JSON under "processes", in process
  order; bytes base64-encoded) so that a resumed run sees exactly the batches it would have
  seen. With several processes all of them write the checkpoint together (orbax), into a
  folder they share.
- A variables checkpoint (`save_variables`): a directory holding an orbax checkpoint of
  {"params", "batch_stats"} under `variables/` and the model fields that belong to the
  weights (`WEIGHT_FIELDS`: max_disp at training, aggregation, the evaluation BatchNorm
  statistics) in `model.json`. The converted
  release weights take this form.
- A weights file (`srh_jax.checkpoints.pretrained`): one .npz of the variables and model fields; the
  weights trained in this project ship in this form.
- The authors' released PyTorch `.pth` file, converted as it is read (`srh_jax.checkpoints.pytorch`;
  needs torch, `pip install 'srh-jax[torch]'`).
"""

import argparse
import base64
import functools
import json
import os
import pickle
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from srh_jax.checkpoints import pretrained
from srh_jax.checkpoints import pytorch
from srh_jax.models import srhnet
from srh_jax.train import sharding

VARIABLES_SUBDIR = "variables"
MODEL_FILE = "model.json"
_FORMAT = "srh-jax variables"
# The SRHNet fields that travel with the weights (the `model_config` of every format): the
# training range, and the fields the weights fix. The other fields are run-time choices. A
# field a checkpoint does not record has the release's value.
WEIGHT_FIELDS = ("max_disp", "aggregation", "batch_norm")
RELEASE_MODEL = {"max_disp": pytorch.RELEASE_MAX_DISP, "aggregation": "srh",
                 "batch_norm": "running"}


def model_options(model_config):
  """The `SRHNet` fields besides max_disp that weights fix: the aggregation and the
  evaluation BatchNorm statistics they were trained for (absent: the release's)."""
  return {field: model_config.get(field, RELEASE_MODEL[field]) for field in WEIGHT_FIELDS
          if field != "max_disp"}


def weight_fields(config):
  """The `WEIGHT_FIELDS` a training config (a dict or ConfigDict) sets: its max_disp and
  the fields of its model section."""
  model_config = {field: config["model"][field] for field in WEIGHT_FIELDS
                  if field in config.get("model", {})}
  if "max_disp" in config:
    model_config["max_disp"] = config["max_disp"]
  return model_config


def check_keep(keep):
  """Raises ValueError unless `keep` (config.keep_checkpoints) is at least 1."""
  if keep < 1:
    raise ValueError(f"config.keep_checkpoints must be at least 1, got {keep}")


def check_exists(path, name="checkpoint"):
  """Raises FileNotFoundError, naming `name` (e.g. "config.init_checkpoint"), unless the
  checkpoint path exists."""
  if not os.path.exists(os.path.expanduser(os.fspath(path))):
    raise FileNotFoundError(f"{name} {os.fspath(path)!r} does not exist; pass a training workdir "
                            "(or its checkpoints or step folder), a variables checkpoint, a "
                            "weights file (.npz) or a released .pth file")


def _to_builtin(value):
  if isinstance(value, np.integer):
    return int(value)
  if isinstance(value, np.floating):
    return float(value)
  if isinstance(value, np.ndarray):
    return value.tolist()
  raise TypeError(f"cannot store {type(value).__name__} in the data iterator state")


def encode_data_state(state):
  """The data iterator's get_state() (bytes or a JSON-like dict) as a JSON-serialisable dict."""
  if isinstance(state, (bytes, bytearray)):
    return {"bytes_base64": base64.b64encode(bytes(state)).decode("ascii")}
  return {"json": json.loads(json.dumps(state, default=_to_builtin))}


def decode_data_state(encoded):
  """Inverse of `encode_data_state`."""
  if "bytes_base64" in encoded:
    return base64.b64decode(encoded["bytes_base64"])
  return encoded["json"]


class Checkpointer:
  """Saves and restores training checkpoints in one folder, keeping the last `keep`.

  Args:
    directory: the checkpoint folder (created if missing), e.g. workdir/checkpoints.
    keep: how many of the most recent checkpoints to keep.
    keep_every: 0, or also keep for good each checkpoint whose step is a multiple of it
      (config.keep_checkpoint_every_steps; e.g. the evaluated steps, for model selection).
  """

  def __init__(self, directory, keep=3, keep_every=0):
    check_keep(keep)
    self.directory = os.path.abspath(directory)
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, keep_period=keep_every or None,
                                           create=True)
    self._manager = ocp.CheckpointManager(self.directory, options=options)

  def latest_step(self):
    """The step of the newest checkpoint, or None if there is none."""
    return self._manager.latest_step()

  def save(self, step, state, config, data_state):
    """Saves a checkpoint (asynchronously; `wait` or `close` to be sure it is on disk).

    With several processes every process calls it at the same step: the state's arrays are
    written by the processes together and the data states of all of them are kept.

    Args:
      step: int, the number of optimizer steps taken.
      state: the train state pytree.
      config: the run's ml_collections.ConfigDict.
      data_state: this process's input iterator get_state().
    """
    # Each process reads its own shard of the input, so each has its own position to keep.
    mine = json.dumps(encode_data_state(data_state)).encode()
    per_process = [json.loads(b) for b in sharding.gather_bytes(mine)]
    self._manager.save(int(step), force=True, args=ocp.args.Composite(
        state=ocp.args.StandardSave(state),
        config=ocp.args.JsonSave(json.loads(config.to_json_best_effort())),
        data=ocp.args.JsonSave({"processes": per_process})))

  def restore(self, abstract_state, step=None):
    """Restores a checkpoint into the structure, shapes and shardings of `abstract_state`.

    Args:
      abstract_state: pytree of jax.ShapeDtypeStruct (with shardings) like the train state.
      step: which step; default the latest.

    Returns:
      (state, config as a dict, this process's data iterator state).

    Raises:
      ValueError: the checkpoint was written by another number of processes than this run has.
    """
    step = self.latest_step() if step is None else step
    if step is None:
      raise FileNotFoundError(f"no checkpoint in {self.directory}")
    restored = self._manager.restore(step, args=ocp.args.Composite(
        state=ocp.args.StandardRestore(abstract_state),
        config=ocp.args.JsonRestore(),
        data=ocp.args.JsonRestore()))
    data = restored["data"]
    # Checkpoints written before per-process data states hold one process's state itself.
    per_process = data["processes"] if "processes" in data else [data]
    if len(per_process) != jax.process_count():
      raise ValueError(f"{self.directory}/{step} was written by {len(per_process)} training "
                       f"processes but this run has {jax.process_count()}; resume with "
                       f"config.num_processes = {len(per_process)} (each process's input "
                       "position is its own)")
    return (restored["state"], restored["config"],
            decode_data_state(per_process[jax.process_index()]))

  def wait(self):
    """Blocks until pending saves are on disk."""
    self._manager.wait_until_finished()

  def close(self):
    """Waits for pending saves and releases the manager."""
    self._manager.wait_until_finished()
    self._manager.close()


def _resolve(path):
  """(checkpoint folder, step) for a run's workdir, its checkpoints folder or one step's folder."""
  path = os.path.abspath(os.path.expanduser(path))
  if not os.path.isdir(path):
    raise FileNotFoundError(f"checkpoint {path} does not exist; pass a workdir, its checkpoints "
                            "folder or one step's folder")
  if os.path.isdir(os.path.join(path, "checkpoints")):
    path = os.path.join(path, "checkpoints")
  name = os.path.basename(path)
  if name.isdigit() and os.path.isdir(os.path.join(path, "state")):
    return os.path.dirname(path), int(name)
  steps = [int(n) for n in os.listdir(path) if n.isdigit() and os.path.isdir(os.path.join(path, n))]
  if not steps:
    raise FileNotFoundError(f"no checkpoint steps in {path}")
  return path, max(steps)


def load_config(path):
  """The config saved with a training checkpoint, as a plain dict.

  Args:
    path: a run's workdir, its checkpoints folder, or one step's folder.
  """
  directory, step = _resolve(path)
  with ocp.CheckpointManager(directory) as manager:
    return manager.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))["config"]


def training_step(path):
  """The step a training checkpoint path stands for: the latest, or the one a step's folder
  names. Raises FileNotFoundError where path holds no training checkpoint."""
  return _resolve(path)[1]


def _load_training_variables(path):
  """{"params", "batch_stats"} of a training checkpoint, on the default device."""
  directory, step = _resolve(path)
  state_path = os.path.join(directory, str(step), "state")
  checkpointer = ocp.PyTreeCheckpointer()
  tree = checkpointer.metadata(state_path).item_metadata.tree
  sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
  abstract = {key: jax.tree.map(lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=sharding),
                                tree[key]) for key in ("params", "batch_stats")}
  return checkpointer.restore(state_path, args=ocp.args.PyTreeRestore(
      abstract, restore_args=ocp.checkpoint_utils.construct_restore_args(abstract),
      partial_restore=True))


def save_variables(path, variables, model_config, *, source="", overwrite=False):
  """Writes a variables checkpoint: `variables/` (orbax) and `model.json`.

  Args:
    path: directory to create.
    variables: {"params", "batch_stats"} trees of arrays.
    model_config: the `WEIGHT_FIELDS` of the model the variables belong to.
    source: a note on where the variables came from, kept in model.json.
    overwrite: replace an existing variables checkpoint at path (other directories are
      never removed).
  """
  path = os.path.abspath(os.fspath(path))
  unknown = sorted(set(model_config) - set(WEIGHT_FIELDS))
  if unknown:
    raise ValueError(f"model_config: unknown fields {unknown}; expected {WEIGHT_FIELDS}")
  if os.path.exists(path):
    if not overwrite:
      raise FileExistsError(f"{path} exists; choose another directory or pass overwrite "
                            "(--overwrite)")
    if not os.path.isfile(os.path.join(path, MODEL_FILE)):
      raise FileExistsError(f"{path} exists and is not a variables checkpoint (no {MODEL_FILE}); "
                            "not removing it")
    shutil.rmtree(path)
  os.makedirs(path)
  checkpointer = ocp.StandardCheckpointer()
  checkpointer.save(os.path.join(path, VARIABLES_SUBDIR),
                    {"params": variables["params"], "batch_stats": variables["batch_stats"]})
  checkpointer.wait_until_finished()
  with open(os.path.join(path, MODEL_FILE), "w") as f:
    json.dump({"format": _FORMAT, "model": dict(model_config), "source": source}, f, indent=2)


def _load_variables_checkpoint(path):
  model_file = os.path.join(path, MODEL_FILE)
  with open(model_file) as f:
    meta = json.load(f)
  if meta.get("format") != _FORMAT:
    raise ValueError(f"{model_file}: format {meta.get('format')!r}, expected {_FORMAT!r}")
  variables = ocp.StandardCheckpointer().restore(os.path.join(path, VARIABLES_SUBDIR))
  return variables, meta["model"]


def _load_torch(path):
  try:
    state_dict = pytorch.load_torch_checkpoint(path)
  except (OSError, EOFError, RuntimeError, pickle.UnpicklingError) as e:
    raise ValueError(f"{path}: not a readable PyTorch checkpoint ({type(e).__name__}: {e}); pass "
                     "a released .pth file, a variables checkpoint or a training workdir") from e
  variables, _ = pytorch.convert_state_dict(state_dict)
  return variables, {"max_disp": pytorch.RELEASE_MAX_DISP, "aggregation": RELEASE_MODEL["aggregation"]}


def load_variables(path):
  """Model variables and the model fields they belong to, from any checkpoint format.

  Args:
    path: a training checkpoint (a run's workdir, its checkpoints folder, or one step's
      folder: the latest step unless a step's folder is given), a variables checkpoint
      (`save_variables`), a weights file (`srh_jax.checkpoints.pretrained`, .npz), or a released PyTorch
      .pth file (converted on the fly; needs torch).

  Returns:
    (variables {"params", "batch_stats"}, model_config: the `WEIGHT_FIELDS` recorded).
  """
  path = os.path.abspath(os.path.expanduser(os.fspath(path)))
  if os.path.isfile(path) and path.endswith(".npz"):
    return pretrained.load(path)
  if os.path.isfile(path):
    return _load_torch(path)
  if os.path.isfile(os.path.join(path, MODEL_FILE)):
    return _load_variables_checkpoint(path)
  check_exists(path)
  try:
    _resolve(path)
  except FileNotFoundError as e:
    raise FileNotFoundError(f"{path} is neither a variables checkpoint (no {MODEL_FILE}) nor a "
                            f"training checkpoint ({e})") from None
  return _load_training_variables(path), weight_fields(load_config(path))


@functools.lru_cache(maxsize=4)
def random_variables(seed=0, **model_options):
  """Random variables in `SRHNet(**model_options)`'s layout, for timing and memory checks
  (srh-predict --random_init).

  Drawn directly from the tree's shapes (kernels normal with std 1/sqrt(fan_in), norm
  scales near 1, running variances in [1, 2]) without tracing the model, so they take
  seconds where `SRHNet().init` compiles the network; cached per arguments (the arrays are
  immutable). Not the release's initialisation: train from `SRHNet().init`.

  Returns:
    {"params", "batch_stats"} of jax arrays.
  """
  image = jax.ShapeDtypeStruct((1, 256, 256, 3), jnp.float32)
  shapes = jax.eval_shape(srhnet.SRHNet(**model_options).init, jax.random.key(0), image, image)
  leaves, treedef = jax.tree_util.tree_flatten_with_path(shapes)
  # numpy draws: jax.random would compile a kernel for every distinct shape.
  rng = np.random.default_rng(seed)
  values = []
  for path, leaf in leaves:
    name = path[-1].key
    if name == "kernel":
      value = rng.standard_normal(leaf.shape) / np.sqrt(np.prod(leaf.shape[:-1]))
    elif name == "var":
      value = rng.uniform(1.0, 2.0, leaf.shape)
    elif name == "scale":
      value = 1.0 + 0.1 * rng.standard_normal(leaf.shape)
    else:  # biases and running means
      value = 0.1 * rng.standard_normal(leaf.shape)
    values.append(jnp.asarray(value, leaf.dtype))
  return jax.tree_util.tree_unflatten(treedef, values)


def convert_torch_checkpoint(checkpoint_path, out_dir, *, max_disp=pytorch.RELEASE_MAX_DISP,
                             overwrite=False):
  """Converts a released .pth file into a variables checkpoint directory.

  Args:
    checkpoint_path: the authors' .pth file.
    out_dir: directory to write (see `save_variables`).
    max_disp: the disparity range the weights were trained with, recorded for reference.
    overwrite: replace an existing out_dir.

  Returns:
    (variables, dropped) as `pytorch.convert_state_dict` returns them.
  """
  variables, dropped = pytorch.convert_state_dict(
      pytorch.load_torch_checkpoint(checkpoint_path))
  save_variables(out_dir, variables, {"max_disp": max_disp, "aggregation": RELEASE_MODEL["aggregation"]},
                 source=f"converted from the PyTorch checkpoint {checkpoint_path}",
                 overwrite=overwrite)
  return variables, dropped


def main(argv=None):
  """`python -m srh_jax.checkpoints RELEASE.pth OUT_DIR`: writes a variables checkpoint."""
  parser = argparse.ArgumentParser(
      prog="python -m srh_jax.checkpoints",
      description="Converts the authors' released PyTorch checkpoint into a variables checkpoint.")
  parser.add_argument("checkpoint", help="the released .pth file")
  parser.add_argument("out_dir", help="directory for the converted variables checkpoint")
  parser.add_argument("--max_disp", type=int, default=pytorch.RELEASE_MAX_DISP,
                      help="disparity range the weights were trained with (default %(default)s)")
  parser.add_argument("--overwrite", action="store_true", help="replace an existing out_dir")
  args = parser.parse_args(argv)
  variables, dropped = convert_torch_checkpoint(args.checkpoint, args.out_dir,
                                                max_disp=args.max_disp, overwrite=args.overwrite)
  for module, count in dropped.items():
    print(f"dropped unused module {module} ({count:,} parameters)")
  count = sum(v.size for v in jax.tree.leaves(variables["params"]))
  print(f"wrote {args.out_dir}: {count:,} parameters")


if __name__ == "__main__":
  main()
