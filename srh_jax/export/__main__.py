"""`python -m srh_jax.export`: writes a serialised inference function (see stablehlo.main)."""

from srh_jax.export import stablehlo

if __name__ == "__main__":
  stablehlo.main()
