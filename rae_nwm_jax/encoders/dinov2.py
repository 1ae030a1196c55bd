"""DINOv2 / DINOv2-with-registers feature interface in Flax Linen (REFERENCE.md section 1).

The network matches Hugging Face ``Dinov2Model`` / ``Dinov2WithRegistersModel`` (transformers 5.27)
for any ViT size and any input size that is a multiple of the patch size. ``Encoder`` adds the RAE
preprocessing and output conventions:

    images [B, H, W, 3] in [0, 1]
      -> bicubic resize to 224x224 unless already 224 (torch ``F.interpolate``, no antialias)
      -> ImageNet mean/std -> ViT -> tokens

Output modes: ``"rae"`` patch tokens ``[B, L, D]`` after the final LayerNorm *without* its affine,
CLS and registers dropped (optionally RAE-normalized with ``latent_stats``); ``"hf"``
``last_hidden_state`` ``[B, 1+R+L, D]``; ``"cls"`` the CLS row of ``last_hidden_state`` ``[B, D]``.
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

from rae_nwm_jax.encoders import latent_stats
from rae_nwm_jax.errors import InputFileNotFoundError, InvalidInputError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
RAE_IMAGE_SIZE = 224
MODES = ("rae", "hf", "cls")
CONVERTED_MARKER = "rae_nwm_encoder.json"

_ACTIVATIONS = {
    "gelu": functools.partial(jax.nn.gelu, approximate=False),
    "gelu_new": functools.partial(jax.nn.gelu, approximate=True),
    "gelu_pytorch_tanh": functools.partial(jax.nn.gelu, approximate=True),
    "quick_gelu": lambda x: x * jax.nn.sigmoid(1.702 * x),
    "relu": jax.nn.relu,
    "silu": jax.nn.silu,
    "swish": jax.nn.silu,
}


@dataclasses.dataclass(frozen=True)
class DinoV2Config:
    """The architecture of one DINOv2 checkpoint, read from a transformers config."""

    hidden_size: int = 768
    num_hidden_layers: int = 12
    num_attention_heads: int = 12
    mlp_ratio: float = 4.0
    patch_size: int = 14
    pos_grid: int = 37  # the position table is (1 + pos_grid**2) rows: trained at 518 px
    num_register_tokens: int = 0
    layer_norm_eps: float = 1e-6
    hidden_act: str = "gelu"
    qkv_bias: bool = True
    use_swiglu_ffn: bool = False
    layerscale_value: float = 1.0
    use_mask_token: bool = True
    num_channels: int = 3
    model_type: str = "dinov2"

    def __post_init__(self):
        if self.model_type not in ("dinov2", "dinov2_with_registers"):
            raise InvalidInputError(f"model_type {self.model_type!r} is not 'dinov2' or 'dinov2_with_registers'")
        if self.hidden_size % self.num_attention_heads:
            raise InvalidInputError(f"hidden_size {self.hidden_size} is not divisible by {self.num_attention_heads} heads")
        if self.hidden_act not in _ACTIVATIONS:
            raise InvalidInputError(f"hidden_act {self.hidden_act!r} is not supported; use one of {sorted(_ACTIVATIONS)}")

    @property
    def antialias_pos_embed(self) -> bool:
        """transformers resamples the position table with antialias only for the registers variant."""
        return self.model_type == "dinov2_with_registers"

    @property
    def mlp_hidden(self) -> int:
        """FFN width as transformers computes it (SwiGLU: 2/3 of it, rounded up to a multiple of 8)."""
        hidden = int(self.hidden_size * self.mlp_ratio)
        return (int(hidden * 2 / 3) + 7) // 8 * 8 if self.use_swiglu_ffn else hidden

    @classmethod
    def from_hf(cls, hf_config) -> DinoV2Config:
        """From a ``transformers`` ``Dinov2Config`` / ``Dinov2WithRegistersConfig`` (or its dict)."""
        c = hf_config if isinstance(hf_config, dict) else hf_config.to_dict()
        model_type = c.get("model_type")
        if model_type not in ("dinov2", "dinov2_with_registers"):
            raise InvalidInputError(f"config model_type is {model_type!r}; expected 'dinov2' or 'dinov2_with_registers'")
        patch = _square(c["patch_size"], "patch_size")
        image = _square(c["image_size"], "image_size")
        return cls(
            hidden_size=c["hidden_size"],
            num_hidden_layers=c["num_hidden_layers"],
            num_attention_heads=c["num_attention_heads"],
            mlp_ratio=float(c["mlp_ratio"]),
            patch_size=patch,
            pos_grid=image // patch,
            num_register_tokens=c.get("num_register_tokens", 0) if model_type == "dinov2_with_registers" else 0,
            layer_norm_eps=c["layer_norm_eps"],
            hidden_act=c["hidden_act"],
            qkv_bias=c.get("qkv_bias", True),
            use_swiglu_ffn=c.get("use_swiglu_ffn", False),
            layerscale_value=c.get("layerscale_value", 1.0),
            use_mask_token=c.get("use_mask_token", True) if model_type == "dinov2" else True,
            num_channels=c.get("num_channels", 3),
            model_type=model_type,
        )


def load_hf_config(folder: str | Path) -> DinoV2Config:
    """Read ``folder/config.json`` (a transformers config; no network) into a ``DinoV2Config``."""
    path = Path(folder) / "config.json"
    if not path.is_file():
        raise InputFileNotFoundError(f"{folder} has no config.json: pass a Hugging Face DINOv2 folder or a converted one")
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise InvalidInputError(f"{path} is not valid JSON: {e}") from e
    if raw.get("model_type") not in ("dinov2", "dinov2_with_registers"):
        raise InvalidInputError(
            f"{path}: model_type is {raw.get('model_type')!r}, expected 'dinov2' or 'dinov2_with_registers'"
        )
    from transformers import AutoConfig  # fills the defaults that save_pretrained leaves out

    try:
        return DinoV2Config.from_hf(AutoConfig.for_model(**raw))
    except (KeyError, ValueError, TypeError) as e:
        raise InvalidInputError(f"{path} is not a DINOv2 config: {e}") from e


def _square(v, name: str) -> int:
    if isinstance(v, (list, tuple)):
        if len(set(v)) != 1:
            raise InvalidInputError(f"non-square {name} {v} is not supported")
        v = v[0]
    return int(v)


# ---------------------------------------------------------------------------------------------
# Bicubic resampling as torch F.interpolate(mode="bicubic", align_corners=False) does it.


def _keys_cubic(x: np.ndarray, a: float) -> np.ndarray:
    """Keys' cubic convolution kernel with parameter ``a`` (torch: -0.75 plain, -0.5 with antialias)."""
    x = np.abs(x)
    near = ((a + 2) * x - (a + 3)) * x * x + 1
    far = ((a * x - 5 * a) * x + 8 * a) * x - 4 * a
    return np.where(x <= 1, near, np.where(x < 2, far, 0.0))


