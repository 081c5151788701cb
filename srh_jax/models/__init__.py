"""SRH-Net and its ablation baselines as Flax modules; one file per pipeline stage."""

from srh_jax.models.srhnet import SRHNet
