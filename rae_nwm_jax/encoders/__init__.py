"""State encoders: the DINOv2 ViT (``dinov2``), the ``Encoder`` wrapper and its folder format
(``encoder``), torch-exact resizing (``resize``), RAE latent statistics (``latent_stats``) and the
RAE decoder (``rae_decoder``)."""

from rae_nwm_jax.encoders.dinov2 import DinoV2, DinoV2Config
from rae_nwm_jax.encoders.encoder import Encoder

__all__ = ["DinoV2", "DinoV2Config", "Encoder"]
