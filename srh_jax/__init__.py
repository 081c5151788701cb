"""srh-jax: SRH-Net (Stacked Recurrent Hourglass Network for stereo matching) in JAX/Flax."""

import importlib

__version__ = "0.1.0"

# Imported on first use, so that processes that only need srh_jax.data (grain's loading
# workers) do not load Flax and the model (grain itself imports JAX): each starts sooner.
_LAZY = {"predict": "srh_jax.inference", "SRHNet": "srh_jax.models"}


def __getattr__(name):
  if name in _LAZY:
    return getattr(importlib.import_module(_LAZY[name]), name)
  raise AttributeError(f"module 'srh_jax' has no attribute {name!r}")
