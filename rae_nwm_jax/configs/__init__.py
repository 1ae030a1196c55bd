"""Experiment configs: short Python files beside this one with a ``get_config()`` returning a dict,
and the command line's ``--set`` overrides (cast to the type they replace) and range checks.

The presets live in this package (so they install with the wheel); the top-level ``configs/``
folder of a checkout is a link to it. A user's own config is any ``.py`` file, passed by path.

The world model's fields sit under ``"model"`` (``WorldModelConfig(**config["model"])``); other parts
of the project add their own keys (``"train"``, ``"data"``, ...).
"""

from __future__ import annotations

import ast
import copy
import math
import importlib.util
from collections.abc import Iterable
from pathlib import Path

from rae_nwm_jax.errors import ConfigError, InputFileNotFoundError, InvalidInputError, UnknownKeyError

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


def apply_overrides(config: dict, overrides: Iterable[str]) -> dict:
    """``["train.lr=2e-4", "mesh.fsdp=2"]`` -> a copy of ``config`` with those leaves replaced.

    Values are Python literals (numbers, strings, tuples, None, True); anything else is kept as a
    string. Only existing keys can be set, so a typo fails loudly instead of being ignored, and each
    value is cast to the type of the value it replaces (:func:`cast_override`).
    """
    config = copy.deepcopy(config)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like section.key=value")
        dotted, raw = item.split("=", 1)
        *parents, leaf = dotted.strip().split(".")
        node = config
        for i, p in enumerate(parents):
            if not isinstance(node.get(p), dict):
                raise UnknownKeyError(f"override {item!r}: {'.'.join(parents[:i + 1])!r} is not a config section; "
                               f"sections here: {sorted(k for k, v in node.items() if isinstance(v, dict))}")
            node = node[p]
        if leaf not in node:
            raise UnknownKeyError(f"override {item!r}: no key {leaf!r} under {'.'.join(parents) or 'the top level'}; "
                           f"keys there: {sorted(node)}")
        node[leaf] = cast_override(dotted.strip(), raw, node[leaf])
    return config


# Keys whose default is None (or a dict that is a value, not a section) and what they take when set.
# model.in_dim, model.grid and data.image_size None: from the token cache (train.loop).
_NONE_DEFAULTS = {
    "train.time_shift": float, "train.decay_steps": int, "train.epochs": int, "train.wandb": dict,
    "model.in_dim": int, "model.grid": int, "data.image_size": int,
    "data.root": str, "data.split_root": str, "data.token_cache": str, "data.spacings": dict,
    "demo.eval_windows": int, "demo.plan_problems": int,
}
_DICT_VALUED = {"data.spacings", "train.wandb"}


def cast_override(key: str, raw: str, current):
    """``raw`` (the text after ``=``) as a value of ``current``'s type, or ``ConfigError`` naming ``key``.

    bool keys take True/False/true/false/1/0; int keys integers; float keys any number; tuple and
    list keys a literal sequence, a bare word becoming a one-element one (``data.datasets=recon``);
    str keys the text itself. Keys the presets may leave at None (:data:`_NONE_DEFAULTS`) take None
    or their own type (a number for ``train.time_shift``, a path for ``data.token_cache``, a dict for
    ``data.spacings``); other None keys take any literal (else the text).
    """
    try:
        value = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        value = raw
    want = type(current)

    def bad(what):
        return ConfigError(f"--set {key}={raw}: {key} takes {what} (it is {current!r}), got {raw!r}")

    if key in _NONE_DEFAULTS and value is None:  # None is what these keys mean by "not set"
        return None
    if isinstance(current, dict) and key not in _DICT_VALUED:
        raise bad("a section, not a value")
    if current is None or key in _DICT_VALUED:
        kind = _NONE_DEFAULTS.get(key)
        if kind is None:
            return value
        if kind is str:
            return raw if not isinstance(value, str) else value
        if kind is dict:
            if not isinstance(value, dict):
                raise bad("a dict literal, e.g. {'mybot': 0.31}, or None")
            return value
        # an int or float key that is None by default (e.g. train.decay_steps: None = train.num_steps)
        return cast_override(key, raw, kind(0))
    if isinstance(current, bool):
        if isinstance(value, bool) or value in (0, 1):
            return bool(value)
        if isinstance(value, str) and value.lower() in ("true", "false"):
            return value.lower() == "true"
        raise bad("True or False")
    if isinstance(current, int):
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise bad("an integer")
    if isinstance(current, float):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise bad("a number")
    if isinstance(current, (tuple, list)):
        if isinstance(value, str):
            value = (value,)
        if not isinstance(value, (tuple, list)):
            raise bad("a sequence, e.g. (a, b)")
        return want(value)
    if isinstance(current, str):
        return raw if not isinstance(value, str) else value
    return value


