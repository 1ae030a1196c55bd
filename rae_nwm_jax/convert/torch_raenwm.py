"""The authors' PyTorch RAE-NWM checkpoints <-> this package's world-model folders (names and layouts only).

``convert raenwm`` writes a world-model folder (``rae_nwm_jax.model.store``) whose ``config.json``
also records the source and the conversion notes (docs/conversion.md#rae-nwm-checkpoint,
docs/conversion.md#state-dict-keys).

Key mapping (one rule, both directions): torch ``a.N.b`` <-> Flax ``a_N/b``; a Linear ``weight
[out, in]`` is a Flax ``kernel [in, out]``; the 1x1 convs ``x_embedder(_head).proj.weight [out, in,
1, 1]`` are Dense kernels ``W[:, :, 0, 0].T``; MHA ``cttn.in_proj_weight/bias`` are
``cttn/in_proj/{kernel, bias}``; ``pos_embed`` and every Fourier ``W`` live in ``constants``.
The RoPE buffers are recomputed (checked against the file) and the unused ``head_cond_projector``
and ``final_cond_proj`` are only reported.
"""

from __future__ import annotations

import dataclasses
import functools
import re
from pathlib import Path

import jax
import numpy as np

from rae_nwm_jax.convert.provenance import UNMEASURED, label, provenance
from rae_nwm_jax.torch_io import load_torch_file, to_numpy
from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.hub import locate, resolve
from rae_nwm_jax.model.store import save_world_model
from rae_nwm_jax.model.world_model import WorldModelConfig, abstract_variables
from rae_nwm_jax.nn.rope import rope_2d_tables
from rae_nwm_jax.nn.swiglu import swiglu_hidden

UNUSED_PREFIXES = ("head_cond_projector.", "final_cond_proj.")
ROPE_BUFFERS = ("feat_rope.freqs_cos", "feat_rope.freqs_sin", "head_feat_rope.freqs_cos", "head_feat_rope.freqs_sin")
CONV_EMBEDDERS = ("x_embedder", "x_embedder_head")
# DiT size names (``args.model = "CDiT-B/2"``) -> backbone heads, as in DiT.
_HEADS_BY_SIZE = {"S": 6, "B": 12, "L": 16, "XL": 16}


@dataclasses.dataclass
class Conversion:
    cfg: WorldModelConfig
    variables: dict
    notes: list[str]


# ---------------------------------------------------------------------------------------- key rule


def torch_key(collection: str, path: tuple[str, ...]) -> str:
    """Flax ``(collection, path)`` -> torch state-dict key, e.g. ``blocks_3/attn/qkv/kernel`` -> ``blocks.3.attn.qkv.weight``."""
    *mods, leaf = (re.sub(r"_(\d+)$", r".\1", p) for p in path)
    if mods and mods[-1] == "in_proj":  # torch MHA keeps its packed projection as two flat tensors
        return ".".join([*mods[:-1], f"in_proj_{'weight' if leaf == 'kernel' else leaf}"])
    return ".".join([*mods, "weight" if leaf == "kernel" else leaf])


def _layout(key: str, ndim: int) -> str:
    """How the torch tensor ``key`` differs from its Flax leaf: "conv", "transpose" or "same"."""
    if key.split(".")[0] in CONV_EMBEDDERS and key.endswith(".proj.weight"):
        return "conv"
    return "transpose" if ndim == 2 and key.endswith("weight") else "same"


def to_flax(key: str, a: np.ndarray) -> np.ndarray:
    """Torch layout -> Flax layout for the tensor named by torch ``key`` (a 1x1 conv ``[out, in, 1, 1]``
    becomes a kernel ``[in, out]``)."""
    layout = _layout(key, a.ndim)
    if layout == "conv":
        return np.ascontiguousarray(a[:, :, 0, 0].T)
    return np.ascontiguousarray(a.T) if layout == "transpose" else a


def to_torch(key: str, a: np.ndarray) -> np.ndarray:
    """Flax layout -> torch layout (inverse of :func:`to_flax`)."""
    layout = _layout(key, a.ndim)
    if layout == "conv":
        return np.ascontiguousarray(a.T[:, :, None, None])
    return np.ascontiguousarray(a.T) if layout == "transpose" else a


