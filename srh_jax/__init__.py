"""srh-jax: SRH-Net (Stacked Recurrent Hourglass Network for stereo matching) in JAX/Flax."""

from srh_jax.inference import predict
from srh_jax.models import SRHNet

__version__ = "0.1.0"
