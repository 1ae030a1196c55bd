"""The Stable Diffusion VAE (diffusers ``AutoencoderKL``; ``stabilityai/sd-vae-ft-ema``, NWM's tokenizer) in Flax.

    images [N, H, W, 3] in [0, 1] -> x2 - 1 -> encoder -> quant_conv -> (mean, logvar) [N, H/f, W/f, C]
      -> mean | mean + exp(logvar / 2) * eps -> x scaling_factor -> tokens [N, (H/f)*(W/f), C]
    tokens -> / scaling_factor -> post_quant_conv -> decoder -> clip to [-1, 1] -> (x + 1) / 2

``f = 2**(len(block_out_channels) - 1)`` (8 for sd-vae-ft-ema) and ``C = latent_channels`` (4). This is
NWM's use of the VAE (facebookresearch/nwm: images normalised with mean 0.5, std 0.5 in ``misc.transform``;
``vae.encode(x).latent_dist.sample().mul_(0.18215)``; ``vae.decode(z / 0.18215).sample`` clipped to
[-1, 1]). Tokens follow this project's convention: row-major (h, w), channels-last.

Layers follow diffusers' ``Encoder``/``Decoder`` of ``AutoencoderKL`` (ResnetBlock2D without a time
embedding, a one-head mid-block attention with a residual, GroupNorm eps 1e-6, SiLU), channels-last
(NHWC, kernels HWIO). Flax names mirror the diffusers state-dict names
(``encoder/down_blocks_0_resnets_1/conv2`` for ``encoder.down_blocks.0.resnets.1.conv2``); the mapping
itself lives in ``convert/diffusers_vae.py``, which this module does not import.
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

from rae_nwm_jax.errors import InvalidInputError, UnknownKeyError
from rae_nwm_jax.folders import Provenance, check_folder, read_config, restore_arrays, save_folder
from rae_nwm_jax.hub import resolve

GN_EPS = 1e-6  # every GroupNorm of diffusers' VAE Encoder/Decoder (resnets, attention, conv_norm_out)
LOGVAR_RANGE = (-30.0, 20.0)  # diffusers DiagonalGaussianDistribution clamps logvar to this
MODES = ("mean", "sample")

# diffusers AutoencoderKL config keys that select an architecture or behaviour this module does not
# implement: key -> (the supported values, why). Keys starting with "_" are diffusers bookkeeping.
_SUPPORTED = {
    "act_fn": (("silu", "swish"), "the activation of every block (diffusers maps both names to SiLU)"),
    "mid_block_add_attention": ((True,), "the mid-block attention of encoder and decoder"),
    "use_quant_conv": ((True,), "the 1x1 quant_conv after the encoder"),
    "use_post_quant_conv": ((True,), "the 1x1 post_quant_conv before the decoder"),
    "shift_factor": ((None,), "a latent shift (SD3/Flux VAEs); tokens here are only scaled"),
    "latents_mean": ((None,), "per-channel latent statistics (used by other VAEs' pipelines)"),
    "latents_std": ((None,), "per-channel latent statistics (used by other VAEs' pipelines)"),
}
# Read and checked for type only: force_upcast tells diffusers pipelines to run the VAE in float32
# under fp16, and this module always computes in float32.
_ACCEPTED = {"force_upcast": bool}
_BLOCK_TYPES = {"down_block_types": "DownEncoderBlock2D", "up_block_types": "UpDecoderBlock2D"}
_CLASS_NAME = "AutoencoderKL"


@dataclasses.dataclass(frozen=True)
class SDVAEConfig:
    """The architecture of a diffusers ``AutoencoderKL`` with plain Down/UpDecoder blocks.

    Defaults are diffusers' ``AutoencoderKL.__init__`` defaults (so a ``config.json`` that omits a key
    reads as diffusers reads it); :data:`SD_VAE_FT_EMA` is the sd-vae-ft-ema architecture.
    """

    in_channels: int = 3  # image channels in
    out_channels: int = 3  # image channels out
    latent_channels: int = 4  # C of the latent / token
    block_out_channels: tuple[int, ...] = (64,)  # encoder block widths; the decoder runs them reversed
    layers_per_block: int = 1  # resnets per encoder block (decoder blocks have one more)
    norm_num_groups: int = 32  # GroupNorm groups of every norm
    sample_size: int | tuple[int, ...] = 32  # diffusers' tiling hint, recorded only
    scaling_factor: float = 0.18215  # tokens = latent * scaling_factor (Stable Diffusion's latent scale)

    def __post_init__(self):
        object.__setattr__(self, "block_out_channels", tuple(int(c) for c in self.block_out_channels))
        if isinstance(self.sample_size, (list, tuple)):
            object.__setattr__(self, "sample_size", tuple(int(s) for s in self.sample_size))
        ints = {"in_channels": self.in_channels, "out_channels": self.out_channels,
                "latent_channels": self.latent_channels, "layers_per_block": self.layers_per_block,
                "norm_num_groups": self.norm_num_groups}
        bad = {k: v for k, v in ints.items() if not isinstance(v, int) or isinstance(v, bool) or v < 1}
        if bad:
            raise InvalidInputError(f"SDVAEConfig: these fields must be positive integers: {bad}")
        if not self.block_out_channels:
            raise InvalidInputError("SDVAEConfig: block_out_channels is empty; give one width per block")
        odd = [c for c in self.block_out_channels if c % self.norm_num_groups]
        if odd:
            raise InvalidInputError(f"SDVAEConfig: block_out_channels {odd} are not divisible by "
                                    f"norm_num_groups={self.norm_num_groups} (GroupNorm)")
        if not isinstance(self.scaling_factor, (int, float)) or isinstance(self.scaling_factor, bool) \
                or not self.scaling_factor > 0:
            raise InvalidInputError(f"SDVAEConfig: scaling_factor must be a positive number, "
                                    f"got {self.scaling_factor!r}")

    @property
    def downsample(self) -> int:
        """Image pixels per latent cell along each side: one stride-2 conv per block but the last."""
        return 2 ** (len(self.block_out_channels) - 1)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2)

    @classmethod
    def from_dict(cls, d: dict, where: str = "config") -> SDVAEConfig:
        """From a diffusers ``AutoencoderKL`` ``config.json`` (or our own :meth:`to_json`).

        Bookkeeping keys (``_diffusers_version``, ``_name_or_path``, ...) are ignored; ``_class_name``,
        when present, must be ``AutoencoderKL``. Settings this module does not implement (another
        activation, block type, no mid attention or quant convs, a shift or latent statistics) raise
        :class:`InvalidInputError` naming the key; a key diffusers does not define raises
        :class:`UnknownKeyError`. ``where`` names the source in messages.
        """
        if not isinstance(d, dict):
            raise InvalidInputError(f"{where}: expected a JSON object, got {type(d).__name__}")
        if d.get("_class_name", _CLASS_NAME) != _CLASS_NAME:
            raise InvalidInputError(f"{where}: _class_name is {d['_class_name']!r}; only diffusers' {_CLASS_NAME} "
                                    "(the Stable Diffusion VAE) is supported")
        fields = {f.name for f in dataclasses.fields(cls)}
        known = fields | set(_SUPPORTED) | set(_ACCEPTED) | set(_BLOCK_TYPES)
        unknown = sorted(k for k in d if k not in known and not k.startswith("_"))
        if unknown:
            raise UnknownKeyError(f"{where}: unknown AutoencoderKL config keys {unknown}; known: {sorted(known)}")
        for key, (allowed, what) in _SUPPORTED.items():
            if key in d and d[key] not in allowed:
                raise InvalidInputError(f"{where}: {key}={d[key]!r} is not supported ({what}); supported: "
                                        f"{list(allowed)}")
        for key, kind in _ACCEPTED.items():
            if key in d and not isinstance(d[key], kind):
                raise InvalidInputError(f"{where}: {key} must be a {kind.__name__}, got {d[key]!r}")
        kwargs = {k: d[k] for k in fields if k in d}
        if "block_out_channels" in kwargs and not isinstance(kwargs["block_out_channels"], (list, tuple)):
            raise InvalidInputError(f"{where}: block_out_channels must be a list of widths, got "
                                    f"{kwargs['block_out_channels']!r}")
        cfg = cls(**kwargs)
        for key, block in _BLOCK_TYPES.items():
            types = d.get(key, [block])
            if not isinstance(types, (list, tuple)) or any(t != block for t in types):
                raise InvalidInputError(f"{where}: {key}={types!r} is not supported; every block must be {block}")
            if key in d and len(types) != len(cfg.block_out_channels):
                raise InvalidInputError(f"{where}: {key} has {len(types)} entries but block_out_channels has "
                                        f"{len(cfg.block_out_channels)}; give one per block")
        return cfg


SD_VAE_FT_EMA = SDVAEConfig(block_out_channels=(128, 256, 512, 512), layers_per_block=2, sample_size=256)


# ---------------------------------------------------------------------------------------------
# Layers (diffusers names in the Flax tree; NHWC activations).


def _norm(groups: int, name: str) -> nn.GroupNorm:
    # Two-pass variance: VAE activations reach the hundreds, where E[x^2] - E[x]^2 loses float32 digits.
    return nn.GroupNorm(num_groups=groups, epsilon=GN_EPS, use_fast_variance=False, name=name)


def _conv(features: int, kernel: int, name: str, stride: int = 1, padding=None) -> nn.Conv:
    pad = kernel // 2 if padding is None else padding
    return nn.Conv(features, (kernel, kernel), strides=(stride, stride), padding=pad, name=name)


class ResnetBlock(nn.Module):
    """diffusers ``ResnetBlock2D`` with no time embedding:
    ``x' = shortcut(x) + conv2(silu(norm2(conv1(silu(norm1(x))))))``, the shortcut a 1x1 ``conv_shortcut``
    when the width changes. ``[N, H, W, Cin] -> [N, H, W, out_channels]``."""

    out_channels: int
    groups: int

    @nn.compact
    def __call__(self, x):
        h = _conv(self.out_channels, 3, "conv1")(nn.silu(_norm(self.groups, "norm1")(x)))
        h = _conv(self.out_channels, 3, "conv2")(nn.silu(_norm(self.groups, "norm2")(h)))
        if x.shape[-1] != self.out_channels:
            x = _conv(self.out_channels, 1, "conv_shortcut")(x)
        return x + h


class MidAttention(nn.Module):
    """The mid-block self-attention of diffusers' VAE (``Attention`` with one head of width C, a GroupNorm
    in front and a residual): ``x + to_out(softmax(q k^T / sqrt(C)) v)`` over the H*W positions."""

    groups: int

    @nn.compact
    def __call__(self, x):  # [N, H, W, C]
        n, h, w, c = x.shape
        t = einops.rearrange(_norm(self.groups, "group_norm")(x), "n h w c -> n (h w) c")
        q, k, v = (nn.Dense(c, name=name)(t) for name in ("to_q", "to_k", "to_v"))
        weights = jax.nn.softmax(jnp.einsum("nqc,nkc->nqk", q, k) * c**-0.5, axis=-1)
        out = nn.Dense(c, name="to_out")(jnp.einsum("nqk,nkc->nqc", weights, v))
        return x + einops.rearrange(out, "n (h w) c -> n h w c", h=h, w=w)


class MidBlock(nn.Module):
    """diffusers ``UNetMidBlock2D`` of the VAE: resnet, attention, resnet at constant width."""

    groups: int

    @nn.compact
    def __call__(self, x):
        c = x.shape[-1]
        x = ResnetBlock(c, self.groups, name="resnets_0")(x)
        x = MidAttention(self.groups, name="attention")(x)
        return ResnetBlock(c, self.groups, name="resnets_1")(x)


class VAEEncoder(nn.Module):
    """diffusers VAE ``Encoder`` (double_z): ``[N, H, W, in] -> [N, H/f, W/f, 2*latent]`` (before quant_conv).

    Each ``DownEncoderBlock2D`` but the last ends in ``downsample``: a 3x3 stride-2 conv after zero
    padding of one row at the bottom and one column at the right (diffusers' ``Downsample2D`` with
    ``padding=0``)."""

    cfg: SDVAEConfig

    @nn.compact
    def __call__(self, x):
        cfg, g = self.cfg, self.cfg.norm_num_groups
        x = _conv(cfg.block_out_channels[0], 3, "conv_in")(x)
        for i, width in enumerate(cfg.block_out_channels):
            for j in range(cfg.layers_per_block):
                x = ResnetBlock(width, g, name=f"down_blocks_{i}_resnets_{j}")(x)
            if i < len(cfg.block_out_channels) - 1:
                x = _conv(width, 3, f"down_blocks_{i}_downsample", stride=2, padding=((0, 1), (0, 1)))(x)
        x = MidBlock(g, name="mid_block")(x)
        x = nn.silu(_norm(g, "conv_norm_out")(x))
        return _conv(2 * cfg.latent_channels, 3, "conv_out")(x)


class VAEDecoder(nn.Module):
    """diffusers VAE ``Decoder``: ``[N, h, w, latent] -> [N, f*h, f*w, out]`` (after post_quant_conv).

    Blocks run over the reversed widths with ``layers_per_block + 1`` resnets each; every block but the
    last ends in ``upsample``: nearest-neighbour 2x (``F.interpolate(scale_factor=2, mode="nearest")``)
    then a 3x3 conv."""

    cfg: SDVAEConfig

    @nn.compact
    def __call__(self, z):
        cfg, g = self.cfg, self.cfg.norm_num_groups
        widths = cfg.block_out_channels[::-1]
        x = _conv(widths[0], 3, "conv_in")(z)
        x = MidBlock(g, name="mid_block")(x)
        for i, width in enumerate(widths):
            for j in range(cfg.layers_per_block + 1):
                x = ResnetBlock(width, g, name=f"up_blocks_{i}_resnets_{j}")(x)
            if i < len(widths) - 1:
                x = jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)
                x = _conv(width, 3, f"up_blocks_{i}_upsample")(x)
        x = nn.silu(_norm(g, "conv_norm_out")(x))
        return _conv(cfg.out_channels, 3, "conv_out")(x)


class AutoencoderKL(nn.Module):
    """The whole VAE; params ``{encoder, quant_conv, decoder, post_quant_conv}`` as in diffusers.
    ``encode``: images in [-1, 1] -> moments ``[N, h, w, 2C]`` (mean first); ``decode``: latents -> images."""

    cfg: SDVAEConfig

    def setup(self):
        c = self.cfg.latent_channels
        self.encoder = VAEEncoder(self.cfg)
        self.quant_conv = nn.Conv(2 * c, (1, 1))
        self.decoder = VAEDecoder(self.cfg)
        self.post_quant_conv = nn.Conv(c, (1, 1))

    def encode(self, x):
        return self.quant_conv(self.encoder(x))

    def decode(self, z):
        return self.decoder(self.post_quant_conv(z))

    def __call__(self, x):  # for init: touches every parameter
        return self.decode(self.encode(x)[..., : self.cfg.latent_channels])


# ---------------------------------------------------------------------------------------------
# The functional interface: variables are arguments, the config a static.


def param_shapes(cfg: SDVAEConfig) -> dict:
    """The ``params`` tree of :class:`AutoencoderKL` for ``cfg`` as ``jax.ShapeDtypeStruct`` leaves (no compute)."""
    f = cfg.downsample
    x = jax.ShapeDtypeStruct((1, f, f, cfg.in_channels), jnp.float32)
    return jax.eval_shape(AutoencoderKL(cfg).init, jax.random.key(0), x)["params"]


def init_sd_vae(cfg: SDVAEConfig, key: jax.Array) -> dict:
    """Random ``{"params": ...}`` for ``cfg`` (Flax's default initializers; for tests and tiny models,
    not a trained VAE)."""
    f = cfg.downsample
    x = jnp.zeros((1, f, f, cfg.in_channels), jnp.float32)
    return {"params": jax.jit(AutoencoderKL(cfg).init)(key, x)["params"]}


def check_variables(cfg: SDVAEConfig, variables: dict, where: str) -> None:
    """Raise :class:`InvalidInputError` listing the missing, unexpected and wrongly shaped parameters
    of ``variables`` (``{"params": ...}``) against ``cfg``; ``where`` names their source."""
    if not isinstance(variables, dict) or set(variables) != {"params"}:
        got = sorted(variables) if isinstance(variables, dict) else type(variables).__name__
        raise InvalidInputError(f"{where}: expected variables {{'params': ...}}, got {got}")
    want, got = _expected_shapes(cfg), _shapes(variables["params"])
    problems = {
        "missing": sorted(set(want) - set(got)),
        "unexpected": sorted(set(got) - set(want)),
        "wrong shape": [f"{k}: {got[k]}, expected {want[k]}" for k in sorted(set(want) & set(got))
                        if got[k] != want[k]],
    }
    if any(problems.values()):
        listed = "; ".join(f"{label}: {', '.join(items[:10])}" + (f" ... ({len(items)} in all)" * (len(items) > 10))
                           for label, items in problems.items() if items)
        raise InvalidInputError(f"{where}: the parameters do not fit the SD-VAE config: {listed}")


def _shapes(tree) -> dict[str, tuple[int, ...]]:
    leaves = jax.tree_util.tree_leaves_with_path(tree)
    return {"/".join(str(k.key) for k in path): tuple(np.shape(v)) for path, v in leaves}


@functools.lru_cache(maxsize=8)
def _expected_shapes(cfg: SDVAEConfig) -> dict[str, tuple[int, ...]]:
    return _shapes(param_shapes(cfg))


def latent_grid(cfg: SDVAEConfig, image_size) -> tuple[int, int]:
    """``(h, w)`` of the latent of an ``image_size`` image (an int for square, or ``(H, W)``): each
    side divided by ``cfg.downsample``, which must divide it."""
    hw = (image_size, image_size) if isinstance(image_size, (int, np.integer)) else tuple(image_size)
    f = cfg.downsample
    if len(hw) != 2 or any(int(s) < 1 or int(s) % f for s in hw):
        raise InvalidInputError(f"image size {image_size}: each side must be a positive multiple of {f} "
                                f"(the VAE's downsampling); resize or crop the images")
    return int(hw[0]) // f, int(hw[1]) // f


@functools.partial(jax.jit, static_argnums=0)
def encode_moments(cfg: SDVAEConfig, variables: dict, images_m11: jax.Array) -> tuple[jax.Array, jax.Array]:
    """diffusers ``AutoencoderKL.encode(x).latent_dist``'s ``(mean, logvar)``, channels-last.

    ``images_m11``: ``[N, H, W, in_channels]`` float in [-1, 1] (H, W multiples of ``cfg.downsample``).
    Returns ``mean`` and ``logvar``, each ``[N, H/f, W/f, latent_channels]`` float32, ``logvar``
    clamped to [-30, 20] as ``DiagonalGaussianDistribution`` does. Unscaled (no ``scaling_factor``).
    """
    moments = AutoencoderKL(cfg).apply(variables, images_m11.astype(jnp.float32), method=AutoencoderKL.encode)
    mean, logvar = jnp.split(moments, 2, axis=-1)
    return mean, jnp.clip(logvar, *LOGVAR_RANGE)


@functools.partial(jax.jit, static_argnums=0)
def decode_latents(cfg: SDVAEConfig, variables: dict, z: jax.Array) -> jax.Array:
    """diffusers ``AutoencoderKL.decode(z).sample``, channels-last: unscaled latents ``[N, h, w, C]`` ->
    images ``[N, f*h, f*w, out_channels]`` float32, nominally in [-1, 1] but not clamped."""
    return AutoencoderKL(cfg).apply(variables, z.astype(jnp.float32), method=AutoencoderKL.decode)


@functools.partial(jax.jit, static_argnames=("cfg", "mode"))
def encode_tokens(variables: dict, images: jax.Array, key: jax.Array | None, *, cfg: SDVAEConfig,
                  mode: str) -> jax.Array:
    """Images ``[N, H, W, 3]`` in [0, 1] -> tokens ``[N, (H/f)*(W/f), C]`` (row-major (h, w), channels-last),
    ``latent * scaling_factor`` with ``latent`` the posterior mean (``mode="mean"``) or the sample
    ``mean + exp(logvar / 2) * eps``, ``eps = jax.random.normal(key, [N, H/f, W/f, C])`` (``"sample"``)."""
    mean, logvar = encode_moments(cfg, variables, images.astype(jnp.float32) * 2.0 - 1.0)
    z = mean if mode == "mean" else mean + jnp.exp(0.5 * logvar) * jax.random.normal(key, mean.shape, jnp.float32)
    return einops.rearrange(z * cfg.scaling_factor, "n h w c -> n (h w) c")


@functools.partial(jax.jit, static_argnames=("cfg", "grid"))
def decode_tokens(variables: dict, tokens: jax.Array, *, cfg: SDVAEConfig, grid: tuple[int, int]) -> jax.Array:
    """Tokens ``[N, h*w, C]`` (as :func:`encode_tokens` gives) -> images ``[N, f*h, f*w, 3]`` in [0, 1]:
    divided by ``scaling_factor``, decoded, clipped to [-1, 1] and mapped by ``(x + 1) / 2``."""
    z = einops.rearrange(tokens.astype(jnp.float32) / cfg.scaling_factor, "n (h w) c -> n h w c", h=grid[0], w=grid[1])
    return (jnp.clip(decode_latents(cfg, variables, z), -1.0, 1.0) + 1.0) / 2.0


class SDVAE:
    """The frozen SD VAE as NWM uses it: ``encode(images [N, H, W, 3] in [0, 1]) -> tokens [N, L, C]`` and
    ``decode(tokens) -> images [N, H, W, 3] in [0, 1]`` (module docstring for the path).

    Each method runs a jitted function with the variables as an argument (compiled once per shape and
    mode). ``matmul_precision`` (a ``jax.default_matmul_precision`` value, which also sets the convs')
    defaults to float32 so results match the PyTorch VAE on accelerators too.
    """

    def __init__(self, cfg: SDVAEConfig, variables: dict, matmul_precision: str = "highest"):
        check_variables(cfg, variables, "SDVAE")
        self.cfg = cfg
        self.variables = jax.device_put(variables)
        self.matmul_precision = matmul_precision

    @classmethod
    def load(cls, path: str | Path, matmul_precision: str = "highest") -> SDVAE:
        """From a folder written by ``rae-nwm convert sd-vae`` (a local path, repo id or ``hf://`` path)."""
        cfg, variables = load_sd_vae(path)
        return cls(cfg, variables, matmul_precision)

    @property
    def latent_channels(self) -> int:
        return self.cfg.latent_channels

    @property
    def downsample(self) -> int:
        """Image pixels per token along each side (8 for sd-vae-ft-ema)."""
        return self.cfg.downsample

    def grid_for(self, image_size) -> tuple[int, int]:
        """``(h, w)`` token grid of an ``image_size`` (int or ``(H, W)``) image; ``L = h * w``."""
        return latent_grid(self.cfg, image_size)

    def encode(self, images, mode: str = "mean", key: jax.Array | None = None) -> jax.Array:
        """Images ``[N, H, W, 3]`` float in [0, 1] -> tokens ``[N, (H/f)*(W/f), C]`` float32, f = :attr:`downsample`
        (8 for sd-vae-ft-ema: ``[N, 784, 4]`` at 224 px), row-major (h, w), channels-last, scaled by
        ``scaling_factor``. ``mode="mean"``: the posterior mean; ``"sample"``: one posterior sample drawn
        with ``key`` (NWM's ``latent_dist.sample()``)."""
        if mode not in MODES:
            raise InvalidInputError(f"mode {mode!r} is not one of {MODES}")
        if mode == "sample" and key is None:
            raise InvalidInputError('mode="sample" draws from the posterior: pass a key (jax.random.key(seed))')
        shape = tuple(np.shape(images))
        if len(shape) != 4 or shape[-1] != self.cfg.in_channels:
            raise InvalidInputError(f"images must be [N, H, W, {self.cfg.in_channels}] (channels-last), "
                                    f"got shape {shape}")
        if not jnp.issubdtype(getattr(images, "dtype", np.float32), jnp.floating):
            raise InvalidInputError(f"images must be float in [0, 1], got dtype {images.dtype}; "
                                    "divide uint8 images by 255")
        latent_grid(self.cfg, shape[1:3])
        with jax.default_matmul_precision(self.matmul_precision):
            return encode_tokens(self.variables, jnp.asarray(images), key if mode == "sample" else None,
                                 cfg=self.cfg, mode=mode)

    def decode(self, tokens, grid: tuple[int, int] | None = None) -> jax.Array:
        """Tokens ``[N, L, C]`` (as :meth:`encode` gives) -> images ``[N, f*h, f*w, 3]`` float32 in [0, 1].
        ``grid``: the ``(h, w)`` of the tokens; None: square, ``L`` must be a perfect square."""
        shape = tuple(np.shape(tokens))
        if len(shape) != 3 or shape[-1] != self.latent_channels:
            raise InvalidInputError(f"tokens must be [N, L, {self.latent_channels}] (channels-last), got shape {shape}")
        if grid is None:
            side = int(round(shape[1] ** 0.5))
            if side * side != shape[1]:
                raise InvalidInputError(f"tokens have L={shape[1]}, not a square number: pass grid=(h, w) with "
                                        "h * w = L for non-square images")
            grid = (side, side)
        grid = (int(grid[0]), int(grid[1]))
        if grid[0] * grid[1] != shape[1]:
            raise InvalidInputError(f"grid {grid} has {grid[0] * grid[1]} cells but the tokens have L={shape[1]}")
        with jax.default_matmul_precision(self.matmul_precision):
            return decode_tokens(self.variables, jnp.asarray(tokens), cfg=self.cfg, grid=grid)


# ---------------------------------------------------------------------------------------------
# The converted folder (rae_nwm_jax.folders, kind "sd_vae"): config.json (SDVAEConfig) + variables/.


def save_sd_vae(out_dir: str | Path, cfg: SDVAEConfig, variables: dict, provenance: Provenance | None = None) -> Path:
    """Write the converted folder (kind ``sd_vae``): ``config.json`` + ``variables/`` (and the model card,
    given a conversion's ``provenance``). Returns the folder."""
    check_variables(cfg, variables, f"save_sd_vae({out_dir})")
    return save_folder(out_dir, "sd_vae", cfg.to_json(), variables, provenance)


def load_sd_vae(path: str | Path) -> tuple[SDVAEConfig, dict]:
    """``(cfg, variables)`` of what :func:`save_sd_vae` (or ``rae-nwm convert sd-vae``) wrote: a local
    path, a Hugging Face repo id or ``hf://`` path; shapes are checked against ``config.json``."""
    folder = check_folder(resolve(path, "SD VAE"), "sd_vae")
    cfg = SDVAEConfig.from_dict(read_config(folder), str(folder / "config.json"))
    variables = restore_arrays(folder, "sd_vae")
    check_variables(cfg, variables, str(folder / "variables"))
    return cfg, variables