def _torch_shape(key: str, flax_shape: tuple) -> tuple:
    layout = _layout(key, len(flax_shape))
    if layout == "conv":
        return (*flax_shape[::-1], 1, 1)
    return tuple(flax_shape[::-1]) if layout == "transpose" else tuple(flax_shape)


def expected_torch_shapes(cfg: WorldModelConfig) -> dict[str, tuple[str, tuple[str, ...], tuple]]:
    """``torch key -> (collection, flax path, torch shape)`` for every tensor of ``cfg``'s model."""
    return dict(_expected_torch_shapes(cfg))


@functools.lru_cache(maxsize=8)  # tracing the model's init for its shapes takes ~0.5 s; convert, check and export share it
def _expected_torch_shapes(cfg: WorldModelConfig) -> dict[str, tuple[str, tuple[str, ...], tuple]]:
    out = {}
    for collection, tree in abstract_variables(cfg).items():
        for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
            names = tuple(p.key for p in path)
            key = torch_key(collection, names)
            out[key] = (collection, names, _torch_shape(key, leaf.shape))
    return out


# ------------------------------------------------------------------------------ reading checkpoints


def read_state_dict(src: str | Path, weights: str | None = None, trust: bool = False) -> tuple[dict[str, np.ndarray], object, list[str]]:
    """Load ``src`` -> ``(state_dict as numpy, args or None, notes)``.

    Accepts the reference training checkpoint (``{"model", "ema", "opt", "args", ...}``; ``weights``
    picks ``"ema"`` or ``"model"``, default ``ema`` when present) or a bare ``state_dict``; strips
    ``_orig_mod.`` (torch.compile) and ``module.`` (DDP) prefixes. ``trust``: open ``src`` with the
    full unpickler (``rae_nwm_jax.torch_io``); off by default.
    """
    obj = load_torch_file(src, "RAE-NWM checkpoint", trust=trust)
    notes: list[str] = []
    if not isinstance(obj, dict):
        raise InvalidInputError(f"{src}: expected a checkpoint dict or a state_dict, got a {type(obj).__name__}")
    is_bare = all(hasattr(v, "shape") for v in obj.values())
    args = None if is_bare else obj.get("args")
    if is_bare:
        if weights is not None:
            notes.append(f"{src} is a bare state_dict: --weights {weights} does not apply")
        sd = obj
    else:
        present = [k for k in ("ema", "model") if isinstance(obj.get(k), dict)]
        if not present:
            raise InvalidInputError(
                f"{src}: a checkpoint dict without 'ema' or 'model' weights (keys: {sorted(obj)}); "
                "pass the training checkpoint (*.pth.tar) or a state_dict"
            )
        choice = weights or present[0]
        if choice not in present:
            raise InvalidInputError(f"{src}: has no '{choice}' weights; it holds {present} (choose with --weights)")
        sd = obj[choice]
        notes.append(f"weights: '{choice}'" + (f" (epoch {obj['epoch']})" if "epoch" in obj else ""))
    sd = {re.sub(r"^(_orig_mod\.|module\.)+", "", k).replace("._orig_mod.", "."): v for k, v in sd.items()}
    if "x_embedder.proj.weight" not in sd or "blocks.0.adaLN_modulation.1.weight" not in sd:
        raise InvalidInputError(
            f"{src}: not a CDiT-DH (RAE-NWM) checkpoint: 'x_embedder.proj.weight' or "
            f"'blocks.0.adaLN_modulation.1.weight' is missing (first keys: {sorted(sd)[:6]})"
        )
    return {k: to_numpy(v) for k, v in sd.items()}, args, notes


def _count(sd: dict, prefix: str) -> int:
    return len({int(m.group(1)) for k in sd if (m := re.match(rf"^{prefix}\.(\d+)\.", k))})


def _mlp_ratio(dim: int, hidden: int, where: str) -> float:
    for ratio in sorted({round(1.5 * hidden / dim * 8 + d) / 8 for d in (-1, 0, 1)}):
        if ratio > 0 and swiglu_hidden(dim, ratio) == hidden:
            return ratio
    raise InvalidInputError(f"{where}: SwiGLU hidden width {hidden} fits no mlp_ratio for width {dim}")