# Range checks made before anything is built or compiled: (section, key, predicate, what it must be).
_RANGES = [
    ("train", "num_steps", lambda v: v >= 0, ">= 0"),
    ("train", "epochs", lambda v: v is None or v >= 1, ">= 1 or None (None: train.num_steps)"),
    ("train", "global_batch", lambda v: v >= 1, ">= 1"),
    ("train", "grad_accum", lambda v: v >= 1, ">= 1 (micro-batches per step)"),
    ("train", "on_nonfinite", lambda v: v in ("skip", "stop"),
     "'skip' (go on without the update, as the authors) or 'stop'"),
    ("train", "log_every", lambda v: v >= 1, ">= 1"),
    ("train", "checkpoint_every", lambda v: v >= 1, ">= 1"),
    ("train", "keep_checkpoints", lambda v: v >= 1, ">= 1"),
    ("train", "eval_every", lambda v: v >= 0, ">= 0 (0 = no evaluation)"),
    ("train", "eval_batches", lambda v: v >= 1, ">= 1"),
    ("train", "lr", lambda v: _finite(v) and v > 0, "a finite number > 0"),
    ("train", "end_lr", lambda v: v is None or (_finite(v) and v >= 0), "a finite number >= 0 or None"),
    ("train", "warmup_steps", lambda v: v >= 0, ">= 0"),
    ("train", "decay_steps", lambda v: v is None or v >= 1, ">= 1 or None (None: train.num_steps)"),
    ("train", "b1", lambda v: _finite(v) and 0 <= v < 1, "in [0, 1) (Adam's first-moment decay)"),
    ("train", "b2", lambda v: _finite(v) and 0 <= v < 1, "in [0, 1) (Adam's second-moment decay)"),
    ("train", "eps", lambda v: _finite(v) and v > 0, "a finite number > 0"),
    ("train", "weight_decay", lambda v: _finite(v) and v >= 0, "a finite number >= 0"),
    ("train", "ema_decay", lambda v: _finite(v) and 0 <= v <= 1, "in [0, 1]"),
    ("train", "grad_clip", lambda v: v is None or (_finite(v) and v > 0), "a finite number > 0 or None"),
    ("train", "time_shift", lambda v: v is None or (_finite(v) and v > 0), "a finite number > 0 or None"),
    ("data", "goals_per_obs", lambda v: v >= 1, ">= 1"),
    ("data", "spacings", lambda v: v is None or (isinstance(v, dict) and all(
        isinstance(k, str) and _finite(x) and x > 0 for k, x in v.items())),
     "None or {dataset: metres}, each a finite number > 0"),
]


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def check_train_config(config: dict) -> None:
    """``ConfigError`` naming the first out-of-range value of :data:`_RANGES` present in ``config``."""
    for section, key, ok, what in _RANGES:
        if key in config.get(section, {}):
            value = config[section][key]
            try:
                fine = ok(value)
            except TypeError:
                fine = False
            if not fine:
                raise ConfigError(f"{section}.{key}={value!r}: must be {what}")
