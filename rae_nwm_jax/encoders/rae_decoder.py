"""RAE pixel decoder (docs/protocol.md#rae-decoder): DINOv2 tokens ``[B, L, D]`` -> RGB ``[B, H, W, 3]``.

An MAE-style pre-LN ViT whose Flax names follow Hugging Face ``ViTMAELayer``
(``decoder_layers_i/{layernorm_before, attention/{query,key,value,output}, layernorm_after,
intermediate, output}``), plus ``decoder_embed``, ``trainable_cls_token``, ``decoder_norm`` and
``decoder_pred``. The fixed sin-cos ``decoder_pos_embed`` and the latent statistics live in the
``"constants"`` collection. Frozen: used for visualisation and pixel metrics only.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path

import einops
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from rae_nwm_jax.encoders.dinov2 import ACTIVATIONS
from rae_nwm_jax.encoders.latent_stats import denormalize
from rae_nwm_jax.folders import Provenance, read_folder, save_folder
from rae_nwm_jax.hub import resolve
from rae_nwm_jax.errors import InvalidInputError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclasses.dataclass(frozen=True)
class RAEDecoderConfig:
    """Defaults are the released ViT-XL decoder (256x256 output from 16x16 DINOv2-B tokens)."""

    in_dim: int = 768
    hidden: int = 1152
    depth: int = 28
    heads: int = 16
    mlp_dim: int = 4096
    patch: int = 16
    grid: int = 16
    channels: int = 3
    ln_eps: float = 1e-12
    hidden_act: str = "gelu"

    @property
    def image_size(self) -> int:
        return self.patch * self.grid

    def __post_init__(self):
        if self.hidden % self.heads:
            raise InvalidInputError(f"RAEDecoderConfig: hidden={self.hidden} is not divisible by heads={self.heads}")
        if self.hidden % 4:
            raise InvalidInputError(f"RAEDecoderConfig: hidden={self.hidden} must be divisible by 4 (2D sin-cos table)")
        if self.hidden_act not in ACTIVATIONS:
            raise InvalidInputError(f"RAEDecoderConfig: hidden_act={self.hidden_act!r}; supported: {sorted(ACTIVATIONS)}")

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2)

    @classmethod
    def from_dict(cls, d: dict) -> RAEDecoderConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise InvalidInputError(f"RAEDecoderConfig: unknown fields {unknown}; known: {sorted(known)}")
        return cls(**d)


def mae_sincos_pos_embed(dim: int, grid: int) -> np.ndarray:
    """MAE 2D sin-cos table with a zero CLS row, [1 + grid*grid, dim] float32.

    Layout of the original MAE code: channels ``[sin_w, cos_w, sin_h, cos_h]`` (meshgrid(w, h)),
    frequencies ``1 / 10000**(i / (dim/4))``, positions row-major (h, w).
    """
    h, w = np.meshgrid(np.arange(grid, dtype=np.float64), np.arange(grid, dtype=np.float64), indexing="ij")
    omega = 1.0 / 10000 ** (np.arange(dim // 4, dtype=np.float64) / (dim // 4))
    ew, eh = np.outer(w.reshape(-1), omega), np.outer(h.reshape(-1), omega)
    table = np.concatenate([np.sin(ew), np.cos(ew), np.sin(eh), np.cos(eh)], axis=1)
    return np.concatenate([np.zeros((1, dim)), table], axis=0).astype(np.float32)


class _Attention(nn.Module):
    cfg: RAEDecoderConfig

    @nn.compact
    def __call__(self, x):  # [B, L, H]
        heads, hd = self.cfg.heads, self.cfg.hidden // self.cfg.heads
        split = lambda t: einops.rearrange(t, "b l (h d) -> b l h d", h=heads)
        q = split(nn.Dense(self.cfg.hidden, name="query")(x))
        k = split(nn.Dense(self.cfg.hidden, name="key")(x))
        v = split(nn.Dense(self.cfg.hidden, name="value")(x))
        w = jax.nn.softmax(jnp.einsum("bqhd,bkhd->bhqk", q, k) * hd**-0.5, axis=-1)
        out = einops.rearrange(jnp.einsum("bhqk,bkhd->bqhd", w, v), "b l h d -> b l (h d)")
        return nn.Dense(self.cfg.hidden, name="output")(out)


class ViTMAELayer(nn.Module):
    """Pre-LN transformer layer: ``x += Attn(LN(x))``, ``x += MLP(LN(x))``."""

    cfg: RAEDecoderConfig

    @nn.compact
    def __call__(self, x):  # [B, L, H]
        ln = lambda name: nn.LayerNorm(epsilon=self.cfg.ln_eps, name=name)
        x = x + _Attention(self.cfg, name="attention")(ln("layernorm_before")(x))
        h = ACTIVATIONS[self.cfg.hidden_act](nn.Dense(self.cfg.mlp_dim, name="intermediate")(ln("layernorm_after")(x)))
        return x + nn.Dense(self.cfg.hidden, name="output")(h)


class RAEDecoder(nn.Module):
    """Tokens ``[B, L, in_dim]`` (already un-normalised) -> patch pixels ``[B, L, patch*patch*3]``."""

    cfg: RAEDecoderConfig

    @nn.compact
    def __call__(self, tokens):
        cfg = self.cfg
        x = nn.Dense(cfg.hidden, name="decoder_embed")(tokens)
        cls = self.param("trainable_cls_token", nn.initializers.zeros, (1, 1, cfg.hidden))
        x = jnp.concatenate([jnp.broadcast_to(cls, (x.shape[0], 1, cfg.hidden)), x], axis=1)
        pos = self.variable(
            "constants", "decoder_pos_embed", lambda: jnp.asarray(mae_sincos_pos_embed(cfg.hidden, cfg.grid))[None]
        )
        x = x + pos.value
        for i in range(cfg.depth):
            x = ViTMAELayer(cfg, name=f"decoder_layers_{i}")(x)
        x = nn.LayerNorm(epsilon=cfg.ln_eps, name="decoder_norm")(x)
        return nn.Dense(cfg.patch * cfg.patch * cfg.channels, name="decoder_pred")(x)[:, 1:]


def unpatchify(patches: jax.Array, grid: int, patch: int, channels: int = 3) -> jax.Array:
    """``[B, grid*grid, patch*patch*C]`` (per patch ordered row, column, channel) -> ``[B, H, W, C]``."""
    return einops.rearrange(patches, "b (h w) (p q c) -> b (h p) (w q) c", h=grid, w=grid, p=patch, q=patch, c=channels)


def decode_unclamped(cfg: RAEDecoderConfig, variables: dict, tokens: jax.Array) -> jax.Array:
    """:func:`decode` without the final clamp, ``[B, H, W, 3]``."""
    if tokens.ndim != 3 or tokens.shape[1:] != (cfg.grid * cfg.grid, cfg.in_dim):
        raise InvalidInputError(
            f"decode: tokens must be [B, {cfg.grid * cfg.grid}, {cfg.in_dim}] (channels-last), got {tuple(tokens.shape)}"
        )
    consts = variables.get("constants", {})
    if "latent_var" in consts:
        tokens = denormalize(tokens, consts["latent_mean"], consts["latent_var"])
    model_vars = {"params": variables["params"], "constants": {"decoder_pos_embed": consts["decoder_pos_embed"]}}
    img = unpatchify(RAEDecoder(cfg).apply(model_vars, tokens), cfg.grid, cfg.patch, cfg.channels)
    return img * jnp.asarray(IMAGENET_STD) + jnp.asarray(IMAGENET_MEAN)


@functools.partial(jax.jit, static_argnums=0)
def decode(cfg: RAEDecoderConfig, variables: dict, tokens: jax.Array) -> jax.Array:
    """Normalised DINOv2 tokens ``[B, L, D]`` -> images ``[B, H, W, 3]`` in [0, 1].

    Path (docs/protocol.md#rae-decoder): un-normalise with the latent statistics in ``variables["constants"]``
    (``latent_mean``, ``latent_var`` [L|1, D]; skipped when absent) -> decoder ->
    unpatchify -> ImageNet un-normalisation -> clamp.
    """
    return jnp.clip(decode_unclamped(cfg, variables, tokens), 0.0, 1.0)


def decoder_normalizes(variables: dict) -> bool:
    """Whether the decoder un-normalizes its input, i.e. reads RAE-normalized tokens: it was converted
    with latent statistics (``latent_var`` in its constants); without them :func:`decode` reads raw tokens."""
    return "latent_var" in variables.get("constants", {})


class DecoderNormalizationMismatch(InvalidInputError):
    """Tokens RAE-normalized but a decoder that reads raw ones, or the other way round: every decoded
    frame, and every image metric of it, would be wrong."""


def check_decoder_normalization(variables: dict, tokens_normalized: bool | None, tokens: str, decoder: str,
                                flag: str = "--ignore-decoder-normalization") -> None:
    """Refuse a decoder whose input normalization (:func:`decoder_normalizes`) is not the tokens'
    (``tokens_normalized``; None: unknown, nothing is checked). ``tokens`` and ``decoder`` name both
    sides in the message (e.g. "token cache CACHE", "DEC"); ``flag`` is the opt-out."""
    normalizes = decoder_normalizes(variables)
    if tokens_normalized is None or bool(tokens_normalized) == normalizes:
        return
    if tokens_normalized:
        raise DecoderNormalizationMismatch(
            f"the tokens of {tokens} are RAE-normalized, but the decoder {decoder} was converted without latent "
            "statistics (it decodes raw tokens): convert it with --stats (the statistics the tokens were normalized "
            f"with: `rae-nwm convert rae-decoder model.pt OUT --stats stat.pt`), or pass {flag}")
    raise DecoderNormalizationMismatch(
        f"the tokens of {tokens} are raw (un-normalized), but the decoder {decoder} was converted with latent "
        "statistics (it un-normalizes its input, so it reads RAE-normalized tokens): convert it without --stats, "
        f"or pass {flag}")


def init_rae_decoder(cfg: RAEDecoderConfig, key: jax.Array) -> dict:
    """Random-init variables ``{"params", "constants"}`` (constants: the sin-cos table only)."""
    return jax.jit(RAEDecoder(cfg).init)(key, jnp.zeros((1, cfg.grid * cfg.grid, cfg.in_dim), jnp.float32))


def save_rae_decoder(out_dir: str | Path, cfg: RAEDecoderConfig, variables: dict,
                     provenance: Provenance | None = None) -> Path:
    """Write the converted folder (``rae_nwm_jax.folders``, kind ``rae_decoder``): ``config.json`` +
    ``variables/`` (and the model card, given a conversion's ``provenance``)."""
    return save_folder(out_dir, "rae_decoder", cfg.to_json(), variables, provenance)


def load_rae_decoder(ckpt_dir: str | Path) -> tuple[RAEDecoderConfig, dict]:
    """Read what :func:`save_rae_decoder` (or ``rae-nwm convert rae-decoder``) wrote: a local path,
    a Hugging Face repo id or ``hf://`` path (``rae_nwm_jax.hub``)."""
    config, variables = read_folder(resolve(ckpt_dir, "RAE decoder"), "rae_decoder")
    return RAEDecoderConfig.from_dict(config), variables


def decode_token_file(decoder_dir: str | Path, tokens_path: str | Path, out_dir: str | Path, batch_size: int = 8):
    """``rae-nwm decode``: tokens ``.npy`` ``[N, L, D]`` (or one ``[L, D]``) -> ``out_dir/00000.png``...

    Returns the written paths. Tokens are the normalised latents the world model predicts.
    """
    from PIL import Image

    cfg, variables = load_rae_decoder(decoder_dir)
    tokens = np.load(tokens_path)
    tokens = tokens[None] if tokens.ndim == 2 else tokens
    if tokens.ndim != 3:
        raise InvalidInputError(f"{tokens_path}: expected tokens [N, L, D] or [L, D], got shape {tokens.shape}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for start in range(0, len(tokens), batch_size):
        images = np.asarray(decode(cfg, variables, jnp.asarray(tokens[start : start + batch_size], jnp.float32)))
        for i, img in enumerate(images):
            paths.append(out / f"{start + i:05d}.png")
            Image.fromarray(np.round(img * 255).astype(np.uint8)).save(paths[-1])
    return paths
