"""DreamSim, the ``ensemble`` model the authors' ``evaluate.py`` scores with, in Flax.

What ``dreamsim(pretrained=True)`` builds (dreamsim 0.2.x: ``dreamsim_type="ensemble"``,
``normalize_embeds=True``): three ViT-B/16 at 224 px, each fed its own input normalization, with
the LoRA adapter ``ensemble_lora/`` (peft, ``target_modules=["qkv"]``: every block's fused qkv
projection; merged into the weights here, ``W + alpha / r * B @ A``):

* ``dino_vitb16``: DINO's ViT-B/16 (exact GELU, LayerNorm eps 1e-6, ImageNet mean/std); the feature
  is the CLS token of the *last block's output*, before the final LayerNorm (dreamsim's extractor
  hooks block 11), 768 values;
* ``clip_vitb16``: OpenAI CLIP's image tower in DINO's layout (a LayerNorm after the position
  embedding, CLIP's ``ln_pre``, sits in the ``pos_drop`` slot; QuickGELU; eps 1e-5; CLIP's
  mean/std); the feature is the final LayerNorm's CLS token times ``proj``, 512 values;
* ``open_clip_vitb16``: OpenCLIP's in the same layout with exact GELU, 512 values.

The 1792 values are centred and L2-normalized per image; the distance is ``1 - cosine``.

Weights are dreamsim's ``cache_dir`` after ``dreamsim(pretrained=True, cache_dir=DIR)`` ran once
with internet (nothing is downloaded here):

    ensemble_lora/adapter_config.json, ensemble_lora/adapter_model.{safetensors,bin}
    checkpoints/dino_vitbase16_pretrain.pth   torch.hub's DINO backbone (dreamsim sets the hub dir
                                              to cache_dir); its final ``norm.*`` is read and unused
    clip_vitb16_pretrain.pth.tar              {"state_dict": DINO-layout keys + "proj" [768, 512]}
    open_clip_vitb16_pretrain.pth.tar         the same for OpenCLIP (laion400m)

(dreamsim also requires ``dino_vitb16_pretrain.pth``, DINO's training checkpoint, for a projection
head the ensemble never uses; it is not read.)
"""

from __future__ import annotations

import dataclasses
import functools
import json
import re
from pathlib import Path

import einops
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from rae_nwm_jax.encoders.dinov2 import ACTIVATIONS, IMAGENET_MEAN, IMAGENET_STD
from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.eval.nets.midas import TimmAttention
from rae_nwm_jax.eval.nets.torch_weights import (MissingWeightsError, convert_state_dict, expected_keys, listed,
                                                 require_file, state_dict_file, torch_shape)

OPENAI_CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
OPENAI_CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
ADAPTER_DIR = "ensemble_lora"
ADAPTER_CONFIG = "adapter_config.json"
ADAPTER_WEIGHTS = ("adapter_model.safetensors", "adapter_model.bin")  # newer / older peft
_LORA_KEY = re.compile(r"^(?:base_model\.model\.)?extractor_list\.(\d+)\.model\.blocks\.(\d+)\.attn\.qkv\."
                       r"lora_([AB])(?:\.default)?\.weight$")


