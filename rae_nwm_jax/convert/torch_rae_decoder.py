"""Convert the released RAE decoder (PyTorch ``model.pt`` state_dict) and ``stat.pt`` to Flax.

Names and layouts only (docs/protocol.md#rae-decoder). Loading follows the authors' ``strict=False``:
keys the decoder does not use (``mask_token``, an encoder's weights...) are reported, not fatal;
a missing or mis-shaped decoder tensor is an error that lists every offender.
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np

from rae_nwm_jax.convert.provenance import UNMEASURED, label, provenance
from rae_nwm_jax.torch_io import load_torch_file, to_numpy
from rae_nwm_jax.encoders.latent_stats import load_stats, to_token_layout
from rae_nwm_jax.encoders.rae_decoder import RAEDecoderConfig, save_rae_decoder
from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.hub import locate, resolve

# Flax sub-path -> torch name inside ``decoder_layers.i``: HF ViTMAELayer names as used by the RAE
# code (transformers < 5), and the transformers-5 names of the same tensors.
_LAYER_NAMES = {
    "layernorm_before": "layernorm_before",
    "layernorm_after": "layernorm_after",
    "attention/query": "attention.attention.query",
    "attention/key": "attention.attention.key",
    "attention/value": "attention.attention.value",
    "attention/output": "attention.output.dense",
    "intermediate": "intermediate.dense",
    "output": "output.dense",
}
_LAYER_NAMES_V5 = {
    **_LAYER_NAMES,
    "attention/query": "attention.q_proj",
    "attention/key": "attention.k_proj",
    "attention/value": "attention.v_proj",
    "attention/output": "attention.o_proj",
    "intermediate": "mlp.fc1",
    "output": "mlp.fc2",
}
_LAYER_RE = re.compile(r"^decoder_layers\.(\d+)\.(.+)\.(weight|bias)$")


@dataclasses.dataclass
class DecoderConversion:
    cfg: RAEDecoderConfig
    variables: dict
    ignored_keys: list[str]
    notes: list[str]
    checks: list[str] = dataclasses.field(default_factory=list)  # what was verified, for the model card


def _decoder_state_dict(obj, src: str) -> dict[str, np.ndarray]:
    sd = obj
    for k in ("model", "state_dict", "ema"):
        if isinstance(sd, dict) and "decoder_embed.weight" not in sd and isinstance(sd.get(k), dict):
            sd = sd[k]
    if not isinstance(sd, dict):
        raise InvalidInputError(f"{src}: expected a state_dict (a dict of tensors), got {type(obj).__name__}")
    sd = {k.replace("_orig_mod.", ""): v for k, v in sd.items()}
    if "decoder_embed.weight" not in sd and "decoder.decoder_embed.weight" in sd:
        sd = {k.removeprefix("decoder."): v for k, v in sd.items()}
    if "decoder_embed.weight" not in sd:
        raise InvalidInputError(
            f"{src}: no 'decoder_embed.weight' key, so this is not an RAE/ViT-MAE decoder state_dict "
            f"(first keys: {sorted(sd)[:8]})"
        )
    return {k: to_numpy(v) for k, v in sd.items() if hasattr(v, "shape")}


def config_from_json(path: str | Path) -> dict:
    """Fields of a ``decoder_config.json`` (HF ``ViTMAEConfig`` style) as :class:`RAEDecoderConfig` kwargs."""
    d = json.loads(Path(path).read_text())
    keys = {
        "hidden_size": "in_dim",
        "decoder_hidden_size": "hidden",
        "decoder_num_hidden_layers": "depth",
        "decoder_num_attention_heads": "heads",
        "decoder_intermediate_size": "mlp_dim",
        "patch_size": "patch",
        "num_channels": "channels",
        "layer_norm_eps": "ln_eps",
        "hidden_act": "hidden_act",
    }
    out = {ours: d[theirs] for theirs, ours in keys.items() if theirs in d}
    if "image_size" in d and "patch_size" in d:
        size = d["image_size"][0] if isinstance(d["image_size"], list) else d["image_size"]
        out["grid"] = size // d["patch_size"]
    return out


def _infer_config(sd: dict[str, np.ndarray], overrides: dict, src: str) -> RAEDecoderConfig:
    hidden, in_dim = sd["decoder_embed.weight"].shape
    depth = 1 + max((int(m.group(1)) for k in sd if (m := _LAYER_RE.match(k))), default=-1)
    fc1 = sd.get("decoder_layers.0.intermediate.dense.weight", sd.get("decoder_layers.0.mlp.fc1.weight"))
    pred_out = sd["decoder_pred.weight"].shape[0] if "decoder_pred.weight" in sd else None
    default = RAEDecoderConfig()
    channels = overrides.get("channels", default.channels)
    inferred = {"in_dim": in_dim, "hidden": hidden, "depth": depth}
    if fc1 is not None:
        inferred["mlp_dim"] = fc1.shape[0]
    if pred_out is not None:
        inferred["patch"] = int(round((pred_out // channels) ** 0.5))
    if "decoder_pos_embed" in sd:
        inferred["grid"] = int(round((sd["decoder_pos_embed"].shape[-2] - 1) ** 0.5))
    clash = {k: (v, inferred[k]) for k, v in overrides.items() if k in inferred and inferred[k] != v}
    if clash:
        raise InvalidInputError(
            f"{src}: the decoder config disagrees with the weights' shapes (field: config vs weights): {clash}"
        )
    return dataclasses.replace(default, **{**overrides, **inferred})


def convert_decoder_state_dict(sd: dict[str, np.ndarray], cfg: RAEDecoderConfig, src: str = "state_dict"):
    """Map torch keys -> ``{"params", "constants"}``; returns (variables, ignored_keys).

    Linear ``weight [out, in]`` -> Flax ``kernel [in, out]``; LayerNorm ``weight`` -> ``scale``.
    """
    params: dict = {}
    used, missing, misshaped = set(), [], []
    hd, mlp, pp = cfg.hidden, cfg.mlp_dim, cfg.patch * cfg.patch * cfg.channels

    def put(tree_path: str, key: str, shape: tuple, transform=lambda a: a):
        if key not in sd:
            missing.append(key)
            return
        a = sd[key]
        used.add(key)
        if a.shape != shape:
            misshaped.append(f"{key}: {a.shape}, expected {shape}")
            return
        node = params
        *parents, leaf = tree_path.split("/")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = np.ascontiguousarray(transform(a))

    def linear(flax_path, torch_name, din, dout):
        put(f"{flax_path}/kernel", f"{torch_name}.weight", (dout, din), lambda a: a.T)
        put(f"{flax_path}/bias", f"{torch_name}.bias", (dout,))

    def norm(flax_path, torch_name, dim):
        put(f"{flax_path}/scale", f"{torch_name}.weight", (dim,))
        put(f"{flax_path}/bias", f"{torch_name}.bias", (dim,))

    linear("decoder_embed", "decoder_embed", cfg.in_dim, hd)
    put("trainable_cls_token", "trainable_cls_token", (1, 1, hd))
    names = _LAYER_NAMES_V5 if "decoder_layers.0.attention.q_proj.weight" in sd else _LAYER_NAMES
    for i in range(cfg.depth):
        pre, dst = f"decoder_layers.{i}", f"decoder_layers_{i}"
        norm(f"{dst}/layernorm_before", f"{pre}.{names['layernorm_before']}", hd)
        norm(f"{dst}/layernorm_after", f"{pre}.{names['layernorm_after']}", hd)
        for proj in ("query", "key", "value", "output"):
            linear(f"{dst}/attention/{proj}", f"{pre}.{names['attention/' + proj]}", hd, hd)
        linear(f"{dst}/intermediate", f"{pre}.{names['intermediate']}", hd, mlp)
        linear(f"{dst}/output", f"{pre}.{names['output']}", mlp, hd)
    norm("decoder_norm", "decoder_norm", hd)
    linear("decoder_pred", "decoder_pred", hd, pp)

    if missing or misshaped:
        raise InvalidInputError(
            f"{src}: cannot build the RAE decoder ({cfg.depth} layers, hidden {hd}):"
            + (f"\n  missing keys: {missing}" if missing else "")
            + (f"\n  mis-shaped keys: {misshaped}" if misshaped else "")
        )
    from rae_nwm_jax.encoders.rae_decoder import mae_sincos_pos_embed

    n_pos = cfg.grid * cfg.grid + 1
    pos = sd.get("decoder_pos_embed")
    if pos is not None:
        used.add("decoder_pos_embed")
        if pos.shape != (1, n_pos, hd):
            raise InvalidInputError(f"{src}: decoder_pos_embed has shape {pos.shape}, expected {(1, n_pos, hd)}")
    else:
        pos = mae_sincos_pos_embed(hd, cfg.grid)[None]
    ignored = sorted(set(sd) - used)
    return {"params": params, "constants": {"decoder_pos_embed": np.asarray(pos, np.float32)}}, ignored


def load_latent_stats(path: str | Path, grid: int, dim: int) -> dict[str, np.ndarray]:
    """``stat.pt = {mean?, var}`` (authors' ``[D, h, w]``) -> constants ``latent_{mean,var}`` ``[L, D]``."""
    mean, var = load_stats(path)
    return {
        "latent_mean": to_token_layout(mean, (grid, grid), dim),
        "latent_var": to_token_layout(var, (grid, grid), dim),
    }


def convert_rae_decoder(
    src: str | Path, config_json: str | Path | None = None, stats: str | Path | None = None,
    trust: bool = False,
) -> DecoderConversion:
    """Read ``model.pt`` (+ optional ``decoder_config.json`` and ``stat.pt``) into Flax variables;
    each a local path or a Hub ``hf://`` path (``rae_nwm_jax.hub``).

    ``trust``: open ``src`` with the full unpickler (``rae_nwm_jax.torch_io``); off by default."""
    src = resolve(src, "RAE decoder")
    config_json = resolve(config_json, "decoder config") if config_json else None
    stats = resolve(stats, "RAE latent statistics") if stats else None
    sd = _decoder_state_dict(load_torch_file(src, "RAE decoder", trust=trust), str(src))
    overrides = config_from_json(config_json) if config_json else {}
    cfg = _infer_config(sd, overrides, str(src))
    variables, ignored = convert_decoder_state_dict(sd, cfg, str(src))
    notes = [] if "heads" in overrides else [f"no head count in a config: assumed the released {cfg.heads} heads"]
    if ignored:
        notes.append(f"ignored {len(ignored)} keys not used by the decoder (strict=False): {ignored[:10]}")
    if "decoder_pos_embed" not in sd:
        notes.append("decoder_pos_embed absent: recomputed the fixed 2D sin-cos table")
    if stats:
        variables["constants"].update(load_latent_stats(stats, cfg.grid, cfg.in_dim))
    else:
        notes.append("no --stats given: decode() will treat tokens as un-normalised DINOv2 features")
    n = sum(1 for k in sd if k not in ignored)
    checks = [f"all {n} decoder tensors present with the shapes of the inferred config ({cfg.depth} layers, hidden "
              f"{cfg.hidden}, MLP {cfg.mlp_dim}, patch {cfg.patch}, grid {cfg.grid}); {len(ignored)} unused keys "
              "ignored (strict=False)",
              *(nt for nt in notes if nt.startswith(("no head count", "decoder_pos_embed", "no --stats")))]
    return DecoderConversion(cfg, variables, ignored, notes, checks)


def convert_rae_decoder_to_dir(src, out_dir, config_json=None, stats=None, trust=False,
                               license: str | None = None) -> DecoderConversion:
    """``rae-nwm convert rae-decoder``: convert and write ``OUT_DIR/{config.json, variables/, README.md}``;
    the model card records the source files' SHA-256 and ``license`` (default: the source repo card's)."""
    located = locate(src, "RAE decoder")
    files = {label(located): located.path}
    for what, ref in (("config", config_json), ("stats", stats)):
        if ref:
            files[f"{what}: {ref}"] = resolve(ref, f"decoder {what}")
    conv = convert_rae_decoder(located.path, config_json, stats, trust=trust)
    prov = provenance("rae-nwm convert rae-decoder", located, files, license, conv.checks,
                      UNMEASURED.format(what="RAE decoder reference", tol="1e-4"), tags=("rae", "image-decoder"))
    save_rae_decoder(out_dir, conv.cfg, conv.variables, prov)
    return conv