@functools.lru_cache(maxsize=64)
def bicubic_matrix(in_size: int, out_size: int) -> np.ndarray:
    """``[out, in]`` weights of torch bicubic resizing without antialias.

    Half-pixel centres (``src = (i + 0.5) * in/out - 0.5``), four taps, Keys a=-0.75, indices
    clamped at the borders.
    """
    # Positions as torch's CPU kernel gets them (float32 scale, one fused multiply-add): other
    # roundings move weights by ~1e-5 at a few hundred pixels.
    scale = np.float32(in_size / out_size)
    src = (np.float64(scale) * (np.arange(out_size) + 0.5) - 0.5).astype(np.float32)
    base = np.floor(src)
    t = src - base
    m = np.zeros((out_size, in_size), np.float32)
    rows = np.arange(out_size)
    for tap in range(-1, 3):
        idx = np.clip(base + tap, 0, in_size - 1).astype(int)
        np.add.at(m, (rows, idx), _keys_cubic(t - np.float32(tap), np.float32(-0.75)))
    return m


@functools.lru_cache(maxsize=64)
def bicubic_antialias_matrix(in_size: int, out_size: int) -> np.ndarray:
    """``[out, in]`` weights of torch bicubic resizing with ``antialias=True``.

    PIL-style: Keys a=-0.5 stretched by the downscale factor, window cut at the borders and the
    weights of each output renormalized to sum to one.
    """
    f = np.float32  # torch's arithmetic; float64 moves weights by ~1e-5 at a few hundred pixels
    scale = f(in_size / out_size)
    support = f(2) * scale if scale >= 1 else f(2)
    inv = f(1) / scale if scale >= 1 else f(1)
    m = np.zeros((out_size, in_size), np.float32)
    for i in range(out_size):
        centre = scale * (f(i) + f(0.5))
        lo = max(int(centre - support + f(0.5)), 0)
        hi = min(int(centre + support + f(0.5)), in_size)
        w = _keys_cubic((np.arange(lo, hi, dtype=f) - centre + f(0.5)) * inv, f(-0.5)).astype(f)
        m[i, lo:hi] = w / w.sum() if w.sum() != 0 else w
    return m


