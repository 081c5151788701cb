"""Tests for srh_jax/train/run_log.py: strict JSON out, torn lines tolerated, atomic rewrites."""

import json
import logging
import os

import pytest

from srh_jax.train import run_log


def _strict(line):
  def refuse(constant):
    raise ValueError(f"non-standard JSON constant {constant}")
  return json.loads(line, parse_constant=refuse)


def test_non_finite_values_are_written_as_null(tmp_path):
  path = str(tmp_path / "metrics.jsonl")
  run_log.append(path, {"step": 1, "loss": float("nan"), "learning_rate": float("inf"), "n": 3})
  run_log.append(path, {"step": 2, "loss": 0.5, "learning_rate": -float("inf"), "n": 4})
  with open(path) as f:
    lines = f.read().splitlines()
  assert [_strict(line) for line in lines] == [
      {"step": 1, "loss": None, "learning_rate": None, "n": 3},
      {"step": 2, "loss": 0.5, "learning_rate": None, "n": 4}]


def test_torn_last_line_is_dropped_with_a_warning(tmp_path, caplog):
  path = str(tmp_path / "metrics.jsonl")
  with open(path, "w") as f:
    f.write('{"step": 1, "loss": 1.0}\n{"step": 2, "loss": 0.5}\n{"step": 3, "lo')
  with caplog.at_level(logging.WARNING):
    assert [r["step"] for r in run_log.read(path)] == [1, 2]
  assert "metrics.jsonl:3: dropped a torn last line" in caplog.text
  run_log.truncate(path, last_step=2)
  with open(path) as f:
    assert [_strict(line)["step"] for line in f] == [1, 2]
  assert os.listdir(tmp_path) == ["metrics.jsonl"]  # the temporary file was renamed


def test_truncate_drops_later_steps_and_rewrites_old_infinity_as_null(tmp_path):
  path = str(tmp_path / "metrics.jsonl")
  with open(path, "w") as f:  # as older versions wrote it
    f.write('{"step": 1, "learning_rate": Infinity}\n{"step": 2}\n{"step": 3}\n')
  run_log.truncate(path, last_step=2)
  with open(path) as f:
    assert [_strict(line) for line in f] == [{"step": 1, "learning_rate": None}, {"step": 2}]


def test_a_bad_line_before_the_end_names_the_file_and_line(tmp_path):
  path = str(tmp_path / "metrics.jsonl")
  with open(path, "w") as f:
    f.write('{"step": 1}\n{"step": 2, oops\n{"step": 3}\n')
  with pytest.raises(ValueError, match=r"metrics.jsonl:2: not a JSON record"):
    run_log.read(path)
  with open(path, "w") as f:
    f.write('{"step": 1}\n[1, 2]\n{"step": 3}\n')
  with pytest.raises(ValueError, match=r"metrics.jsonl:2: .*integer 'step'"):
    run_log.truncate(path, 3)


def test_missing_log_reads_empty(tmp_path):
  assert run_log.read(str(tmp_path / "none.jsonl")) == []
  run_log.truncate(str(tmp_path / "none.jsonl"), 5)
  assert not os.listdir(tmp_path)


def test_finite_replaces_nested_non_finite_values():
  value = {"epe": float("nan"), "pooled": {"bad1": float("inf"), "ok": 1.5},
           "list": [1.0, float("-inf")], "name": "x", "n": 3}
  assert run_log.finite(value) == {"epe": None, "pooled": {"bad1": None, "ok": 1.5},
                                   "list": [1.0, None], "name": "x", "n": 3}
