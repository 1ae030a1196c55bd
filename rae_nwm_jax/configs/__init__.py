"""Experiment configs: short Python files beside this one with a ``get_config()`` returning a dict.

The presets live in this package (so they install with the wheel); the top-level ``configs/``
folder of a checkout is a link to it. A user's own config is any ``.py`` file, passed by path.

The world model's fields sit under ``"model"`` (``WorldModelConfig(**config["model"])``); other parts
of the project add their own keys (``"train"``, ``"data"``, ...).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

from rae_nwm_jax.errors import InputFileNotFoundError, InvalidInputError

CONFIG_DIR = Path(__file__).resolve().parent


def available_configs() -> list[str]:
    """Names of the built-in presets."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.py") if not p.stem.startswith("_"))


def load_config(name_or_path: str) -> dict:
    """``get_config()`` of the preset ``name_or_path``, or of the file at ``name_or_path`` if it ends
    in ``.py``."""
    path = Path(name_or_path)
    if path.suffix != ".py":
        path = CONFIG_DIR / f"{name_or_path}.py"
    if not path.is_file():
        raise InputFileNotFoundError(
            f"config {name_or_path!r}: no file {path}; pass a path to a .py file or one of {available_configs()}"
        )
    spec = importlib.util.spec_from_file_location(f"rae_nwm_configs.{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise InvalidInputError(f"config file {path} defines no get_config()")
    return module.get_config()
