"""The frozen encoder: ``Encoder`` (RAE preprocessing + the DINOv2 ViT + optional RAE normalization),
its folder format (what ``rae-nwm convert dinov2`` writes) and batch encoding of image files.

    images [B, H, W, 3] in [0, 1]
      -> bicubic resize to 224x224 unless already 224 (torch ``F.interpolate``, no antialias)
      -> ImageNet mean/std -> ViT (``encoders.dinov2``) -> tokens

A Hugging Face DINOv2 folder is read through ``rae_nwm_jax.load_encoder`` (the name mapping lives
in ``convert/``, which this module does not import).
"""

from __future__ import annotations

import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from rae_nwm_jax import precision as precision_choice
from rae_nwm_jax.encoders import latent_stats
from rae_nwm_jax.encoders.dinov2 import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    MODES,
    RAE_IMAGE_SIZE,
    DinoV2,
    DinoV2Config,
    check_params,
    load_hf_config,
)
from rae_nwm_jax.encoders.resize import resize_bicubic
from rae_nwm_jax.errors import InputFileNotFoundError, InvalidInputError
from rae_nwm_jax.folders import MARKER, Provenance, folder_kind, read_folder, save_folder
from rae_nwm_jax.hub import resolve
from rae_nwm_jax.nn.policy import policy_for


def preprocess(images: jnp.ndarray, image_size: int | None) -> jnp.ndarray:
    """RGB ``[B, H, W, 3]`` in [0, 1] -> ImageNet-normalized ``[B, S, S, 3]``.

    Resized bicubically (torch ``F.interpolate``, align_corners=False, no antialias) to
    ``image_size`` unless it already is that size; ``image_size=None`` keeps the input size.
    """
    images = images.astype(jnp.float32)
    if image_size is not None and images.shape[1:3] != (image_size, image_size):
        images = resize_bicubic(images, (image_size, image_size))
    return (images - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)


def encode_images(params, stats, images, *, cfg: DinoV2Config, mode: str, image_size: int | None,
                  precision: str | None = None):
    """Images ``[B, H, W, 3]`` in [0, 1] -> tokens (see ``DinoV2``); ``stats = (mean, var)`` each
    ``[L|1, D]`` RAE-normalizes ``"rae"`` tokens, ``None`` leaves them as they are. ``precision``: a
    ``rae_nwm_jax.precision`` choice (None: the current one, read here, outside the compiled function)."""
    return _encode_images(params, stats, images, cfg=cfg, mode=mode, image_size=image_size,
                          precision=precision_choice.resolve(precision))


@functools.partial(jax.jit, static_argnames=("cfg", "mode", "image_size", "precision"))
def _encode_images(params, stats, images, *, cfg: DinoV2Config, mode: str, image_size: int | None, precision: str):
    # Preprocessing and normalization stay float32 under autocast: torch's interpolate is not on its lists.
    out = DinoV2(cfg, policy_for(precision)).apply({"params": params}, preprocess(images, image_size), mode=mode)
    if stats is not None:
        out = latent_stats.normalize(out, *stats)
    return out


