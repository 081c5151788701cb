"""The weights trained in this project, shipped inside the package, and their loader.

  variables, model_config = srh_jax.checkpoints.pretrained.load()
  disparity = srh_jax.predict(variables, left_uint8, right_uint8, max_disp=192)

`srh-predict` and `python -m srh_jax.export` use them when no --checkpoint is given, and
`srh_jax.checkpoints.load_variables` reads any file of this format. How they were trained and
what they score is the README's model card; the file records its own provenance (`info()`).

Packaging them from a training run (the recipe is configs/pretrain.py):

  python -m srh_jax.checkpoints.package --checkpoint RUN_WORKDIR

Format: one .npz file holding every leaf of "params" and "batch_stats" under its '/'-joined
path ("params/feature/firstconv_0/conv/kernel", ...) and "meta", a JSON string with the format
name, the model fields (`formats.WEIGHT_FIELDS`) and the provenance.
"""

import json
import os
import pathlib

import flax.traverse_util
import numpy as np

WEIGHTS = pathlib.Path(__file__).with_name("weights") / "srhnet_synthetic.npz"
FORMAT = "srh-jax weights npz"
_COLLECTIONS = ("params", "batch_stats")


def save(path, variables, model_config, provenance):
  """Writes variables, model fields and provenance as one compressed .npz file (atomically).

  Args:
    path: the .npz file to write.
    variables: {"params", "batch_stats"} trees of arrays.
    model_config: the model fields the variables belong to ({"max_disp", "aggregation", "batch_norm"}).
    provenance: JSON-serialisable dict (run, step, data, validation figures).
  """
  arrays = {}
  for collection in _COLLECTIONS:
    flat = flax.traverse_util.flatten_dict(variables[collection], sep="/")
    arrays.update({f"{collection}/{k}": np.asarray(v, np.float32) for k, v in flat.items()})
  meta = {"format": FORMAT, "model": dict(model_config), "provenance": provenance}
  arrays["meta"] = np.array(json.dumps(meta, allow_nan=False))
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  partial = path.with_name(path.name + ".partial")
  with open(partial, "wb") as f:
    np.savez_compressed(f, **arrays)
  os.replace(partial, path)


def _read(path):
  path = pathlib.Path(path)
  if not path.is_file():
    shipped = (" (the shipped weights are missing from this installation: reinstall, or pass a "
               "checkpoint)")
    raise FileNotFoundError(f"weights file {path} does not exist"
                            f"{shipped if path == WEIGHTS else ''}")
  try:
    with np.load(path, allow_pickle=False) as data:
      contents = {k: data[k] for k in data.files}
    meta = json.loads(str(contents.pop("meta")))
  except (OSError, ValueError, KeyError) as e:
    raise ValueError(f"{path}: not an srh-jax weights file ({type(e).__name__}: {e})") from e
  if meta.get("format") != FORMAT:
    raise ValueError(f"{path}: format {meta.get('format')!r}, expected {FORMAT!r}")
  return contents, meta


def load(path=WEIGHTS):
  """Variables and model fields from a weights file (by default the shipped one).

  Args:
    path: a file written by `save`.

  Returns:
    (variables {"params", "batch_stats"} of numpy arrays, model_config dict).

  Raises:
    FileNotFoundError: no such file. ValueError: not a weights file, or one without every
      collection.
  """
  contents, meta = _read(path)
  variables = {}
  for collection in _COLLECTIONS:
    prefix = collection + "/"
    flat = {k[len(prefix):]: v for k, v in contents.items() if k.startswith(prefix)}
    if not flat:
      raise ValueError(f"{path}: holds no {collection!r} arrays")
    variables[collection] = flax.traverse_util.unflatten_dict(flat, sep="/")
  return variables, meta["model"]


def info(path=WEIGHTS):
  """The provenance dict a weights file records (training run, step, validation figures)."""
  return _read(path)[1]["provenance"]
