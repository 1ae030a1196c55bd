"""The world-model folder (``rae_nwm_jax.folders``, kind ``world_model``): :func:`save_world_model` writes it,
:func:`read_world_model_folder` reads it (``rae_nwm_jax.load_world_model`` reads it among other sources).

``config.json`` holds ``{"model": the model config's fields (NWM's with ``family: "nwm"``), ...}`` (writers may add provenance, e.g.
the converter's source and notes); ``variables/`` is an orbax checkpoint of ``{"params", "constants"}``.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np

from rae_nwm_jax.folders import Provenance, check_folder, folder_kind, read_config, restore_arrays, save_folder
from rae_nwm_jax.hub import resolve
from rae_nwm_jax.model.family import AnyConfig, abstract_variables, config_from_dict, model_dict


def is_world_model_dir(path: str | Path) -> bool:
    return Path(path).is_dir() and folder_kind(path) == "world_model"


def token_normalization(path) -> bool | None:
    """``config.json``'s ``tokens.normalized``: whether the model was trained on RAE-normalized tokens."""
    value = read_config(path).get("tokens", {}).get("normalized")
    return None if value is None else bool(value)


def token_encoder(path) -> dict | None:
    """``config.json``'s ``tokens.encoder``: the identity of the encoder the training tokens came from."""
    value = read_config(path).get("tokens", {}).get("encoder")
    return value if isinstance(value, dict) else None


def save_world_model(out_dir: str | Path, cfg: AnyConfig, variables: dict,
                     provenance: Provenance | None = None, **meta) -> Path:
    """Write ``out_dir``; ``meta`` entries go into ``config.json`` beside ``model`` (e.g.
    ``tokens={"normalized": True}``, which ``eval``/``plan``/``navigate`` check their tokens against);
    a conversion's ``provenance`` also writes the model card."""
    return save_folder(out_dir, "world_model", json.dumps({"model": model_dict(cfg), **meta}, indent=2),
                       variables, provenance)


def read_world_model_folder(ckpt_dir: str | Path) -> tuple[AnyConfig, dict]:
    """Read a folder written by :func:`save_world_model` (a path, repo id or ``hf://`` path) ->
    ``(cfg, {"params", "constants"})`` (numpy leaves)."""
    d = check_folder(resolve(ckpt_dir, "world model"), "world_model")
    cfg = config_from_dict(read_config(d), str(d / "config.json"))
    target = jax.tree.map(lambda s: np.empty(s.shape, s.dtype), abstract_variables(cfg))
    return cfg, jax.tree.map(np.asarray, restore_arrays(d, "world_model", target))