def resize_bicubic(x: jnp.ndarray, size: tuple[int, int], antialias: bool = False) -> jnp.ndarray:
    """Resize ``x [B, H, W, C]`` to ``[B, h, w, C]`` exactly as torch bicubic (align_corners=False)."""
    _, H, W, _ = x.shape
    matrix = bicubic_antialias_matrix if antialias else bicubic_matrix
    mh, mw = jnp.asarray(matrix(H, size[0])), jnp.asarray(matrix(W, size[1]))
    hi = jax.lax.Precision.HIGHEST
    x = jnp.einsum("oh,bhwc->bowc", mh, x, precision=hi)
    return jnp.einsum("pw,bowc->bopc", mw, x, precision=hi)


def resample_position_embeddings(
    pos: jnp.ndarray, grid: tuple[int, int], antialias: bool
) -> jnp.ndarray:
    """Position table ``[1, 1+g*g, D]`` -> ``[1, 1+h*w, D]`` for a ``grid = (h, w)`` patch grid.

    Like transformers: the CLS row is kept, the patch rows are resized bicubically in float32, and
    the table is used as is when ``(h, w) == (g, g)``.
    """
    g = int(round((pos.shape[1] - 1) ** 0.5))
    if tuple(grid) == (g, g):
        return pos
    patch = einops.rearrange(pos[:, 1:].astype(jnp.float32), "1 (h w) d -> 1 h w d", h=g, w=g)
    patch = resize_bicubic(patch, grid, antialias=antialias).astype(pos.dtype)
    return jnp.concatenate([pos[:, :1], einops.rearrange(patch, "1 h w d -> 1 (h w) d")], axis=1)


# ---------------------------------------------------------------------------------------------
# The ViT. Parameter names: see rae_nwm_jax/convert/hf_dinov2.py for the mapping to HF keys.

_trunc_init = nn.initializers.truncated_normal(0.02)


def _layer_norm(eps: float, name: str | None = None, affine: bool = True) -> nn.LayerNorm:
    # Two-pass variance: the one-pass formula loses ~1e-5 on large activations.
    return nn.LayerNorm(epsilon=eps, use_bias=affine, use_scale=affine, use_fast_variance=False, name=name)


