"""`python -m srh_jax.checkpoints RELEASE.pth OUT_DIR`: converts the released PyTorch weights."""

from srh_jax.checkpoints import formats

if __name__ == "__main__":
  formats.main()
