"""NWM's PyTorch CDiT checkpoints (facebookresearch/nwm ``train.py``) -> ``NWMConfig`` and Flax variables
(names and layouts only).

NWM's training checkpoint is ``{"model", "ema", "opt", "args", "epoch", "train_steps"[, "scaler"]}``
(``model`` saved from the compiled module, so its keys carry ``_orig_mod.``); ``isolated_nwm_infer.py``
loads ``ema``. A bare state dict is taken as well.

Key mapping (the rule of ``convert.torch_raenwm.torch_key``): torch ``a.N.b`` <-> Flax ``a_N/b``; a Linear
``weight [out, in]`` is a Flax ``kernel [in, out]``; the patch convolution ``x_embedder.proj.weight
[D, C, p, p]`` (OIHW) is a kernel ``[p, p, C, D]`` (HWIO); MHA ``cttn.in_proj_weight/bias`` are
``cttn/in_proj/{kernel, bias}`` (q;k;v columns, split by the module), ``cttn.bias_k/bias_v`` ``[1, 1, D]``
keep their shape, and ``pos_embed`` is a parameter.
"""

from __future__ import annotations

import functools
import re
from pathlib import Path

import jax
import numpy as np

from rae_nwm_jax.convert.torch_raenwm import check_keys, torch_key
from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.model.nwm_cdit import NWM_SIZES, NWMConfig, abstract_nwm_variables
from rae_nwm_jax.torch_io import load_torch_file, to_numpy

WHAT = "NWM checkpoint"
PATCH_CONV = "x_embedder.proj.weight"
WEIGHT_CHOICES = ("ema", "model")


def to_flax(key: str, a: np.ndarray) -> np.ndarray:
    """Torch layout -> Flax layout for the tensor named by torch ``key``."""
    if key == PATCH_CONV:
        return np.ascontiguousarray(a.transpose(2, 3, 1, 0))
    return np.ascontiguousarray(a.T) if a.ndim == 2 and key.endswith("weight") else a


def _torch_shape(key: str, flax_shape: tuple) -> tuple:
    if key == PATCH_CONV:
        kh, kw, cin, cout = flax_shape
        return (cout, cin, kh, kw)
    return tuple(flax_shape[::-1]) if len(flax_shape) == 2 and key.endswith("weight") else tuple(flax_shape)


def expected_torch_shapes(cfg: NWMConfig) -> dict[str, tuple[tuple[str, ...], tuple]]:
    """``torch key -> (flax path under params, torch shape)`` for every tensor of ``cfg``'s model."""
    return dict(_expected_torch_shapes(cfg))


@functools.lru_cache(maxsize=8)  # tracing the init for its shapes costs ~1 s at full depth
def _expected_torch_shapes(cfg: NWMConfig) -> dict[str, tuple[tuple[str, ...], tuple]]:
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(abstract_nwm_variables(cfg)["params"])[0]:
        names = tuple(p.key for p in path)
        key = torch_key("params", names)
        out[key] = (names, _torch_shape(key, leaf.shape))
    return out


# ------------------------------------------------------------------------------ reading checkpoints


NWM_SIGNATURE = "blocks.0.mlp.fc1.weight"  # timm's GELU Mlp in NWM's blocks; RAE-NWM's CDiT-DH has SwiGLU (mlp.w12)


def is_nwm_checkpoint(path: str | Path) -> bool:
    """Whether the PyTorch file ``path`` holds NWM's CDiT (its blocks' GELU MLP key), read memory-mapped
    and weights-only, so no tensor is loaded; False when it cannot be read that way (the RAE-NWM
    converter then gives its own error)."""
    import torch

    try:
        obj = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception:  # noqa: BLE001 -- unreadable this way: not recognised, the caller's converter reports
        return False
    if not isinstance(obj, dict):
        return False
    sds = [obj] + [obj[k] for k in WEIGHT_CHOICES if isinstance(obj.get(k), dict)]
    return any(re.sub(r"^(_orig_mod\.|module\.)+", "", str(k)) == NWM_SIGNATURE for sd in sds for k in sd)


