"""Orbax checkpoints of a training run: train state, config and the data iterator's position.

  ckpt = checkpoints.Checkpointer(workdir + "/checkpoints", keep=3)
  ckpt.save(step, state, config, data_state)
  state, config_dict, data_state = ckpt.restore(abstract_state)       # latest step
  variables = checkpoints.load_variables(path)                          # for evaluation

Each step's folder holds three items: "state" (the train state pytree), "config" (the run's
ConfigDict as JSON) and "data" (the input iterator's get_state(), as JSON; bytes are stored
base64-encoded) so that a resumed run sees exactly the batches it would have seen.
"""

import base64
import json
import os

import jax
import numpy as np
import orbax.checkpoint as ocp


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
  """

  def __init__(self, directory, keep=3):
    if keep < 1:
      raise ValueError(f"config.keep_checkpoints must be at least 1, got {keep}")
    self.directory = os.path.abspath(directory)
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True)
    self._manager = ocp.CheckpointManager(self.directory, options=options)

  def latest_step(self):
    """The step of the newest checkpoint, or None if there is none."""
    return self._manager.latest_step()

  def save(self, step, state, config, data_state):
    """Saves a checkpoint (asynchronously; `wait` or `close` to be sure it is on disk).

    Args:
      step: int, the number of optimizer steps taken.
      state: the train state pytree.
      config: the run's ml_collections.ConfigDict.
      data_state: the input iterator's get_state().
    """
    self._manager.save(int(step), force=True, args=ocp.args.Composite(
        state=ocp.args.StandardSave(state),
        config=ocp.args.JsonSave(json.loads(config.to_json_best_effort())),
        data=ocp.args.JsonSave(encode_data_state(data_state))))

  def restore(self, abstract_state, step=None):
    """Restores a checkpoint into the structure, shapes and shardings of `abstract_state`.

    Args:
      abstract_state: pytree of jax.ShapeDtypeStruct (with shardings) like the train state.
      step: which step; default the latest.

    Returns:
      (state, config as a dict, data iterator state).
    """
    step = self.latest_step() if step is None else step
    if step is None:
      raise FileNotFoundError(f"no checkpoint in {self.directory}")
    restored = self._manager.restore(step, args=ocp.args.Composite(
        state=ocp.args.StandardRestore(abstract_state),
        config=ocp.args.JsonRestore(),
        data=ocp.args.JsonRestore()))
    return restored["state"], restored["config"], decode_data_state(restored["data"])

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


def load_variables(path):
  """The model variables of a training checkpoint, on the default device.

  Args:
    path: a run's workdir, its checkpoints folder, or one step's folder (.../checkpoints/1000).

  Returns:
    ({"params": ..., "batch_stats": ...}, step).
  """
  directory, step = _resolve(path)
  state_path = os.path.join(directory, str(step), "state")
  checkpointer = ocp.PyTreeCheckpointer()
  tree = checkpointer.metadata(state_path).item_metadata.tree
  sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
  abstract = {key: jax.tree.map(lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=sharding),
                                tree[key]) for key in ("params", "batch_stats")}
  variables = checkpointer.restore(state_path, args=ocp.args.PyTreeRestore(
      abstract, restore_args=ocp.checkpoint_utils.construct_restore_args(abstract),
      partial_restore=True))
  return variables, step
