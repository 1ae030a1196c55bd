"""``rae-nwm export planner``: camera frames -> encoder -> CEM plan, as one ``jax.export`` program.

The folder holds ``planner.bin`` (the serialized ``jax.export.Exported``, for the chosen platforms,
with a symbolic batch size), ``weights.npz`` (its weight arguments, in order), ``planner.json``
(the settings, the input and output layout, the requirements and both files' sha256) and
``load_planner.py``, a loader that needs only ``jax``, ``numpy`` and ``flatbuffers`` (which
``jax.export.deserialize`` imports)::

    from load_planner import load_planner, step_key   # the file in the folder
    plan = load_planner("planner_dir")
    actions, actions_normalized, score = plan(context_frames, goal_frame, keys)

``context_frames`` ``uint8 [B, C, H, W, 3]`` (oldest first) and ``goal_frame`` ``uint8 [B, H, W,
3]`` are camera frames as the camera gives them, of the ``H x W`` the program was exported for
(``--view-size``; default the prepared frame size, square); the program prepares them as the
token cache's frames were (:func:`rae_nwm_jax.data.frames.prepare_frames`: the 4:3 centre crop and
PIL's bilinear resize to the world model's frame size, then the encoder's own resize), exactly as
:meth:`serve.planner.Planner.encode_frames` does. The loader refuses frames of another size or
dtype. ``keys`` ``uint32 [B, 2]``: raw keys, ``step_key(seed, step)`` (the loader's, equal to
``serve.planner.step_key``) reproduces a server decision; outputs as :class:`serve.planner.Plan`.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from rae_nwm_jax.data import nwm_format
from rae_nwm_jax.data.actions import action_to_metric
from rae_nwm_jax.data.frames import prepare_frames
from rae_nwm_jax.encoders.encoder import encode_images
from rae_nwm_jax.encoders.vae_tokens import VAETokenEncoder
from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.planning.cem import cem_plan
from rae_nwm_jax.serve.planner import PlanSettings, Planner

PLATFORMS = ("cpu", "cuda", "tpu", "rocm")

LOADER = '''"""Load the planner that `rae-nwm export planner` wrote into this folder.

Requires jax (at least the version in planner.json's "requires"), numpy and flatbuffers (which
jax.export.deserialize imports); neither flax nor rae_nwm_jax.

    from load_planner import load_planner, step_key
    plan = load_planner(folder)
    actions, actions_normalized, score = plan(context_frames, goal_frame, keys)

context_frames uint8 [B, C, H, W, 3] (oldest first) and goal_frame uint8 [B, H, W, 3]: camera frames
of planner.json's view_hw = [H, W], as the camera gives them (the program crops and resizes them);
keys uint32 [B, 2], step_key(seed, step) for decision `step` of a session with `seed`. Outputs:
actions [B, T, 3] (dx, dy metres, dyaw radians), actions_normalized [B, T, 3], score [B].
"""
import hashlib
import json
import pathlib

import jax
import numpy as np


def step_key(seed, step):
    """Raw uint32 [2] key of a session's decision `step`: fold_in(key(seed), step)."""
    return np.asarray(jax.random.key_data(jax.random.fold_in(jax.random.key(seed), step)))


