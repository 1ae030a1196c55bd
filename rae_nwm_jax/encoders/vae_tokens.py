"""The SD-VAE behind the encoder interface the runners use (docs/protocol.md#nwm-baseline).

``cache-tokens``, ``eval --encoder``, ``serve``, ``navigate`` and the notebook call an encoder as
``encoder.encode(images [B, H, W, 3] in [0, 1]) -> tokens [B, L, D]`` and read its ``image_size``,
``patch_size``, ``hidden_size`` and ``raw_stats`` (``encoders.encoder.Encoder``, DINOv2's). For NWM the
"encoder" is the SD-VAE: tokens are the 4-channel latent frame ``[B, (S/8)^2, 4]`` scaled by 0.18215,
its "patch" is the VAE's 8-pixel downsampling, and there are no RAE statistics (the scaling factor
is the VAE's own normalization).

NWM encodes with ``latent_dist.sample()``, a fresh posterior draw at every call; a token cache
stores one array per frame, so this encoder gives the posterior **mean** by default (deterministic,
reproducible caches); ``mode="sample"`` with a seed draws as NWM does.
"""

from __future__ import annotations

import jax
import numpy as np

from rae_nwm_jax.encoders.resize import resize_bicubic
from rae_nwm_jax.encoders.sd_vae import SDVAE, encode_tokens
from rae_nwm_jax.errors import InvalidInputError

NWM_IMAGE_SIZE = 224  # NWM's config image_size: 28 x 28 latents


class VAETokenEncoder:
    """``encode(images [B, H, W, 3] in [0, 1]) -> [B, L, C]`` SD-VAE latent tokens (module docstring).

    ``image_size``: images of another size are resized bicubically to it first (as ``Encoder`` does;
    the runners' frames already come at it); None keeps their size (a multiple of 8).
    ``mode``: ``"mean"`` (default) or ``"sample"`` (NWM's draw; ``seed`` fixes the draws, one key per call).
    """

    raw_stats = None  # no RAE latent statistics: the VAE's scaling factor normalizes its latents

    def __init__(self, vae: SDVAE, image_size: int | None = NWM_IMAGE_SIZE, mode: str = "mean", seed: int = 0):
        if image_size is not None and image_size % vae.downsample:
            raise InvalidInputError(f"image_size {image_size} is not a multiple of the VAE's downsampling {vae.downsample}")
        if mode not in ("mean", "sample"):
            raise InvalidInputError(f"mode {mode!r} is not 'mean' or 'sample'")
        self.vae, self.image_size, self.mode = vae, image_size, mode
        self._key, self._calls = jax.random.key(seed), 0

    @property
    def patch_size(self) -> int:
        """Pixels per token along each side (the VAE's downsampling, 8)."""
        return self.vae.downsample

    @property
    def hidden_size(self) -> int:
        """Token channels (the latent channels, 4)."""
        return self.vae.latent_channels

    def __call__(self, images):
        return self.encode(images)

    def encode(self, images, mode: str = "rae"):
        """Images ``[B, H, W, 3]`` float in [0, 1] -> tokens ``[B, L, C]``. ``mode`` is the DINOv2
        encoder's layout argument: only its default (patch tokens, here latent tokens) exists."""
        if mode != "rae":
            raise InvalidInputError(f"the SD-VAE gives latent tokens only; mode {mode!r} is a DINOv2 layout")
        shape = tuple(np.shape(images))
        if len(shape) != 4 or shape[-1] != 3:
            raise InvalidInputError(f"images must be RGB [B, H, W, 3], got shape {shape}")
        images = self._sized(np.asarray(images, np.float32))
        if self.mode == "mean":
            return self.vae.encode(images)
        self._calls += 1
        return self.vae.encode(images, mode="sample", key=jax.random.fold_in(self._key, self._calls))

    def encode_traced(self, variables: dict, images):
        """:meth:`encode`'s posterior-mean path as a traceable function of the VAE ``variables`` (the
        exported planner passes its own copy): resized to ``image_size``, then ``encode_tokens``."""
        with jax.default_matmul_precision(self.vae.matmul_precision):
            return encode_tokens(variables, self._sized(images), None, cfg=self.vae.cfg, mode="mean")

    def _sized(self, images):
        size = (self.image_size, self.image_size)
        return images if self.image_size is None or images.shape[1:3] == size else resize_bicubic(images, size)

    def decode(self, tokens):
        """Tokens ``[B, L, C]`` -> images ``[B, 8h, 8w, 3]`` in [0, 1] (``SDVAE.decode``)."""
        return self.vae.decode(tokens)