class _Embeddings(nn.Module):
    cfg: DinoV2Config

    @nn.compact
    def __call__(self, pixels: jnp.ndarray) -> jnp.ndarray:
        """ImageNet-normalized pixels ``[B, H, W, C]`` -> ``[B, 1+R+L, D]``: CLS, registers, patches."""
        cfg, d = self.cfg, self.cfg.hidden_size
        p = cfg.patch_size
        conv = nn.Conv(d, (p, p), strides=(p, p), padding="VALID", kernel_init=_trunc_init, name="patch_embeddings")
        x = conv(pixels)
        b, h, w, _ = x.shape
        x = einops.rearrange(x, "b h w d -> b (h w) d")
        cls = self.param("cls_token", _trunc_init, (1, 1, d))
        pos = self.param("position_embeddings", _trunc_init, (1, 1 + cfg.pos_grid**2, d))
        x = jnp.concatenate([jnp.broadcast_to(cls, (b, 1, d)), x], axis=1)
        # Positions go to [CLS, patches] before the registers are inserted; registers get none.
        x = x + resample_position_embeddings(pos, (h, w), cfg.antialias_pos_embed)
        if cfg.num_register_tokens:
            reg = self.param("register_tokens", nn.initializers.zeros, (1, cfg.num_register_tokens, d))
            x = jnp.concatenate([x[:, :1], jnp.broadcast_to(reg, (b, *reg.shape[1:])), x[:, 1:]], axis=1)
        return x