def _heads_from_args(args) -> int | None:
    for name in ("num_heads", "heads"):
        if isinstance(getattr(args, name, None), int):
            return getattr(args, name)
    m = re.match(r"^\w+-(S|B|L|XL)(/\d+)?$", str(getattr(args, "model", "")))
    return _HEADS_BY_SIZE[m.group(1)] if m else None


def infer_config(sd: dict[str, np.ndarray], args=None, heads: int | None = None, head_heads: int | None = None):
    """``WorldModelConfig`` from the tensor shapes; returns ``(cfg, notes)``.

    Heads come from ``heads``/``head_heads`` when given, else the RoPE buffers' head width, else
    ``args`` (``num_heads`` or a DiT size name such as ``CDiT-B/2``), else head width 64 (backbone)
    and 128 (DDT head), the reference's.
    """
    notes = []

    def shape(key: str, ndim: int) -> tuple:
        if key not in sd or sd[key].ndim != ndim:
            got = sd[key].shape if key in sd else "missing"
            raise InvalidInputError(f"checkpoint tensor {key} ({got}) is needed with {ndim} dims to infer the model size")
        return sd[key].shape

    hidden, in_dim = shape("x_embedder.proj.weight", 4)[:2]
    context_plus_1, tokens, _ = shape("pos_embed", 3)
    grid = int(round(tokens**0.5))
    if grid * grid != tokens:
        raise InvalidInputError(f"pos_embed has {tokens} tokens per frame, not a square grid")

    def n_heads(override, rope_key, width, from_args, default_hd, what):
        if override:
            return override
        if rope_key in sd:
            return width // sd[rope_key].shape[-1]
        if from_args:
            notes.append(f"{what} heads {from_args} taken from the checkpoint's args")
            return from_args
        if width % default_hd:
            raise InvalidInputError(
                f"the checkpoint does not record the {what} heads and width {width} is not a multiple of the "
                f"reference head width {default_hd}: pass --{'head-' if what == 'DDT head' else ''}heads"
            )
        notes.append(f"{what} heads not recorded: assumed head width {default_hd} ({width // default_hd} heads)")
        return width // default_hd

    kw = dict(
        in_dim=in_dim, grid=grid, hidden=hidden, context=context_plus_1 - 1,
        depth=_count(sd, "blocks"),
        heads=n_heads(heads, "feat_rope.freqs_cos", hidden, _heads_from_args(args), 64, "backbone"),
        mlp_ratio=_mlp_ratio(hidden, shape("blocks.0.mlp.w3.weight", 2)[1], "blocks.0.mlp"),
        fourier_dim=shape("t_embedder.W", 1)[0],
        use_ddt_head="x_embedder_head.proj.weight" in sd,
    )  # fmt: skip
    if kw["use_ddt_head"]:
        head_hidden = shape("x_embedder_head.proj.weight", 4)[0]
        kw.update(
            head_hidden=head_hidden, head_depth=_count(sd, "head_blocks"),
            head_heads=n_heads(head_heads, "head_feat_rope.freqs_cos", head_hidden, None, 128, "DDT head"),
            head_mlp_ratio=_mlp_ratio(head_hidden, shape("head_blocks.0.mlp.w3.weight", 2)[1], "head_blocks.0.mlp"),
        )  # fmt: skip
    if "dyn_gate.1.weight" in sd:
        kw["conditioning"] = "learned_gate"
    else:  # this package's ablations (not in the reference code)
        kw["conditioning"] = "mlp" if "cond_mlp.1.weight" in sd else "scheduled_gate" if "dyn_fuse.1.weight" in sd else "add"
        notes.append(f"no dyn_gate: conditioning inferred as the '{kw['conditioning']}' ablation")
    return WorldModelConfig(**kw), notes