def _checked(path, meta):
    """`path`, once its sha256 is the one planner.json records."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    if digest.hexdigest() != meta["sha256"][path.name]:
        raise ValueError(f"{path} is not the file `rae-nwm export planner` wrote (truncated or modified: "
                         "its sha256 differs from the one in planner.json); export the planner again")
    return path


def _frames(name, value, shape):
    a = np.asarray(value)
    if a.dtype != np.uint8 or a.shape[1:] != tuple(shape[1:]) or len(a) < 1 or \\
            (shape[0] is not None and len(a) != shape[0]):
        want = ", ".join(["B" if shape[0] is None else str(shape[0]), *map(str, shape[1:])])
        raise ValueError(f"{name} must be uint8 [{want}] (camera frames of {shape[-3]}x{shape[-2]} pixels, "
                         f"as the planner was exported for), got {a.dtype} {list(a.shape)}")
    return a


def load_planner(folder):
    folder = pathlib.Path(folder)
    meta = json.loads((folder / "planner.json").read_text())
    blob = _checked(folder / "planner.bin", meta).read_bytes()
    try:
        exported = jax.export.deserialize(bytearray(blob))
    except Exception as e:  # the parser's own errors say little (e.g. "KeyError -11")
        raise ValueError(f"{folder / 'planner.bin'}: jax {jax.__version__} cannot read this program "
                         f"({type(e).__name__}: {e}); it needs {', '.join(meta['requires'])}") from None
    with np.load(_checked(folder / "weights.npz", meta)) as z:
        weights = [z[f"w{i:05d}"] for i in range(meta["num_weights"])]
    (h, w), c = meta["view_hw"], meta["context"]

    def plan(context_frames, goal_frame, keys):
        ctx = _frames("context_frames", context_frames, (None, c, h, w, 3))
        goal = _frames("goal_frame", goal_frame, (len(ctx), h, w, 3))
        keys = np.asarray(keys)
        if keys.dtype != np.uint32 or keys.shape != (len(ctx), 2):
            raise ValueError(f"keys must be uint32 [{len(ctx)}, 2] (step_key(seed, step) per problem), "
                             f"got {keys.dtype} {list(keys.shape)}")
        return tuple(np.asarray(a) for a in exported.call(weights, ctx, goal, keys))

    plan.meta = meta
    return plan
'''


def planner_function(planner: Planner, settings: PlanSettings, view_hw: tuple[int, int]):
    """``fn(weights, context_frames, goal_frame, keys) -> (actions, actions_normalized, score)`` and
    its weights (a flat list), the function the export serializes: camera frames ``uint8 [B, C, H,
    W, 3]`` / ``[B, H, W, 3]`` (``(H, W) = view_hw``) prepared and encoded as
    :meth:`Planner.encode_frames` does, then one CEM call."""
    enc, wm = planner.encoder, planner.world_model
    vae = isinstance(enc, VAETokenEncoder)  # NWM's SD-VAE latents instead of DINOv2 tokens
    encoder, stats = (enc.vae.variables, None) if vae else (enc.params, enc._stats_for((wm.cfg.grid,) * 2))
    tree = {"encoder": encoder, "stats": stats, "world_model": wm.variables, "mu": planner.mu, "sigma": planner.sigma}
    leaves, treedef = jax.tree.flatten(tree)
    cem, rollout_fn = planner.cem_config(settings), planner.rollout_fn(settings.sampler_steps)
    prepare = functools.partial(prepare_frames, size=planner.frame_size, xp=jnp)

    def fn(weights, context_frames, goal_frame, keys):
        w = jax.tree.unflatten(treedef, weights)
        b, c = context_frames.shape[:2]

        def encode(frames):
            images = nwm_format.to_encoder_range(nwm_format.to_model_range(prepare(frames)))
            if vae:
                return enc.encode_traced(w["encoder"], images)
            with jax.default_matmul_precision(enc.matmul_precision):
                return encode_images(w["encoder"], w["stats"], images, cfg=enc.cfg, mode="rae",
                                     image_size=enc.image_size)  # fmt: skip

        context = encode(context_frames.reshape(b * c, *view_hw, 3))
        context = context.reshape(b, c, *context.shape[1:])
        res = cem_plan(w["world_model"], context, encode(goal_frame), w["mu"], w["sigma"], keys,
                       rollout_fn=rollout_fn, cfg=cem)  # fmt: skip
        return action_to_metric(res.actions, planner.spacing), res.actions, res.score

    return fn, [np.asarray(x) for x in leaves]


def export_planner(planner: Planner, out: str | Path, platforms=("cpu",), settings: PlanSettings | None = None,
                   view_hw: tuple[int, int] | None = None) -> Path:
    """Write the exported planner folder (module docstring) for camera frames of ``view_hw``
    (height, width; default the planner's ``frame_size`` square); returns it."""
    unknown = set(platforms) - set(PLATFORMS)
    if unknown or not platforms:
        raise InvalidInputError(f"unknown platforms {sorted(unknown)}; choose from {PLATFORMS}")
    view_hw = tuple(view_hw or (planner.frame_size, planner.frame_size))
    if len(view_hw) != 2 or not all(isinstance(v, int) and v >= 1 for v in view_hw):
        raise InvalidInputError(f"view_hw must be (height, width) in pixels, integers >= 1, got {view_hw}")
    settings = settings or planner.default
    fn, weights = planner_function(planner, settings, view_hw)
    (b,) = jax.export.symbolic_shape("b")
    c = planner.context
    args = ([jax.ShapeDtypeStruct(x.shape, x.dtype) for x in weights],
            jax.ShapeDtypeStruct((b, c, *view_hw, 3), jnp.uint8), jax.ShapeDtypeStruct((b, *view_hw, 3), jnp.uint8),
            jax.ShapeDtypeStruct((b, 2), jnp.uint32))  # fmt: skip
    exported = jax.export.export(jax.jit(fn), platforms=list(platforms))(*args)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "planner.bin").write_bytes(exported.serialize())
    np.savez(out / "weights.npz", **{f"w{i:05d}": x for i, x in enumerate(weights)})
    h, w = view_hw
    meta = {"platforms": list(platforms), "requires": [f"jax>={jax.__version__}", "numpy", "flatbuffers"],
            "num_weights": len(weights), "settings": dataclasses.asdict(settings), "sampler": planner.sampler,
            "cem": dataclasses.asdict(planner.cem_config(settings)), "spacing_m": planner.spacing,
            "context": c, "view_hw": [h, w], "frame_size": planner.frame_size,
            "encoder_image_size": planner.image_size,
            "inputs": [f"context_frames uint8 [B, {c}, {h}, {w}, 3]", f"goal_frame uint8 [B, {h}, {w}, 3]",
                       "keys uint32 [B, 2]"],
            "outputs": [f"actions [B, {planner.cem.horizon}, 3] metres/radians",
                        f"actions_normalized [B, {planner.cem.horizon}, 3]", "score [B]"],
            "sha256": {name: hashlib.sha256((out / name).read_bytes()).hexdigest()
                       for name in ("planner.bin", "weights.npz")}}  # fmt: skip
    (out / "planner.json").write_text(json.dumps(meta, indent=1))
    (out / "load_planner.py").write_text(LOADER)
    return out
