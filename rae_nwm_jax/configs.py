"""Experiment configs: short Python files in ``configs/`` with a ``get_config()`` returning a dict.

The world model's fields sit under ``"model"`` (``WorldModelConfig(**config["model"])``); other parts
of the project add their own keys (``"train"``, ``"data"``, ...).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"


def available_configs() -> list[str]:
    """Names of the configs in ``configs/``."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.py") if not p.stem.startswith("_"))


def load_config(name_or_path: str) -> dict:
    """``get_config()`` of ``configs/<name>.py``, or of the file at ``name_or_path`` if it is a path."""
    path = Path(name_or_path)
    if path.suffix != ".py":
        path = CONFIG_DIR / f"{name_or_path}.py"
    if not path.is_file():
        raise FileNotFoundError(
            f"config {name_or_path!r}: no file {path}; pass a path to a .py file or one of {available_configs()}"
        )
    spec = importlib.util.spec_from_file_location(f"rae_nwm_configs.{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise AttributeError(f"config file {path} defines no get_config()")
    return module.get_config()
