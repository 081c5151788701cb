"""One persistent XLA compilation cache for the whole test session.

Many tests compile the same programs (the network at the tiny test sizes, random or converted
weights, in this process and in the train.py / srh-predict subprocesses they start): with the
cache, each compiles once per session. A fresh folder per session, removed at its end, unless
JAX_COMPILATION_CACHE_DIR is already set.

pytest-xdist runs each group of tests on one worker (`--dist loadgroup`, pyproject.toml): a group
is a test file, except the files that train tests/tiny_training.py's program, which are one
group, so that they run one after another and compile it once; on two workers at once, each
would compile it.
"""

import os
import shutil
import tempfile

_OWN_CACHE = None
if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
  _OWN_CACHE = tempfile.mkdtemp(prefix="srh_jax_test_xla_cache_")
  os.environ["JAX_COMPILATION_CACHE_DIR"] = _OWN_CACHE  # read by subprocesses' jax too
  os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")

# pylint: disable=wrong-import-position
import jax
import pytest

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")))


# The files whose training loops and train.py runs build tests/tiny_training.py's train step.
TINY_TRAINING_FILES = ("test_portable.py", "test_train.py", "test_train_faults.py")


def pytest_configure(config):
  # Registered by pytest-xdist too; here for runs without it (-p no:xdist).
  config.addinivalue_line("markers", "xdist_group(name): the pytest-xdist worker group")


def pytest_collection_modifyitems(items):
  for item in items:
    name = item.path.name
    group = "tiny_training" if name in TINY_TRAINING_FILES else name
    item.add_marker(pytest.mark.xdist_group(group))


@pytest.fixture(scope="module")
def level_0_compiles():
  """The programs of the module that uses it compile at XLA's optimisation level 0.

  For the files whose programs are small or run once (tests/test_models.py, test_onednn.py,
  test_release_parity.py): there compiling is most of their cost, and level 0 halves it while
  they run a few times slower. Measured beside a training run on the 2-core machine (user CPU):
  test_models.py 393 s against 593 s at the default level, test_onednn.py and
  test_release_parity.py 171 s against 227 s; a 7-step sweep's gradient on 8x12 maps compiles
  in 22 s against 46 s and runs in 1.6 s against 0.5 s. Not for train.py's steps at the test
  size, which run more than they compile: one 3-step run of tests/test_multihost.py's config
  took 110 s against 90 s at level 0.
  """
  was = jax.config.read("jax_disable_most_optimizations")
  jax.config.update("jax_disable_most_optimizations", True)
  yield
  jax.config.update("jax_disable_most_optimizations", was)


def pytest_unconfigure(config):
  del config
  if _OWN_CACHE:
    shutil.rmtree(_OWN_CACHE, ignore_errors=True)