class Encoder:
    """Frozen DINOv2 feature extractor: ``encode(images [B, H, W, 3] in [0, 1]) -> [B, L, D]``.

    ``image_size`` is what images are resized to before the ViT (224 for RAE-NWM); ``None`` feeds
    them at their own size, which must then be a multiple of ``patch_size``. ``stats`` (RAE
    ``(mean, var)`` in the authors' ``[D, h, w]`` layout) normalize ``"rae"`` tokens.
    ``matmul_precision`` (a ``jax.default_matmul_precision`` value) defaults to float32 matmuls so
    tokens match the PyTorch encoder on accelerators too; ``"default"`` trades that for speed. The
    ``rae_nwm_jax.precision`` choice in effect at each :meth:`encode` call picks float32 or torch's
    bf16 autocast (docs/protocol.md#precision); under autocast the ViT's matmuls take bf16 operands
    at their native precision and ``matmul_precision`` applies to the float32 resizes only.
    """

    def __init__(
        self,
        cfg: DinoV2Config,
        params: dict,
        stats=None,
        image_size: int | None = RAE_IMAGE_SIZE,
        matmul_precision: str = "highest",
    ):
        if image_size is not None and image_size % cfg.patch_size:
            raise InvalidInputError(f"image_size {image_size} is not a multiple of the patch size {cfg.patch_size}")
        self.cfg = cfg
        self.params = jax.device_put(params)
        self.image_size = image_size
        self.matmul_precision = matmul_precision
        self.raw_stats = stats
        self._token_stats: dict[tuple[int, int], tuple] = {}

    @property
    def patch_size(self) -> int:
        return self.cfg.patch_size

    @property
    def hidden_size(self) -> int:
        return self.cfg.hidden_size

    @classmethod
    def load(
        cls,
        path: str | Path,
        stats: str | Path | None = None,
        image_size: int | None = RAE_IMAGE_SIZE,
        matmul_precision: str = "highest",
    ) -> Encoder:
        """From a folder written by ``rae-nwm convert dinov2``: a local path, a Hugging Face repo id
        or ``hf://`` path (``rae_nwm_jax.hub``); ``rae_nwm_jax.load_encoder`` also reads Hugging
        Face DINOv2 folders.

        ``stats`` is a ``stat.pt``/``.npz`` file; without it the folder's ``stats.npz`` is used.
        """
        path = resolve(path, "encoder")
        if not path.is_dir():
            raise InputFileNotFoundError(f"encoder folder {path} does not exist")
        if folder_kind(path) != "encoder":
            raise InvalidInputError(f"{path} is not a converted encoder folder (no {MARKER}); read a "
                                    "Hugging Face folder with rae_nwm_jax.load_encoder, or convert it with "
                                    "`rae-nwm convert dinov2`")  # fmt: skip
        cfg, params = load_converted(path)
        return cls.from_params(cfg, params, path, stats, image_size, matmul_precision)

    @classmethod
    def from_params(cls, cfg: DinoV2Config, params: dict, folder: str | Path, stats=None,
                    image_size: int | None = RAE_IMAGE_SIZE, matmul_precision: str = "highest") -> Encoder:
        """An encoder of ``params``; ``stats`` a file, else ``folder/stats.npz`` if present."""
        if stats is None and (Path(folder) / "stats.npz").is_file():
            stats = Path(folder) / "stats.npz"
        loaded = latent_stats.load_stats(stats) if stats is not None else None
        return cls(cfg, params, loaded, image_size, matmul_precision)

    def __call__(self, images) -> jnp.ndarray:
        return self.encode(images)

    def encode(self, images, mode: str = "rae") -> jnp.ndarray:
        """Images ``[B, H, W, 3]`` float in [0, 1] -> ``[B, L, D]`` (rae) | ``[B, 1+R+L, D]`` (hf) | ``[B, D]`` (cls).

        Compiled once per (input shape, mode, ``rae_nwm_jax.precision`` choice) and reused.
        """
        if mode not in MODES:
            raise InvalidInputError(f"mode {mode!r} is not one of {MODES}")
        shape = tuple(np.shape(images))
        if len(shape) != 4 or shape[-1] != 3:
            raise InvalidInputError(f"images must be RGB [B, H, W, 3], got shape {shape}")
        if not jnp.issubdtype(getattr(images, "dtype", np.float32), jnp.floating):
            raise InvalidInputError(f"images must be float in [0, 1], got dtype {images.dtype}; divide uint8 images by 255")
        size = shape[1:3] if self.image_size is None else (self.image_size, self.image_size)
        if size[0] % self.patch_size or size[1] % self.patch_size:
            raise InvalidInputError(
                f"image size {size[0]}x{size[1]} is not a multiple of the patch size {self.patch_size}; "
                "resize the images (or let the encoder resize them)"
            )
        stats = self._stats_for((size[0] // self.patch_size, size[1] // self.patch_size)) if mode == "rae" else None
        with jax.default_matmul_precision(self.matmul_precision):  # part of the jit cache key
            return encode_images(self.params, stats, images, cfg=self.cfg, mode=mode, image_size=self.image_size)

    def _stats_for(self, grid: tuple[int, int]):
        if self.raw_stats is None:
            return None
        if grid not in self._token_stats:
            mean, var = (latent_stats.to_token_layout(s, grid, self.hidden_size) for s in self.raw_stats)
            self._token_stats[grid] = (jnp.asarray(mean), jnp.asarray(var))
        return self._token_stats[grid]


# ---------------------------------------------------------------------------------------------
# The converted folder (rae_nwm_jax.folders, kind "encoder"): the HF config.json, params/ and stats.npz.


def save_converted(out: str | Path, hf_config_json: str, params: dict, stats=None,
                   provenance: Provenance | None = None) -> None:
    """Write a converted encoder folder that ``Encoder.load`` reads (a conversion's ``provenance``
    adds the model card)."""
    out = save_folder(out, "encoder", hf_config_json, params, provenance)
    if stats is not None:
        latent_stats.save_stats(out / "stats.npz", *stats)


def load_converted(folder: str | Path) -> tuple[DinoV2Config, dict]:
    """``(cfg, params)`` from a folder written by ``save_converted``; shapes are checked against the config."""
    folder = Path(folder).absolute()
    cfg = load_hf_config(folder)
    _, params = read_folder(folder, "encoder")
    check_params(params, cfg, str(folder / "params"))
    return cfg, params


def encode_image_files(encoder: Encoder, paths, mode: str = "rae", batch_size: int = 16) -> np.ndarray:
    """Encode image files into one array ``[N, ...]`` in the order given (``rae-nwm encode``).

    Images are grouped by size and sent in batches of ``batch_size``; the last batch of a group is
    padded, so each image size compiles once.
    """
    from rae_nwm_jax.io_utils import load_rgb

    if batch_size < 1:
        raise InvalidInputError(f"batch_size must be >= 1, got {batch_size}")
    images = [load_rgb(p) for p in paths]
    if not images:
        raise InvalidInputError("no images were given")
    groups: dict[tuple[int, int], list[int]] = {}
    for i, im in enumerate(images):
        groups.setdefault(im.shape[:2], []).append(i)
    results: list = [None] * len(images)
    for (h, w), idx in groups.items():
        for start in range(0, len(idx), batch_size):
            chunk = idx[start : start + batch_size]
            batch = np.zeros((batch_size, h, w, 3), np.float32)
            batch[: len(chunk)] = [images[i] for i in chunk]
            try:
                out = np.asarray(encoder.encode(batch, mode=mode))
            except ValueError as e:
                raise InvalidInputError(f"{paths[chunk[0]]} ({w}x{h}): {e}") from e
            for j, i in enumerate(chunk):
                results[i] = out[j]
    shapes = {r.shape for r in results}
    if len(shapes) > 1:
        raise InvalidInputError(
            f"the images give tokens of different shapes {sorted(shapes)} (sizes differ and resizing is off); "
            "encode same-sized images together"
        )
    return np.stack(results)
