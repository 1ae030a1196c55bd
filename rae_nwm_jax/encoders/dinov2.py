"""DINOv2 / DINOv2-with-registers feature interface in Flax Linen (docs/protocol.md#encoder).

The network matches Hugging Face ``Dinov2Model`` / ``Dinov2WithRegistersModel`` (transformers 5.27)
for any ViT size and any input size that is a multiple of the patch size: its config (read from a
Hugging Face ``config.json``), the modules and the parameter checks. The RAE preprocessing and the
``Encoder`` wrapper are in ``encoders.encoder``, the resizing in ``encoders.resize``.

Precision (docs/protocol.md#precision): ``DinoV2(cfg, policy)`` computes in float32 by default, or
under the rules of torch's bf16 autocast (``nn.policy``) as the authors run transformers' model.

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

from rae_nwm_jax.encoders.resize import resample_position_embeddings
from rae_nwm_jax.errors import InputFileNotFoundError, InvalidInputError
from rae_nwm_jax.nn.attention import scaled_dot_product
from rae_nwm_jax.nn.dense import Dense, PatchConv
from rae_nwm_jax.nn.policy import FLOAT32, Policy

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
RAE_IMAGE_SIZE = 224
MODES = ("rae", "hf", "cls")

ACTIVATIONS = {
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
    # How the position table is resampled to another patch grid (encoders.resize.resample_position_embeddings):
    # None as transformers (the world model's encoder: RAE runs transformers' DINOv2), 0.1 as the
    # torch.hub models of facebookresearch/dinov2 (the authors' image DINO metric and probe CLS encoder).
    pos_interpolation_offset: float | None = None

    def __post_init__(self):
        if self.model_type not in ("dinov2", "dinov2_with_registers"):
            raise InvalidInputError(f"model_type {self.model_type!r} is not 'dinov2' or 'dinov2_with_registers'")
        if self.hidden_size % self.num_attention_heads:
            raise InvalidInputError(f"hidden_size {self.hidden_size} is not divisible by {self.num_attention_heads} heads")
        if self.hidden_act not in ACTIVATIONS:
            raise InvalidInputError(f"hidden_act {self.hidden_act!r} is not supported; use one of {sorted(ACTIVATIONS)}")

    @property
    def antialias_pos_embed(self) -> bool:
        """transformers resamples the position table with antialias only for the registers variant
        (torch.hub's models never do: ``pos_interpolation_offset`` set)."""
        return self.model_type == "dinov2_with_registers" and self.pos_interpolation_offset is None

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


TORCH_HUB_POS_OFFSET = 0.1  # facebookresearch/dinov2's hub models: interpolate_offset=0.1, no antialias


def torch_hub_config(cfg: DinoV2Config) -> DinoV2Config:
    """``cfg`` resampling its position table as facebookresearch/dinov2's ``torch.hub`` models do
    (``dinov2_vitb14`` and its siblings, which the authors' image DINO metric and probe CLS encoder
    load), instead of as transformers does: the same weights, another table at 224 px."""
    return dataclasses.replace(cfg, pos_interpolation_offset=TORCH_HUB_POS_OFFSET)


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
# The ViT. Parameter names: see rae_nwm_jax/convert/hf_dinov2.py for the mapping to HF keys.

_trunc_init = nn.initializers.truncated_normal(0.02)


def _layer_norm(eps: float, name: str | None = None, affine: bool = True) -> nn.LayerNorm:
    # Two-pass variance: the one-pass formula loses ~1e-5 on large activations.
    return nn.LayerNorm(epsilon=eps, use_bias=affine, use_scale=affine, use_fast_variance=False, name=name)


class _Embeddings(nn.Module):
    cfg: DinoV2Config
    policy: Policy = FLOAT32

    @nn.compact
    def __call__(self, pixels: jnp.ndarray) -> jnp.ndarray:
        """ImageNet-normalized pixels ``[B, H, W, C]`` -> ``[B, 1+R+L, D]``: CLS, registers, patches."""
        cfg, d = self.cfg, self.cfg.hidden_size
        conv = PatchConv(d, cfg.patch_size, self.policy, kernel_init=_trunc_init, name="patch_embeddings")
        x = conv(pixels)
        b, h, w, _ = x.shape
        x = einops.rearrange(x, "b h w d -> b (h w) d")
        cls = self.param("cls_token", _trunc_init, (1, 1, d))
        pos = self.param("position_embeddings", _trunc_init, (1, 1 + cfg.pos_grid**2, d))
        # Under autocast the bf16 patches meet the float32 CLS token: concatenation promotes, as torch's cat.
        x = jnp.concatenate([jnp.broadcast_to(cls, (b, 1, d)), x], axis=1)
        # Positions go to [CLS, patches] before the registers are inserted; registers get none.
        x = x + resample_position_embeddings(pos, (h, w), cfg.antialias_pos_embed, cfg.pos_interpolation_offset)
        if cfg.num_register_tokens:
            reg = self.param("register_tokens", nn.initializers.zeros, (1, cfg.num_register_tokens, d))
            x = jnp.concatenate([x[:, :1], jnp.broadcast_to(reg, (b, *reg.shape[1:])), x[:, 1:]], axis=1)
        return x


class _Attention(nn.Module):
    cfg: DinoV2Config
    policy: Policy = FLOAT32

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        """Multi-head self-attention over ``x [B, N, D]``, scale head_dim^-0.5, no mask."""
        cfg, policy = self.cfg, self.policy
        heads = cfg.num_attention_heads
        dense = functools.partial(Dense, cfg.hidden_size, policy, use_bias=cfg.qkv_bias, kernel_init=_trunc_init)
        split = lambda t: einops.rearrange(t, "b n (h k) -> b n h k", h=heads)
        q, k, v = (split(dense(name=n)(x)) for n in ("query", "key", "value"))
        if policy.autocast:  # transformers' default attention is torch's scaled_dot_product_attention
            out = scaled_dot_product(q, k, v, "xla", policy)
        else:
            logits = jnp.einsum("bqhk,bnhk->bhqn", q, k) * (cfg.hidden_size // heads) ** -0.5
            out = jnp.einsum("bhqn,bnhk->bqhk", jax.nn.softmax(logits, axis=-1), v)
        out = einops.rearrange(out, "b n h k -> b n (h k)")
        return Dense(cfg.hidden_size, policy, kernel_init=_trunc_init, name="output")(out)


class _Mlp(nn.Module):
    cfg: DinoV2Config
    policy: Policy = FLOAT32

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        """``fc2(act(fc1(x)))``, or for ViT-g ``weights_out(silu(gate) * up)`` with ``[gate; up] = weights_in(x)``."""
        cfg, policy = self.cfg, self.policy
        dense = functools.partial(Dense, policy=policy, kernel_init=_trunc_init)
        if cfg.use_swiglu_ffn:
            gate, up = jnp.split(dense(2 * cfg.mlp_hidden, name="weights_in")(x), 2, axis=-1)
            return dense(cfg.hidden_size, name="weights_out")(policy.act(jax.nn.silu, gate) * up)
        h = policy.act(ACTIVATIONS[cfg.hidden_act], dense(cfg.mlp_hidden, name="fc1")(x))
        return dense(cfg.hidden_size, name="fc2")(h)


class _LayerScale(nn.Module):
    cfg: DinoV2Config

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        init = nn.initializers.constant(self.cfg.layerscale_value)
        return x * self.param("lambda1", init, (self.cfg.hidden_size,))


class _Layer(nn.Module):
    cfg: DinoV2Config
    policy: Policy = FLOAT32

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        """``x += ls1 * Attn(norm1(x)); x += ls2 * MLP(norm2(x))`` on ``[B, N, D]``.

        The residual stream stays float32 under autocast too: the bf16 attention and MLP outputs meet
        the float32 LayerScale weights, so the norms (float32 in either list) see float32."""
        cfg, eps, p = self.cfg, self.cfg.layer_norm_eps, self.policy
        x = x + _LayerScale(cfg, name="layer_scale1")(_Attention(cfg, p, name="attention")(_layer_norm(eps, "norm1")(x)))
        return x + _LayerScale(cfg, name="layer_scale2")(_Mlp(cfg, p, name="mlp")(_layer_norm(eps, "norm2")(x)))


class DinoV2(nn.Module):
    """DINOv2 (with or without registers) on ImageNet-normalized pixels ``[B, H, W, C]``; ``policy``
    (``nn.policy``): float32, or torch's bf16 autocast rules."""

    cfg: DinoV2Config
    policy: Policy = FLOAT32

    @nn.compact
    def __call__(self, pixels: jnp.ndarray, mode: str = "hf") -> jnp.ndarray:
        """``mode="hf"``: ``last_hidden_state [B, 1+R+L, D]``; ``"cls"``: ``[B, D]``;
        ``"rae"``: patch tokens ``[B, L, D]`` after a LayerNorm without affine (RAE's encoder output)."""
        x = _Embeddings(self.cfg, self.policy, name="embeddings")(pixels)
        for i in range(self.cfg.num_hidden_layers):
            x = _Layer(self.cfg, self.policy, name=f"layer_{i}")(x)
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
