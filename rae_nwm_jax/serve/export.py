"""``rae-nwm export planner``: the encoder + CEM planner as one ``jax.export`` program.

The folder holds ``planner.bin`` (the serialized ``jax.export.Exported``, for the chosen platforms,
with a symbolic batch size), ``weights.npz`` (its weight arguments, in order), ``planner.json``
(the settings, input and output layout) and ``load_planner.py``, a loader that needs only ``jax``
and ``numpy``::

    from load_planner import load_planner        # the file in the folder
    plan = load_planner("planner_dir")
    actions, actions_normalized, score = plan(context_images, goal_image, keys)

``context_images`` ``uint8 [B, C, H, W, 3]`` (oldest first), ``goal_image`` ``uint8 [B, H, W, 3]``,
``keys`` ``uint32 [B, 2]`` (raw keys: ``serve.planner.step_key(seed, step)`` reproduces a server
decision); outputs as :class:`serve.planner.Plan`. Images of another size than ``H x W`` must be
resized by the caller; the program resizes ``H x W`` to the encoder's input as the live encoder does.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from rae_nwm_jax.data.actions import action_to_metric
from rae_nwm_jax.encoders.encoder import encode_images
from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.planning.cem import cem_plan
from rae_nwm_jax.serve.planner import PlanSettings, Planner

PLATFORMS = ("cpu", "cuda", "tpu", "rocm")

LOADER = '''"""Load the planner that `rae-nwm export planner` wrote into this folder; needs only jax and numpy.

    plan = load_planner(folder)
    actions, actions_normalized, score = plan(context_images, goal_image, keys)

context_images uint8 [B, C, H, W, 3], goal_image uint8 [B, H, W, 3], keys uint32 [B, 2]; see planner.json.
"""
import json
import pathlib

import jax
import numpy as np


def load_planner(folder):
    folder = pathlib.Path(folder)
    meta = json.loads((folder / "planner.json").read_text())
    exported = jax.export.deserialize(bytearray((folder / "planner.bin").read_bytes()))
    with np.load(folder / "weights.npz") as z:
        weights = [z[f"w{i:05d}"] for i in range(meta["num_weights"])]

    def plan(context_images, goal_image, keys):
        out = exported.call(weights, np.asarray(context_images, np.uint8), np.asarray(goal_image, np.uint8),
                            np.asarray(keys, np.uint32))
        return tuple(np.asarray(a) for a in out)

    plan.meta = meta
    return plan
'''


def planner_function(planner: Planner, settings: PlanSettings, view_hw: tuple[int, int]):
    """``fn(weights, context_images, goal_image, keys) -> (actions, actions_normalized, score)`` and
    its weights (a flat list), the function the export serializes."""
    enc, wm = planner.encoder, planner.world_model
    stats = enc._stats_for((planner.world_model.cfg.grid,) * 2)
    tree = {"encoder": enc.params, "stats": stats, "world_model": wm.variables, "mu": planner.mu,
            "sigma": planner.sigma}
    leaves, treedef = jax.tree.flatten(tree)
    cem, rollout_fn = planner.cem_config(settings), planner.rollout_fn(settings.sampler_steps)

    def fn(weights, context_images, goal_image, keys):
        w = jax.tree.unflatten(treedef, weights)
        b, c = context_images.shape[:2]

        def encode(images):
            with jax.default_matmul_precision(enc.matmul_precision):
                return encode_images(w["encoder"], w["stats"], images.astype(jnp.float32) / 255.0, cfg=enc.cfg,
                                     mode="rae", image_size=enc.image_size)  # fmt: skip

        context = encode(context_images.reshape(b * c, *view_hw, 3))
        context = context.reshape(b, c, *context.shape[1:])
        goal = encode(goal_image)
        res = cem_plan(w["world_model"], context, goal, w["mu"], w["sigma"], keys, rollout_fn=rollout_fn, cfg=cem)
        return action_to_metric(res.actions, planner.spacing), res.actions, res.score

    return fn, [np.asarray(x) for x in leaves]


def export_planner(planner: Planner, out: str | Path, platforms=("cpu",), settings: PlanSettings | None = None,
                   view_hw: tuple[int, int] | None = None) -> Path:
    """Write the exported planner folder (module docstring); returns it."""
    unknown = set(platforms) - set(PLATFORMS)
    if unknown or not platforms:
        raise InvalidInputError(f"unknown platforms {sorted(unknown)}; choose from {PLATFORMS}")
    settings = settings or planner.default
    view_hw = tuple(view_hw or (planner.image_size, planner.image_size))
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
    meta = {"platforms": list(platforms), "num_weights": len(weights), "settings": dataclasses.asdict(settings),
            "sampler": planner.sampler,
            "cem": dataclasses.asdict(planner.cem_config(settings)), "spacing_m": planner.spacing,
            "context": c, "view_hw": list(view_hw), "encoder_image_size": planner.image_size,
            "inputs": ["context_images uint8 [B, C, H, W, 3]", "goal_image uint8 [B, H, W, 3]", "keys uint32 [B, 2]"],
            "outputs": ["actions [B, H, 3] metres/radians", "actions_normalized [B, H, 3]", "score [B]"]}  # fmt: skip
    (out / "planner.json").write_text(json.dumps(meta, indent=1))
    (out / "load_planner.py").write_text(LOADER)
    return out
