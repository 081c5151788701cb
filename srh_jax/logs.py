"""Console logs of the entry points: our own messages and every warning, library INFO off.

  logs.quiet_libraries(__file__)   # in train.py's / evaluate.py's main, after flags are parsed

Orbax's checkpoint manager and JAX's backend probing log dozens of INFO lines per run through
absl's handler, around the progress bar. They are dropped unless absl's --verbosity is above 0
(`--verbosity=1` or `-v 1` shows them, with DEBUG); warnings and errors always pass, from any
library.
"""

import logging
import os

from absl import logging as absl_logging

_PACKAGE = os.path.dirname(os.path.abspath(__file__))


class OwnInfoOnly(logging.Filter):
  """Passes records at WARNING and above, and lower ones logged from files under `roots`."""

  def __init__(self, roots):
    super().__init__()
    self._roots = tuple(os.path.abspath(r) for r in roots)

  def filter(self, record):
    if record.levelno >= logging.WARNING:
      return True
    path = os.path.abspath(record.pathname)
    return any(path == root or path.startswith(root + os.sep) for root in self._roots)


def quiet_libraries(*entry_points):
  """Keeps absl's handler to srh_jax's and `entry_points`' (file paths) records below WARNING,
  unless absl's verbosity asks for more than INFO. Idempotent."""
  if absl_logging.get_verbosity() > absl_logging.INFO:
    return
  handler = absl_logging.get_absl_handler()
  handler.filters = [f for f in handler.filters if not isinstance(f, OwnInfoOnly)]
  handler.addFilter(OwnInfoOnly((_PACKAGE,) + entry_points))
