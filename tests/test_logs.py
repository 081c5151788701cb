"""Tests for srh_jax/logs.py: library INFO dropped, ours and every warning kept."""

import logging
import os

from absl import logging as absl_logging

from srh_jax import logs


def _record(path, level):
  return logging.LogRecord("absl", level, path, 1, "message", None, None)


def test_only_our_info_passes_and_every_warning():
  entry = os.path.abspath("train.py")
  keep = logs.OwnInfoOnly([os.path.dirname(logs.__file__), entry])
  library = "/usr/lib/python3/site-packages/orbax/checkpoint/checkpoint_manager.py"
  assert not keep.filter(_record(library, logging.INFO))
  assert not keep.filter(_record(library, logging.DEBUG))
  assert keep.filter(_record(library, logging.WARNING))
  assert keep.filter(_record(logs.__file__, logging.INFO))
  assert keep.filter(_record(entry, logging.INFO))
  # A sibling folder whose name starts like the package's is not the package.
  assert not keep.filter(_record(os.path.dirname(logs.__file__) + "_extra/x.py", logging.INFO))


def test_installed_on_absl_s_handler_unless_verbose():
  handler = absl_logging.get_absl_handler()
  before = list(handler.filters)
  verbosity = absl_logging.get_verbosity()
  try:
    absl_logging.set_verbosity(absl_logging.INFO)
    logs.quiet_libraries()
    logs.quiet_libraries()
    assert sum(isinstance(f, logs.OwnInfoOnly) for f in handler.filters) == 1
    handler.filters = before
    absl_logging.set_verbosity(absl_logging.DEBUG)
    logs.quiet_libraries()
    assert not any(isinstance(f, logs.OwnInfoOnly) for f in handler.filters)
  finally:
    handler.filters = before
    absl_logging.set_verbosity(verbosity)