def read_nwm_state_dict(src: str | Path, weights: str = "ema",
                        trust: bool = False) -> tuple[dict[str, np.ndarray], object, list[str]]:
    """Load ``src`` -> ``(state dict as float32 numpy, the checkpoint's args or None, notes)``.

    ``weights`` picks ``"ema"`` or ``"model"`` from a training checkpoint (it does not apply to a bare
    state dict); ``_orig_mod.`` (torch.compile) and ``module.`` (DDP) prefixes are stripped. ``trust``:
    open ``src`` with the full unpickler (``rae_nwm_jax.torch_io``); off by default.
    """
    if weights not in WEIGHT_CHOICES:
        raise InvalidInputError(f"weights={weights!r}; choose one of {WEIGHT_CHOICES}")
    obj = load_torch_file(src, WHAT, trust=trust)
    if not isinstance(obj, dict):
        raise InvalidInputError(f"{src}: expected NWM's checkpoint dict or a state_dict, got a {type(obj).__name__}")
    notes: list[str] = []
    if obj and all(hasattr(v, "shape") for v in obj.values()):
        sd, args = obj, None
        notes.append(f"{src} is a bare state_dict: weights={weights!r} does not apply")
    else:
        present = [k for k in WEIGHT_CHOICES if isinstance(obj.get(k), dict)]
        if not present:
            raise InvalidInputError(
                f"{src}: a checkpoint dict without 'ema' or 'model' weights (keys: {sorted(map(str, obj))}); "
                "pass NWM's training checkpoint (*.pth.tar) or a state_dict"
            )
        if weights not in present:
            raise InvalidInputError(f"{src}: has no '{weights}' weights; it holds {present} (choose with weights=)")
        sd, args = obj[weights], obj.get("args")
        notes.append(f"weights: '{weights}'" + (f" (train step {obj['train_steps']})" if "train_steps" in obj else ""))
    sd = {re.sub(r"^(_orig_mod\.|module\.)+", "", k).replace("._orig_mod.", "."): v for k, v in sd.items()}
    if PATCH_CONV not in sd or "pos_embed" not in sd:
        raise InvalidInputError(
            f"{src}: not an NWM CDiT checkpoint: '{PATCH_CONV}' or 'pos_embed' is missing "
            f"(first keys: {sorted(sd)[:6]})"
        )
    return {k: to_numpy(v) for k, v in sd.items()}, args, notes


def _arg(args, name: str):
    return args.get(name) if isinstance(args, dict) else getattr(args, name, None)


def _heads(hidden: int, args, heads: int | None, src) -> tuple[int, str]:
    """Heads from ``heads``, else the checkpoint's ``args`` (``num_heads``/``heads``, or an NWM size name in
    ``model``), else NWM's sizes by width; with the note saying which."""
    if heads is not None:
        return heads, f"heads {heads} as given"
    for name in ("num_heads", "heads"):
        value = _arg(args, name)
        if isinstance(value, int) and not isinstance(value, bool):
            return value, f"heads {value} from the checkpoint's args.{name}"
    size = _arg(args, "model")
    if isinstance(size, str) and size in NWM_SIZES:
        return NWM_SIZES[size]["heads"], f"heads {NWM_SIZES[size]['heads']} from the checkpoint's args.model={size!r}"
    by_width = {s["hidden"]: (name, s["heads"]) for name, s in NWM_SIZES.items()}
    if hidden in by_width:
        name, value = by_width[hidden]
        return value, f"heads not recorded: {value}, NWM's {name} at width {hidden}"
    sizes = ", ".join(f"{name}: {s['hidden']}" for name, s in NWM_SIZES.items())
    raise InvalidInputError(
        f"{src}: cannot tell the attention heads of this NWM CDiT: they do not show in the tensor shapes, the "
        f"checkpoint records none and width {hidden} is none of NWM's sizes "
        f"({sizes}); pass --heads N (heads=N in Python)"
    )


def infer_nwm_config(sd: dict[str, np.ndarray], args=None, heads: int | None = None,
                     src: str = "state_dict") -> tuple[NWMConfig, list[str]]:
    """``NWMConfig`` from the tensor shapes (patch and widths from the patch conv, grid and context from
    ``pos_embed [context+1, (grid/patch)^2, hidden]``, depth from the block indices, mlp_ratio from
    ``fc1``, learn_sigma from the final linear) and the heads (:func:`_heads`); returns ``(cfg, notes)``."""

    def shape(key: str, ndim: int) -> tuple:
        if key not in sd or sd[key].ndim != ndim:
            got = sd[key].shape if key in sd else "missing"
            raise InvalidInputError(f"{src}: tensor {key} ({got}) is needed with {ndim} dims to infer the model size")
        return sd[key].shape

    hidden, in_dim, patch, patch_w = shape(PATCH_CONV, 4)
    if patch != patch_w:
        raise InvalidInputError(f"{src}: {PATCH_CONV} has a non-square {patch}x{patch_w} patch")
    context_plus_1, patches, pos_width = shape("pos_embed", 3)
    side = int(round(patches**0.5))
    if side * side != patches or pos_width != hidden:
        raise InvalidInputError(f"{src}: pos_embed {sd['pos_embed'].shape} is not [context+1, side^2, {hidden}]")
    mlp_hidden = shape("blocks.0.mlp.fc1.weight", 2)[0]
    mlp_ratio = mlp_hidden / hidden
    if int(hidden * mlp_ratio) != mlp_hidden:
        mlp_ratio = float(np.nextafter(mlp_ratio, np.inf))
    out = shape("final_layer.linear.weight", 2)[0] // (patch * patch)
    if out not in (in_dim, 2 * in_dim):
        raise InvalidInputError(
            f"{src}: final_layer.linear gives {out} channels per pixel, expected {in_dim} or {2 * in_dim}"
        )
    n_heads, note = _heads(hidden, args, heads, src)
    depth = len({int(m.group(1)) for k in sd if (m := re.match(r"^blocks\.(\d+)\.", k))})
    cfg = NWMConfig(in_dim=in_dim, grid=side * patch, patch=patch, hidden=hidden, depth=depth, heads=n_heads,
                    mlp_ratio=mlp_ratio, context=context_plus_1 - 1, learn_sigma=out == 2 * in_dim)  # fmt: skip
    return cfg, [note]


