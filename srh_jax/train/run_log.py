"""The JSON-lines logs of a training run (metrics.jsonl, eval_metrics.jsonl): one record a line.

  run_log.append(path, {"step": 10, "loss": 0.5})
  records = run_log.read(path)
  run_log.truncate(path, last_step=8)   # on resume: drop what came after the checkpoint

Records are strict JSON (non-finite numbers are written as null), appended one line at a time,
and read tolerantly: a torn last line, all a crash during an append can leave, is dropped with a
warning naming the file. Rewrites go to a temporary file that then replaces the log, so a crash
during one leaves the old log or the new one, never a mixture.
"""

import json
import math
import os

from absl import logging


def finite(value):
  """`value` (nested dicts, lists and numbers) with every non-finite float replaced by None,
  so that `json.dumps(..., allow_nan=False)` writes strict JSON."""
  if isinstance(value, dict):
    return {k: finite(v) for k, v in value.items()}
  if isinstance(value, (list, tuple)):
    return [finite(v) for v in value]
  if isinstance(value, float) and not math.isfinite(value):
    return None
  return value


def _line(record):
  """A record as one line of strict JSON; non-finite floats (older logs hold them too) as null."""
  return json.dumps(finite(record), allow_nan=False) + "\n"


def append(path, record):
  """Appends one record (a dict of JSON values; non-finite floats become null) as a line."""
  with open(path, "a") as f:
    f.write(_line(record))


def read(path):
  """The records of a log.

  Args:
    path: a JSON-lines file of objects with an integer "step".

  Returns:
    list of dicts, in file order; [] when the file does not exist.

  Raises:
    ValueError: a line other than the last is not such a record (the message names the file
      and the line).
  """
  if not os.path.exists(path):
    return []
  with open(path, "rb") as f:
    lines = f.read().split(b"\n")
  records = []
  for number, line in enumerate(lines, 1):
    if not line.strip():
      continue
    try:
      record = json.loads(line)
      if not isinstance(record, dict) or not isinstance(record.get("step"), int):
        raise ValueError("not an object with an integer 'step'")
    except ValueError as e:  # json.JSONDecodeError and UnicodeDecodeError are ValueErrors
      if any(rest.strip() for rest in lines[number:]):
        raise ValueError(f"{path}:{number}: not a JSON record with a 'step' ({e}); fix or delete "
                         "the line") from None
      logging.warning("%s:%d: dropped a torn last line (%d bytes)", path, number, len(line))
      continue
    records.append(record)
  return records


def truncate(path, last_step):
  """Rewrites a log without its records beyond `last_step` (or torn), atomically.

  Args:
    path: the log; nothing happens when it does not exist.
    last_step: the step of the checkpoint a resumed run starts from.
  """
  if not os.path.exists(path):
    return
  records = [r for r in read(path) if r["step"] <= last_step]
  temporary = path + ".tmp"
  with open(temporary, "w") as f:
    f.writelines(map(_line, records))
    f.flush()
    os.fsync(f.fileno())
  os.replace(temporary, path)