@dataclasses.dataclass(frozen=True)
class DreamSimViT:
    """One backbone of the ensemble; the defaults are ViT-B/16 at 224 px."""

    name: str
    file: str  # relative to the cache_dir
    readout: str  # "block_cls" (the last block's CLS, no final norm) | "proj" (final norm's CLS @ proj)
    act: str  # a key of dinov2.ACTIVATIONS
    ln_eps: float
    ln_pre: bool  # CLIP's ln_pre after the position embedding
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    width: int = 768
    depth: int = 12
    heads: int = 12
    mlp_dim: int = 3072
    patch: int = 16
    image: int = 224
    proj_dim: int = 512

    @property
    def tokens(self) -> int:
        return 1 + (self.image // self.patch) ** 2

    @property
    def feature_dim(self) -> int:
        return self.width if self.readout == "block_cls" else self.proj_dim


ENSEMBLE = (
    DreamSimViT("dino_vitb16", "checkpoints/dino_vitbase16_pretrain.pth", "block_cls", "gelu", 1e-6, False,
                IMAGENET_MEAN, IMAGENET_STD),
    DreamSimViT("clip_vitb16", "clip_vitb16_pretrain.pth.tar", "proj", "quick_gelu", 1e-5, True,
                OPENAI_CLIP_MEAN, OPENAI_CLIP_STD),
    DreamSimViT("open_clip_vitb16", "open_clip_vitb16_pretrain.pth.tar", "proj", "gelu", 1e-5, True,
                OPENAI_CLIP_MEAN, OPENAI_CLIP_STD),
)
_SOURCES = {
    "dino_vitb16": "torch.hub's facebookresearch/dino dino_vitbase16_pretrain.pth, which dreamsim(pretrained=True, "
                   "cache_dir=DIR) stores under DIR/checkpoints/",
    "clip_vitb16": "dreamsim's ensemble checkpoint zip",
    "open_clip_vitb16": "dreamsim's ensemble checkpoint zip",
}


class _Mlp(nn.Module):
    cfg: DreamSimViT

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        h = ACTIVATIONS[self.cfg.act](nn.Dense(self.cfg.mlp_dim, name="fc1")(x))
        return nn.Dense(self.cfg.width, name="fc2")(h)


class _Block(nn.Module):
    cfg: DreamSimViT

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:  # pre-norm
        ln = functools.partial(nn.LayerNorm, self.cfg.ln_eps)
        x = x + TimmAttention(self.cfg.heads, name="attn")(ln(name="norm1")(x))
        return x + _Mlp(self.cfg, name="mlp")(ln(name="norm2")(x))


class _PatchEmbed(nn.Module):
    cfg: DreamSimViT

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        p = self.cfg.patch
        return nn.Conv(self.cfg.width, (p, p), strides=(p, p), padding="VALID", name="proj")(x)


class ViT(nn.Module):
    """``x [B, S, S, 3]`` (normalized, ``S = cfg.image``) -> the backbone's feature ``[B, feature_dim]``."""

    cfg: DreamSimViT

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        cfg = self.cfg
        if tuple(x.shape[1:]) != (cfg.image, cfg.image, 3):
            raise InvalidInputError(f"DreamSim {cfg.name}: input must be [B, {cfg.image}, {cfg.image}, 3], "
                                    f"got {tuple(x.shape)}")
        tokens = einops.rearrange(_PatchEmbed(cfg, name="patch_embed")(x), "b h w d -> b (h w) d")
        init = nn.initializers.normal(0.02)
        cls = self.param("cls_token", init, (1, 1, cfg.width))
        x = jnp.concatenate([jnp.broadcast_to(cls, (x.shape[0], 1, cfg.width)), tokens], axis=1)
        x = x + self.param("pos_embed", init, (1, cfg.tokens, cfg.width))
        if cfg.ln_pre:
            x = nn.LayerNorm(cfg.ln_eps, name="pos_drop")(x)
        for i in range(cfg.depth):
            x = _Block(cfg, name=f"blocks_{i}")(x)
        if cfg.readout == "block_cls":
            return x[:, 0]
        x = nn.LayerNorm(cfg.ln_eps, name="norm")(x)
        return x[:, 0] @ self.param("proj", init, (cfg.width, cfg.proj_dim))


def embedding(params, images: jnp.ndarray, configs=ENSEMBLE) -> jnp.ndarray:
    """DreamSim's normalized embedding of ``images [B, S, S, 3]`` in [0, 1] (already resized, see
    ``pixel_metrics.dreamsim_preprocess``): ``[B, sum of feature_dim]``."""
    feats = []
    for cfg, p in zip(configs, params, strict=True):
        x = (images - jnp.asarray(cfg.mean, jnp.float32)) / jnp.asarray(cfg.std, jnp.float32)
        feats.append(ViT(cfg).apply({"params": p}, x))
    e = jnp.concatenate(feats, axis=-1)
    e = e - e.mean(axis=-1, keepdims=True)
    return e / jnp.linalg.norm(e, axis=-1, keepdims=True)


def distance(params, a: jnp.ndarray, b: jnp.ndarray, configs=ENSEMBLE) -> jnp.ndarray:
    """``1 - cos`` of the two embeddings (torch's ``cosine_similarity``, eps 1e-8): ``[B]``."""
    ea, eb = embedding(params, a, configs), embedding(params, b, configs)
    eps = 1e-8
    na = jnp.maximum(jnp.linalg.norm(ea, axis=-1), eps)
    nb = jnp.maximum(jnp.linalg.norm(eb, axis=-1), eps)
    return 1 - jnp.sum(ea * eb, axis=-1) / (na * nb)


@functools.lru_cache(maxsize=8)
def template(cfg: DreamSimViT):
    x = jax.ShapeDtypeStruct((1, cfg.image, cfg.image, 3), jnp.float32)
    return jax.eval_shape(ViT(cfg).init, jax.random.key(0), x)


def _module_key(mod: tuple[str, ...]) -> str:
    return ".".join(re.sub(r"^blocks_(\d+)$", r"blocks.\1", m) for m in mod)


def torch_key_shapes(cfg: DreamSimViT) -> dict[str, tuple[int, ...]]:
    """The keys and (torch-layout) shapes the backbone's file must hold, known-unused ones excluded."""
    return {k: torch_shape(path, shape) for k, (path, shape) in expected_keys(template(cfg), _module_key).items()}


def _adapter(cache_dir: Path, configs) -> dict[tuple[int, int], np.ndarray]:
    """peft's ``ensemble_lora`` as merged deltas ``{(backbone, block): alpha / r * B @ A [3D, D]}``."""
    what = "DreamSim LoRA adapter"
    folder = cache_dir / ADAPTER_DIR
    cfg_path = require_file(folder, ADAPTER_CONFIG, what, "dreamsim's ensemble checkpoint zip")
    try:
        acfg = json.loads(cfg_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InvalidInputError(f"{what}: {cfg_path} is not JSON ({e})") from None
    problems = []
    if sorted(acfg.get("target_modules") or []) != ["qkv"]:
        problems.append(f"target_modules {acfg.get('target_modules')!r} (DreamSim's is ['qkv'])")
    if acfg.get("bias", "none") != "none":
        problems.append(f"bias {acfg.get('bias')!r} (only 'none' is read)")
    for flag in ("use_dora", "fan_in_fan_out"):
        if acfg.get(flag):
            problems.append(f"{flag}=true (not supported)")
    for pattern in ("rank_pattern", "alpha_pattern"):
        if acfg.get(pattern):
            problems.append(f"a non-empty {pattern} (not supported)")
    if not isinstance(acfg.get("r"), int) or acfg["r"] <= 0 or not isinstance(acfg.get("lora_alpha"), (int, float)):
        problems.append(f"r={acfg.get('r')!r}, lora_alpha={acfg.get('lora_alpha')!r} (a positive int and a number)")
    if problems:
        raise InvalidInputError(f"{what}: {cfg_path} is not a DreamSim adapter this reader handles: "
                                + "; ".join(problems))
    r = acfg["r"]
    scaling = acfg["lora_alpha"] / (r ** 0.5 if acfg.get("use_rslora") else r)

    weights = next((folder / f for f in ADAPTER_WEIGHTS if (folder / f).is_file()), None)
    if weights is None:
        raise MissingWeightsError(f"{what}: neither of {', '.join(ADAPTER_WEIGHTS)} is in {folder} (dreamsim's "
                                  "ensemble checkpoint zip); copy the folder there (nothing is downloaded here)")
    if weights.suffix == ".safetensors":
        from safetensors.numpy import load_file

        try:
            sd = {k: np.asarray(v, np.float32) for k, v in load_file(str(weights)).items()}
        except Exception as e:  # safetensors raises its own error type for truncated / foreign files
            raise InvalidInputError(f"{what}: could not read {weights} ({type(e).__name__}: {e})") from e
    else:
        sd = state_dict_file(weights, what)

    pairs: dict[tuple[int, int], dict[str, np.ndarray]] = {}
    unknown = []
    for key, value in sd.items():
        m = _LORA_KEY.match(key)
        if m is None or int(m[1]) >= len(configs) or int(m[2]) >= configs[int(m[1])].depth:
            unknown.append(key)
            continue
        pairs.setdefault((int(m[1]), int(m[2])), {})[m[3]] = value
    wanted = {(i, j) for i, c in enumerate(configs) for j in range(c.depth)}
    missing = [f"extractor_list.{i}.model.blocks.{j}.attn.qkv.lora_{ab}.weight" for i, j in sorted(wanted)
               for ab in "AB" if ab not in pairs.get((i, j), {})]
    bad = []
    for (i, j), ab in sorted(pairs.items()):
        d = configs[i].width
        for name, shape in (("A", (r, d)), ("B", (3 * d, r))):
            if name in ab and ab[name].shape != shape:
                bad.append(f"extractor_list.{i}.model.blocks.{j}.attn.qkv.lora_{name}.weight "
                           f"{tuple(ab[name].shape)} (expected {shape})")
    if unknown or missing or bad:
        raise InvalidInputError(f"{what}: {weights} does not match the ensemble ({', '.join(c.name for c in configs)}"
                                f", r={r}): unknown keys: {listed(unknown) or '-'}; missing keys: "
                                f"{listed(missing) or '-'}; wrong shapes: {listed(bad) or '-'}")
    return {ij: np.float32(scaling) * (ab["B"] @ ab["A"]) for ij, ab in pairs.items()}


def load_dreamsim(cache_dir, configs=ENSEMBLE) -> list[dict]:
    """The ensemble's parameters (one Flax ``params`` tree per backbone, LoRA merged) from
    dreamsim's ``cache_dir``; every missing file, unknown key and wrong shape is named."""
    if cache_dir is None:
        raise MissingWeightsError("DreamSim needs dreamsim's cache_dir (ensemble_lora/ and the backbones): "
                                  "pass its path")
    root = Path(cache_dir)
    paths = [require_file(root / c.file, Path(c.file).name, f"DreamSim {c.name}", _SOURCES.get(c.name, "dreamsim"))
             for c in configs]
    deltas = _adapter(root, configs)
    out = []
    for i, (cfg, path) in enumerate(zip(configs, paths)):
        what = f"DreamSim {cfg.name}"
        sd = state_dict_file(path, what, unwrap="state_dict")
        unused = re.compile(r"^norm\.(weight|bias)$") if cfg.readout == "block_cls" else None
        for j in range(cfg.depth):
            key = f"blocks.{j}.attn.qkv.weight"
            if key in sd and sd[key].shape == deltas[(i, j)].shape:
                sd[key] = sd[key] + deltas[(i, j)]
        out.append(convert_state_dict(sd, template(cfg), module_key=_module_key, unused=unused,
                                      what=what, src=path)["params"])
    return out