def convert_nwm_state_dict(sd: dict[str, np.ndarray], cfg: NWMConfig, src: str = "state_dict") -> dict:
    """Map every tensor of ``sd`` onto ``cfg``'s variables ``{"params": ...}`` (float32 numpy); one
    ``InvalidInputError`` lists every missing, mis-shaped and unknown key."""
    expected = expected_torch_shapes(cfg)
    missing = sorted(set(expected) - set(sd))
    misshaped = [f"{k}: {tuple(sd[k].shape)}, expected {expected[k][1]}" for k in expected
                 if k in sd and tuple(sd[k].shape) != expected[k][1]]  # fmt: skip
    unknown = sorted(set(sd) - set(expected))
    check_keys(f"{src} does not match the NWM CDiT inferred from its shapes ({describe(cfg)})", missing, misshaped,
               unknown)
    params: dict = {}
    for key, (path, _) in expected.items():
        node = params
        for p in path[:-1]:
            node = node.setdefault(p, {})
        node[path[-1]] = np.asarray(to_flax(key, sd[key]), np.float32)  # no second copy of float32 tensors
    return {"params": params}


def describe(cfg: NWMConfig) -> str:
    return (f"depth {cfg.depth}, hidden {cfg.hidden}, {cfg.heads} heads, patch {cfg.patch}, grid {cfg.grid}, "
            f"context {cfg.context}, in_dim {cfg.in_dim}, learn_sigma {cfg.learn_sigma}")  # fmt: skip


def convert_nwm(path: str | Path, weights: str = "ema", trust: bool = False,
                heads: int | None = None) -> tuple[NWMConfig, dict]:
    """Read NWM's checkpoint ``path`` (its training dict or a bare state dict) -> ``(NWMConfig, {"params": ...,
    "constants": {}})``, the world-model variables of every loader (float32 numpy leaves; NWM has no constants).

    ``weights``: ``"ema"`` (what NWM's inference loads) or ``"model"``; ``trust``: open the file with the
    full unpickler (``rae_nwm_jax.torch_io``); ``heads``: the attention heads, needed only when neither
    the checkpoint's args nor NWM's sizes tell them (:func:`infer_nwm_config`).
    """
    sd, args, _ = read_nwm_state_dict(path, weights, trust)
    cfg, _ = infer_nwm_config(sd, args, heads, str(path))
    return cfg, {**convert_nwm_state_dict(sd, cfg, str(path)), "constants": {}}


def convert_nwm_to_dir(src, out_dir, weights: str = "ema", trust: bool = False, heads: int | None = None,
                       license: str | None = None) -> NWMConfig:
    """``rae-nwm convert nwm``: convert ``src`` (a local file or ``hf://`` path) and write the world-model
    folder (``config.json`` with ``model.family = "nwm"``, ``variables/``, the model card with the
    source's SHA-256 and ``license``). Returns the config."""
    from rae_nwm_jax.convert.provenance import UNMEASURED, label, provenance
    from rae_nwm_jax.hub import locate
    from rae_nwm_jax.model.store import save_world_model

    located = locate(src, "NWM checkpoint")
    cfg, variables = convert_nwm(located.path, weights, trust, heads)
    prov = provenance("rae-nwm convert nwm", located, {label(located): located.path}, license,
                      [f"{weights} weights; {describe(cfg)}"],
                      UNMEASURED.format(what="NWM CDiT re-statement", tol="1e-4 of the output scale"),
                      tags=("world-model", "navigation", "nwm", "cdit"))
    source = str(located.ref) if located.ref else str(Path(src).absolute())
    save_world_model(out_dir, cfg, variables, provenance=prov, source=source, weights=weights)
    return cfg
