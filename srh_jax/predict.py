"""`python -m srh_jax.predict LEFT RIGHT --checkpoint DIR ...`: see srh_jax.inference.main.

Only an entry point: `srh_jax.predict` is the predict function (bound in srh_jax/__init__).
"""

from srh_jax import inference

if __name__ == "__main__":
  inference.main()