class _Attention(nn.Module):
    cfg: DinoV2Config

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        """Multi-head self-attention over ``x [B, N, D]``, scale head_dim^-0.5, no mask."""
        cfg = self.cfg
        heads = cfg.num_attention_heads
        dense = functools.partial(nn.Dense, cfg.hidden_size, use_bias=cfg.qkv_bias, kernel_init=_trunc_init)
        split = lambda t: einops.rearrange(t, "b n (h k) -> b n h k", h=heads)
        q, k, v = (split(dense(name=n)(x)) for n in ("query", "key", "value"))
        logits = jnp.einsum("bqhk,bnhk->bhqn", q, k) * (cfg.hidden_size // heads) ** -0.5
        out = jnp.einsum("bhqn,bnhk->bqhk", jax.nn.softmax(logits, axis=-1), v)
        out = einops.rearrange(out, "b n h k -> b n (h k)")
        return nn.Dense(cfg.hidden_size, kernel_init=_trunc_init, name="output")(out)


class _Mlp(nn.Module):
    cfg: DinoV2Config

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        """``fc2(act(fc1(x)))``, or for ViT-g ``weights_out(silu(gate) * up)`` with ``[gate; up] = weights_in(x)``."""
        cfg = self.cfg
        dense = functools.partial(nn.Dense, kernel_init=_trunc_init)
        if cfg.use_swiglu_ffn:
            gate, up = jnp.split(dense(2 * cfg.mlp_hidden, name="weights_in")(x), 2, axis=-1)
            return dense(cfg.hidden_size, name="weights_out")(jax.nn.silu(gate) * up)
        h = _ACTIVATIONS[cfg.hidden_act](dense(cfg.mlp_hidden, name="fc1")(x))
        return dense(cfg.hidden_size, name="fc2")(h)


class _LayerScale(nn.Module):
    cfg: DinoV2Config

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        init = nn.initializers.constant(self.cfg.layerscale_value)
        return x * self.param("lambda1", init, (self.cfg.hidden_size,))


class _Layer(nn.Module):
    cfg: DinoV2Config

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        """``x += ls1 * Attn(norm1(x)); x += ls2 * MLP(norm2(x))`` on ``[B, N, D]``."""
        cfg, eps = self.cfg, self.cfg.layer_norm_eps
        x = x + _LayerScale(cfg, name="layer_scale1")(_Attention(cfg, name="attention")(_layer_norm(eps, "norm1")(x)))
        return x + _LayerScale(cfg, name="layer_scale2")(_Mlp(cfg, name="mlp")(_layer_norm(eps, "norm2")(x)))


class DinoV2(nn.Module):
    """DINOv2 (with or without registers) on ImageNet-normalized pixels ``[B, H, W, C]``."""

    cfg: DinoV2Config

    @nn.compact
    def __call__(self, pixels: jnp.ndarray, mode: str = "hf") -> jnp.ndarray:
        """``mode="hf"``: ``last_hidden_state [B, 1+R+L, D]``; ``"cls"``: ``[B, D]``;
        ``"rae"``: patch tokens ``[B, L, D]`` after a LayerNorm without affine (RAE's encoder output)."""
        x = _Embeddings(self.cfg, name="embeddings")(pixels)
        for i in range(self.cfg.num_hidden_layers):
            x = _Layer(self.cfg, name=f"layer_{i}")(x)
        final_norm = _layer_norm(self.cfg.layer_norm_eps, "layernorm")
        if mode == "rae":
            plain = _layer_norm(self.cfg.layer_norm_eps, affine=False)(x)
            if self.is_initializing():  # create the affine final norm too, so one tree serves every mode
                final_norm(x)
            return plain[:, 1 + self.cfg.num_register_tokens :]
        if mode == "hf":
            return final_norm(x)
        if mode == "cls":
            return final_norm(x)[:, 0]
        raise InvalidInputError(f"mode {mode!r} is not one of {MODES}")


def param_shapes(cfg: DinoV2Config) -> dict:
    """The parameter tree of ``DinoV2(cfg)`` as ``jax.ShapeDtypeStruct`` leaves (nothing is allocated)."""
    size = cfg.patch_size * cfg.pos_grid
    dummy = jax.ShapeDtypeStruct((1, size, size, cfg.num_channels), jnp.float32)
    return jax.eval_shape(lambda x: DinoV2(cfg).init(jax.random.key(0), x), dummy)["params"]


def init_params(cfg: DinoV2Config, key: jax.Array) -> dict:
    """Random parameters (truncated normal 0.02, as transformers initializes) for tests and training."""
    size = cfg.patch_size * cfg.pos_grid
    return DinoV2(cfg).init(key, jnp.zeros((1, size, size, cfg.num_channels)))["params"]


def check_params(params: dict, cfg: DinoV2Config, where: str) -> None:
    """Raise a ValueError listing missing, unexpected and wrongly shaped parameters of ``params``."""
    want = {"/".join(k): v.shape for k, v in _flatten(param_shapes(cfg)).items()}
    got = {"/".join(k): tuple(np.shape(v)) for k, v in _flatten(params).items()}
    missing = sorted(set(want) - set(got))
    unexpected = sorted(set(got) - set(want))
    shapes = [f"{k}: {got[k]} != expected {want[k]}" for k in sorted(set(want) & set(got)) if got[k] != want[k]]
    problems = (("missing", missing), ("unexpected", unexpected), ("wrong shape", shapes))
    if missing or unexpected or shapes:
        listed = "; ".join(f"{label}: {', '.join(items)}" for label, items in problems if items)
        raise InvalidInputError(f"parameters in {where} do not fit its config.json: {listed}")


def _flatten(tree: dict, prefix: tuple = ()) -> dict:
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(_flatten(v, prefix + (k,)))
        else:
            out[prefix + (k,)] = v
    return out


# ---------------------------------------------------------------------------------------------
# Preprocessing and the jitted entry point.


def preprocess(images: jnp.ndarray, image_size: int | None) -> jnp.ndarray:
    """RGB ``[B, H, W, 3]`` in [0, 1] -> ImageNet-normalized ``[B, S, S, 3]``.

    Resized bicubically (torch ``F.interpolate``, align_corners=False, no antialias) to
    ``image_size`` unless it already is that size; ``image_size=None`` keeps the input size.
    """
    images = images.astype(jnp.float32)
    if image_size is not None and images.shape[1:3] != (image_size, image_size):
        images = resize_bicubic(images, (image_size, image_size))
    return (images - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)


@functools.partial(jax.jit, static_argnames=("cfg", "mode", "image_size"))
def encode_images(params, stats, images, *, cfg: DinoV2Config, mode: str, image_size: int | None):
    """Images ``[B, H, W, 3]`` in [0, 1] -> tokens (see ``DinoV2``); ``stats = (mean, var)`` each
    ``[L|1, D]`` RAE-normalizes ``"rae"`` tokens, ``None`` leaves them as they are."""
    out = DinoV2(cfg).apply({"params": params}, preprocess(images, image_size), mode=mode)
    if stats is not None:
        out = latent_stats.normalize(out, *stats)
    return out


class Encoder:
    """Frozen DINOv2 feature extractor: ``encode(images [B, H, W, 3] in [0, 1]) -> [B, L, D]``.

    ``image_size`` is what images are resized to before the ViT (224 for RAE-NWM); ``None`` feeds
    them at their own size, which must then be a multiple of ``patch_size``. ``stats`` (RAE
    ``(mean, var)`` in the authors' ``[D, h, w]`` layout) normalize ``"rae"`` tokens.
    ``matmul_precision`` (a ``jax.default_matmul_precision`` value) defaults to float32 matmuls so
    tokens match the PyTorch encoder on accelerators too; ``"default"`` trades that for speed.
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
        """From a folder written by ``rae-nwm convert dinov2`` or a Hugging Face DINOv2 folder.

        ``stats`` is a ``stat.pt``/``.npz`` file; without it a converted folder's ``stats.npz`` is used.
        """
        path = Path(path)
        if not path.is_dir():
            raise InputFileNotFoundError(f"encoder folder {path} does not exist")
        if (path / CONVERTED_MARKER).is_file():
            cfg, params = load_converted(path)
        else:
            from rae_nwm_jax.convert.hf_dinov2 import load_hf_params

            cfg, params = load_hf_params(path)
        if stats is None and (path / "stats.npz").is_file():
            stats = path / "stats.npz"
        loaded = latent_stats.load_stats(stats) if stats is not None else None
        return cls(cfg, params, loaded, image_size, matmul_precision)

    def __call__(self, images) -> jnp.ndarray:
        return self.encode(images)

    def encode(self, images, mode: str = "rae") -> jnp.ndarray:
        """Images ``[B, H, W, 3]`` float in [0, 1] -> ``[B, L, D]`` (rae) | ``[B, 1+R+L, D]`` (hf) | ``[B, D]`` (cls).

        Compiled once per (input shape, mode) and reused.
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
# The converted-folder format: config.json (the HF config) + marker + params/ (orbax) [+ stats.npz].


def save_converted(out: str | Path, hf_config_json: str, params: dict, stats=None) -> None:
    """Write a converted encoder folder that ``Encoder.load`` reads."""
    import orbax.checkpoint as ocp

    out = Path(out).absolute()
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(hf_config_json)
    ckpt = ocp.StandardCheckpointer()
    ckpt.save(out / "params", jax.tree.map(np.asarray, params), force=True)
    ckpt.wait_until_finished()
    if stats is not None:
        latent_stats.save_stats(out / "stats.npz", *stats)
    (out / CONVERTED_MARKER).write_text(json.dumps({"format": "rae_nwm_jax.dinov2", "version": 1}) + "\n")


def load_converted(folder: str | Path) -> tuple[DinoV2Config, dict]:
    """``(cfg, params)`` from a folder written by ``save_converted``; shapes are checked against the config."""
    import orbax.checkpoint as ocp

    folder = Path(folder).absolute()
    cfg = load_hf_config(folder)
    if not (folder / "params").is_dir():
        raise InputFileNotFoundError(
            f"converted encoder folder {folder} has no params/ checkpoint; re-run rae-nwm convert dinov2"
        )
    params = ocp.StandardCheckpointer().restore(folder / "params")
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