def check_keys(what: str, missing, misshaped, unknown) -> None:
    """One ``InvalidInputError`` headed ``what`` listing every missing, mis-shaped and unknown checkpoint
    key (each list sorted by the caller), or nothing when all three are empty."""
    if missing or misshaped or unknown:
        raise InvalidInputError(
            f"{what}:"
            + (f"\n  missing keys ({len(missing)}): {missing}" if missing else "")
            + (f"\n  mis-shaped keys ({len(misshaped)}): {misshaped}" if misshaped else "")
            + (f"\n  unknown keys ({len(unknown)}): {unknown}" if unknown else "")
        )


def convert_state_dict(sd: dict[str, np.ndarray], cfg: WorldModelConfig, src: str = "state_dict") -> tuple[dict, list[str]]:
    """Map every tensor of ``sd`` onto ``cfg``'s variables; one ValueError lists all bad keys."""
    expected = expected_torch_shapes(cfg)
    missing = sorted(set(expected) - set(sd))
    misshaped = [f"{k}: {sd[k].shape}, expected {expected[k][2]}" for k in expected if k in sd and sd[k].shape != expected[k][2]]
    extra = set(sd) - set(expected)
    unused = sorted(k for k in extra if k.startswith(UNUSED_PREFIXES))
    rope = sorted(k for k in extra if k in ROPE_BUFFERS)
    unknown = sorted(extra - set(unused) - set(rope))
    check_keys(f"{src} does not match the CDiT-DH inferred from its shapes ({_describe(cfg)})", missing, misshaped,
               unknown)
    notes = []
    if unused:
        notes.append(f"not converted (present in the reference but unused in its forward pass): {unused}")
    for key in rope:
        prefix = "head_" if key.startswith("head_") else ""
        width = cfg.head_hidden // cfg.head_heads if prefix else cfg.hidden // cfg.heads
        ours = rope_2d_tables(cfg.grid, width, cfg.rope_theta)[0 if key.endswith("cos") else 1]
        if sd[key].shape != ours.shape or np.abs(sd[key] - ours).max() > 1e-5:
            raise InvalidInputError(f"{src}: RoPE buffer {key} differs from the recomputed 2D RoPE table (theta {cfg.rope_theta})")
    variables: dict = {"params": {}, "constants": {}}
    for key, (collection, path, _) in expected.items():
        node = variables[collection]
        for p in path[:-1]:
            node = node.setdefault(p, {})
        node[path[-1]] = to_flax(key, sd[key]).astype(np.float32)
    return variables, notes


def _describe(cfg: WorldModelConfig) -> str:
    head = f", DDT head {cfg.head_depth}x{cfg.head_hidden}/{cfg.head_heads} heads" if cfg.use_ddt_head else ", no DDT head"
    return f"depth {cfg.depth}, hidden {cfg.hidden}, {cfg.heads} heads, context {cfg.context}, grid {cfg.grid}{head}"


def convert_raenwm(src, weights: str | None = None, heads: int | None = None, head_heads: int | None = None,
                   trust: bool = False) -> Conversion:
    """Read the authors' checkpoint ``src`` (a path, a Hub repo id or ``hf://`` path: ``rae_nwm_jax.hub``)
    into ``(cfg, variables, notes)``; ``trust`` as in ``read_state_dict``."""
    return _convert(resolve(src, "RAE-NWM checkpoint"), weights, heads, head_heads, trust)[0]


def _convert(src: Path, weights, heads, head_heads, trust) -> tuple[Conversion, dict[str, np.ndarray]]:
    sd, args, notes = read_state_dict(src, weights, trust)
    cfg, cfg_notes = infer_config(sd, args, heads, head_heads)
    variables, map_notes = convert_state_dict(sd, cfg, str(src))
    return Conversion(cfg, variables, [*notes, *cfg_notes, *map_notes, f"model: {_describe(cfg)}"]), sd


