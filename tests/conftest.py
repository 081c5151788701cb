"""One persistent XLA compilation cache for the whole test session.

Many tests compile the same programs (the network at the tiny test sizes, random or converted
weights, in this process and in the train.py / srh-predict subprocesses they start): with the
cache, each compiles once per session. A fresh folder per session, removed at its end, unless
JAX_COMPILATION_CACHE_DIR is already set.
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

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")))


def pytest_unconfigure(config):
  del config
  if _OWN_CACHE:
    shutil.rmtree(_OWN_CACHE, ignore_errors=True)
