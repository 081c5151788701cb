"""One persistent XLA compilation cache for the whole test session, and the files that share it.

Many tests compile the same programs (the network at the tiny test sizes, random or converted
weights, in this process and in the train.py / srh-predict subprocesses they start): with the
cache, each compiles once per session. A fresh folder per session, removed at its end, unless
JAX_COMPILATION_CACHE_DIR is already set.

pytest-xdist hands whole groups to its workers (`--dist loadgroup`, pyproject.toml): each test
file is a group, except the files that train tests/tiny_training.py's step, which are one, so
that one worker runs them one after another and the step compiles once rather than once on each
worker at the same time.
"""

import os
import shutil
import tempfile

import pytest

_OWN_CACHE = None
if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
  _OWN_CACHE = tempfile.mkdtemp(prefix="srh_jax_test_xla_cache_")
  os.environ["JAX_COMPILATION_CACHE_DIR"] = _OWN_CACHE  # read by subprocesses' jax too
  os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")

# pylint: disable=wrong-import-position
import jax

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")))


_TINY_TRAINING_FILES = ("test_portable.py", "test_train.py", "test_train_faults.py")


def pytest_configure(config):
  # Registered here too: pytest-xdist registers it, but the suite also runs without it.
  config.addinivalue_line("markers", "xdist_group(name): tests one pytest-xdist worker runs")


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(items):
  for item in items:
    name = item.path.name
    item.add_marker(pytest.mark.xdist_group("tiny_training" if name in _TINY_TRAINING_FILES
                                            else name))


def pytest_unconfigure(config):
  del config
  if _OWN_CACHE:
    shutil.rmtree(_OWN_CACHE, ignore_errors=True)