def round_trip_checks(sd: dict[str, np.ndarray], conv: Conversion) -> list[str]:
    """What the conversion verified, measured: the converted variables exported back to the reference
    layout against the source tensors (max-abs difference; 0 when every tensor landed where it
    belongs), and the recomputed RoPE tables against the file's buffers."""
    back = export_state_dict(conv.cfg, conv.variables)
    learned = list(expected_torch_shapes(conv.cfg))
    err = max(float(np.abs(back[k] - sd[k]).max(initial=0.0)) for k in learned)
    checks = [f"all {len(learned)} CDiT-DH tensors present with their reference shapes "
              f"({_describe(conv.cfg)}), no unknown keys"]
    rope = [k for k in ROPE_BUFFERS if k in sd]
    if rope:
        rope_err = max(float(np.abs(back[k] - sd[k]).max()) for k in rope)
        checks.append(f"RoPE buffers {', '.join(rope)} equal the recomputed 2D tables: max-abs difference {rope_err:.3g}")
    unused = sorted(k for k in sd if k.startswith(UNUSED_PREFIXES))
    if unused:
        checks.append(f"{len(unused)} tensors unused by the reference forward pass not converted: {unused}")
    checks.append(f"layout round trip (export back to the reference state_dict): max-abs difference {err:.3g} "
                  f"over the {len(learned)} tensors")
    return checks


def convert_raenwm_to_dir(src, out_dir, weights=None, heads=None, head_heads=None, trust=False,
                          license: str | None = None) -> Conversion:
    """``rae-nwm convert raenwm``: convert ``src`` and write the folder with its model card (the
    source and its SHA-256, the checks of :func:`round_trip_checks`; ``license`` for the card)."""
    located = locate(src, "RAE-NWM checkpoint")
    conv, sd = _convert(located.path, weights, heads, head_heads, trust)
    checks = round_trip_checks(sd, conv)
    prov = provenance("rae-nwm convert raenwm", located, {label(located): located.path}, license, checks,
                      UNMEASURED.format(what="CDiT-DH reference", tol="1e-4 of the output scale"),
                      tags=("world-model", "navigation", "cdit-dh"))
    source = str(located.ref) if located.ref else str(Path(src).absolute())
    save_world_model(out_dir, conv.cfg, conv.variables, provenance=prov, source=source, notes=conv.notes,
                     tokens={"normalized": True})  # the authors' model always sees RAE-normalized tokens
    return conv


# ------------------------------------------------------------------------------------------ export


def export_state_dict(cfg: WorldModelConfig, variables: dict) -> dict[str, np.ndarray]:
    """``{"params", "constants"}`` -> the reference state_dict (numpy, torch layouts).

    Adds the RoPE buffers and, with the DDT head, zero ``head_cond_projector`` / ``final_cond_proj``
    (unused in the forward pass) so the authors' ``load_state_dict(strict=True)`` accepts it.
    """
    sd = {}
    for key, (collection, path, shape) in expected_torch_shapes(cfg).items():
        node = variables[collection]
        for p in path:
            node = node[p]
        sd[key] = to_torch(key, np.asarray(node, np.float32))
        if sd[key].shape != shape:
            raise InvalidInputError(f"variables {collection}/{'/'.join(path)} has shape {np.shape(node)}; the config needs {shape}")
    cos, sin = rope_2d_tables(cfg.grid, cfg.hidden // cfg.heads, cfg.rope_theta)
    sd["feat_rope.freqs_cos"], sd["feat_rope.freqs_sin"] = cos, sin
    if cfg.use_ddt_head:
        cos, sin = rope_2d_tables(cfg.grid, cfg.head_hidden // cfg.head_heads, cfg.rope_theta)
        sd["head_feat_rope.freqs_cos"], sd["head_feat_rope.freqs_sin"] = cos, sin
        for name in ("head_cond_projector", "final_cond_proj"):
            sd[f"{name}.weight"] = np.zeros((cfg.head_hidden, cfg.hidden), np.float32)
            sd[f"{name}.bias"] = np.zeros((cfg.head_hidden,), np.float32)
    return sd


def export_raenwm(cfg: WorldModelConfig, variables: dict, out_pt) -> Path:
    """``rae-nwm export raenwm``: world model -> ``torch.save(state_dict)`` in the reference layout."""
    import torch

    sd = {k: torch.from_numpy(np.array(v, np.float32)) for k, v in export_state_dict(cfg, variables).items()}
    out = Path(out_pt)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(sd, out)
    return out
