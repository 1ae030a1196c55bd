"""The world-model folder: ``DIR/{config.json, variables/}``, what ``load_world_model`` reads.

``config.json`` holds ``{"model": WorldModelConfig fields, ...}`` (writers may add provenance, e.g.
the converter's source and notes); ``variables/`` is an orbax checkpoint of ``{"params", "constants"}``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import numpy as np

from rae_nwm_jax.errors import InputFileNotFoundError
from rae_nwm_jax.model.world_model import WorldModelConfig, abstract_variables, config_from_dict


def is_world_model_dir(path: str | Path) -> bool:
    d = Path(path)
    return (d / "config.json").is_file() and (d / "variables").is_dir()


def save_world_model(out_dir: str | Path, cfg: WorldModelConfig, variables: dict, **meta) -> Path:
    """Write ``out_dir/{config.json, variables/}``; ``meta`` entries go into ``config.json`` beside ``model``."""
    import orbax.checkpoint as ocp

    out = Path(out_dir).absolute()
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps({"model": dataclasses.asdict(cfg), **meta}, indent=2))
    with ocp.StandardCheckpointer() as ckptr:
        ckptr.save(out / "variables", jax.tree.map(np.asarray, variables), force=True)
    return out


def load_world_model(ckpt_dir: str | Path) -> tuple[WorldModelConfig, dict]:
    """Read a folder written by :func:`save_world_model` -> ``(cfg, {"params", "constants"})`` (numpy leaves)."""
    import orbax.checkpoint as ocp

    d = Path(ckpt_dir).absolute()
    if not is_world_model_dir(d):
        raise InputFileNotFoundError(
            f"{d} is not a world-model folder (needs config.json and variables/); "
            "create one with `rae-nwm convert raenwm SRC.pth.tar OUT_DIR`"
        )
    cfg = config_from_dict(json.loads((d / "config.json").read_text()), str(d / "config.json"))
    target = jax.tree.map(lambda s: np.empty(s.shape, s.dtype), abstract_variables(cfg))
    with ocp.StandardCheckpointer() as ckptr:
        variables = ckptr.restore(d / "variables", target)
    return cfg, jax.tree.map(np.asarray, variables)
