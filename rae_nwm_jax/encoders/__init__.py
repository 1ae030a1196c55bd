"""State encoders: DINOv2 feature interface (``dinov2``) and RAE latent statistics (``latent_stats``)."""

from rae_nwm_jax.encoders.dinov2 import DinoV2, DinoV2Config, Encoder

__all__ = ["DinoV2", "DinoV2Config", "Encoder"]
