"""Command-line flags declared on the job dataclasses themselves (``rae_nwm_jax.runners``).

Each job field carries its one default and its help text; ``rae-nwm`` turns the fields into argparse
flags (:func:`add_arguments`) and the parsed flags back into the job (:func:`from_args`), so no
default is written twice. Types come from the default: ``bool`` -> a switch, ``int`` -> a count
(>= 1, unless ``any_int``), ``float``, ``str``, a tuple -> one or more values; ``type=`` names it
where the default is None. A field holding a config dataclass (e.g. ``CEMConfig``) lists the flags
of the sub-fields it exposes in ``flags={"num_samples": ("--samples", "help"), ...}``.

A renamed flag keeps its old spelling for one release (``aliases=("--steps",)``): it still works and
prints a one-line deprecation notice naming the new flag. A renamed field of a job or config
dataclass does the same through :func:`renamed_fields` (the old keyword, attribute and saved-JSON key).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import sys
import warnings
from pathlib import Path
from typing import Any, Callable

_REQUIRED = dataclasses.MISSING


def option(default: Any = _REQUIRED, help: str = "", *, flag: str | None = None, choices=None, type=None,
           positional: bool = False, any_int: bool = False, path: str | None = None, flags: dict | None = None,
           nargs: str | None = None, min_free: int | None = None, aliases: tuple[str, ...] = (), **sub_options: dict):
    """A job field with its command-line spelling. ``path``: ``"dir"`` or ``"file"`` for outputs that
    are checked before any work (``rae_nwm_jax.outputs``: writable, and ``min_free`` bytes free on
    their disk, default ``outputs.MIN_FREE``). ``aliases``: old spellings of the flag, accepted with a
    deprecation notice on stderr (``--steps`` for ``--sampler-steps``).
    ``sub_options``: for a config field, per sub-field extras, e.g.
    ``trajectory={"choices": (...), "aliases": ("--traj-sampler",)}``."""
    meta = {"help": help, "flag": flag, "choices": choices, "type": type, "positional": positional,
            "any_int": any_int, "path": path, "flags": flags, "nargs": nargs, "min_free": min_free,
            "aliases": tuple(aliases), **sub_options}  # fmt: skip
    if default is _REQUIRED:
        return dataclasses.field(metadata=meta)
    if dataclasses.is_dataclass(default) or isinstance(default, (list, dict)):
        return dataclasses.field(default_factory=lambda d=default: d, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def count(text: str) -> int:
    """argparse type for sizes and counts: an integer >= 1."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def positive(text: str) -> float:
    """argparse type for a real quantity that must be finite and > 0 (a time-grid shift, a spacing,
    a rate); ``nan`` and ``inf`` are refused."""
    value = float(text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def finite(text: str) -> float:
    """argparse type for a real quantity of any sign that must be finite (``nan`` / ``inf`` refused)."""
    value = float(text)
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
    return value


def out_dir(text: str) -> str:
    """argparse type for an output folder: refused up front if a file is in the way."""
    if Path(text).exists() and not Path(text).is_dir():
        raise argparse.ArgumentTypeError(f"{text} exists and is not a folder")
    return text


def out_file(text: str) -> str:
    """argparse type for an output file: refused up front if it is a folder or its folder is missing."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a folder; name the output file")
    if not path.absolute().parent.is_dir():
        raise argparse.ArgumentTypeError(f"the folder {path.absolute().parent} does not exist")
    return text


def _default_of(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return _REQUIRED


def _converter(value, meta) -> Callable | None:
    if meta.get("path") == "dir":
        return out_dir
    if meta.get("path") == "file":
        return out_file
    if meta.get("type") is not None:
        return meta["type"]
    if isinstance(value, bool):
        return None
    if isinstance(value, int):
        return int if meta.get("any_int") else count
    if isinstance(value, float):
        return finite
    return str


class _OldSpelling(argparse.Action):
    """An old spelling of a flag (``option(aliases=...)``): one line on stderr names the flag that
    replaces it, then it does exactly what that flag does (same type, choices and count of values)."""

    def __init__(self, option_strings, dest, new: argparse.Action):
        super().__init__(option_strings, dest, nargs=new.nargs, const=new.const, type=new.type, choices=new.choices,
                         default=argparse.SUPPRESS, help=argparse.SUPPRESS, metavar=new.metavar)
        self.new = new

    def __call__(self, parser, namespace, values, option_string=None):
        flag = self.new.option_strings[0]
        print(f"{parser.prog}: DeprecationWarning: {option_string} is renamed {flag}; the old spelling goes in the "
              "next release", file=sys.stderr)
        self.new(parser, namespace, values, flag)


def _help(meta: dict, default) -> str | None:
    """The flag's help, with its default where the text does not already say it (argparse fills in
    ``%(default)s``), and its deprecated old spellings."""
    text = meta.get("help") or ""
    if default not in (_REQUIRED, None, (), []) and not isinstance(default, bool) and "default" not in text:
        text += " (default: %(default)s)"
    if meta.get("aliases"):
        text += f" [old spelling, deprecated: {', '.join(meta['aliases'])}]"
    return text.strip() or None


def _add(parser, dest: str, flag: str, default, meta: dict) -> None:
    kw: dict = {"help": _help(meta, default), "dest": dest}
    if meta.get("choices"):
        kw["choices"] = meta["choices"]
    sample = default[0] if isinstance(default, tuple) and default else default
    conv = None if isinstance(default, bool) else _converter(sample, meta)
    if conv is not None:
        kw["type"] = conv
    if isinstance(default, bool):
        kw["action"] = "store_false" if default else "store_true"
    elif meta.get("nargs") == "append":  # a repeatable flag: --set a=1 --set b=2
        kw.update(action="append", default=[], metavar=meta.get("metavar") or "KEY=VALUE")
    elif meta.get("positional"):
        kw.pop("dest")
        if isinstance(default, tuple) or meta.get("nargs"):
            kw["nargs"] = meta.get("nargs") or "+"
        parser.add_argument(dest, **kw)
        return
    else:
        if isinstance(default, tuple) or meta.get("nargs"):
            kw["nargs"] = meta.get("nargs") or "+"
        if "choices" not in kw:
            kw["metavar"] = dest.rsplit(".", 1)[-1].upper()  # NUM_SAMPLES, not CEM.NUM_SAMPLES
        if default is _REQUIRED:
            kw["required"] = True
        else:
            kw["default"] = default
    new = parser.add_argument(flag, **kw)
    if meta.get("aliases"):
        parser.add_argument(*meta["aliases"], action=_OldSpelling, dest=dest, new=new)


def add_arguments(parser: argparse.ArgumentParser, job_cls) -> None:
    """Add one flag per field of ``job_cls`` (and per listed sub-field of its config fields)."""
    for f in dataclasses.fields(job_cls):
        meta, default = dict(f.metadata), _default_of(f)
        if meta.get("flags"):
            for sub, (flag, help_) in meta["flags"].items():
                _add(parser, f"{f.name}.{sub}", flag, getattr(default, sub), {"help": help_, **meta.get(sub, {})})
            continue
        _add(parser, f.name, meta.get("flag") or "--" + f.name.replace("_", "-"), default, meta)


def from_args(job_cls, ns: argparse.Namespace):
    """The job ``job_cls`` holding the parsed flags."""
    values = vars(ns)
    kwargs = {}
    for f in dataclasses.fields(job_cls):
        if f.metadata.get("flags"):
            sub = {s: values[f"{f.name}.{s}"] for s in f.metadata["flags"]}
            kwargs[f.name] = dataclasses.replace(_default_of(f), **sub)
        else:
            value = values[f.name]
            kwargs[f.name] = tuple(value) if isinstance(value, list) else value
    return job_cls(**kwargs)


def renamed_fields(**old_to_new: str):
    """Class decorator for a dataclass some of whose fields were renamed (``old="new"``): for one
    release the old name still works as a keyword (``Job(old=1)``), as an attribute (``job.old``) and
    as a key of a saved job or config (:func:`job_from_dict`), each with a ``DeprecationWarning``
    naming the new field. Passing both names is a ``TypeError``."""

    def wrap(cls):
        fields = {f.name for f in dataclasses.fields(cls)}
        wrong = sorted(f"{o}={n}" for o, n in old_to_new.items() if n not in fields or o in fields)
        if wrong:
            raise TypeError(f"renamed_fields({', '.join(wrong)}): each new name must be a field of {cls.__name__} "
                            "and no old one")
        init = cls.__init__

        @functools.wraps(init)
        def __init__(self, *args, **kwargs):
            init(self, *args, **_current_names(cls, kwargs))

        cls.__init__ = __init__
        cls.__renamed_fields__ = dict(old_to_new)
        for old, new in old_to_new.items():
            setattr(cls, old, property(functools.partial(_old_attribute, old=old, new=new),
                                       doc=f"Deprecated: ``{new}``."))
        return cls

    return wrap


def _deprecated_name(cls, old: str, new: str, stacklevel: int) -> None:
    warnings.warn(f"{cls.__name__}.{old} is renamed {new}; the old name goes in the next release",
                  DeprecationWarning, stacklevel=stacklevel + 1)


def _old_attribute(self, old: str, new: str):
    _deprecated_name(type(self), old, new, 2)
    return getattr(self, new)


def _current_names(cls, values: dict) -> dict:
    """``values`` (keyword arguments or a saved dict) with ``cls``'s renamed fields under their new names."""
    renamed = getattr(cls, "__renamed_fields__", {})
    if not renamed.keys() & values.keys():
        return values
    values = dict(values)
    for old, new in renamed.items():
        if old in values:
            if new in values:
                raise TypeError(f"{cls.__name__}: {old} is renamed {new}; pass only {new}")
            _deprecated_name(cls, old, new, 3)  # the caller of __init__ / job_from_dict
            values[new] = values.pop(old)
    return values


def _from_plain(default, value):
    """``value`` (JSON: dicts, lists) shaped like ``default`` (dataclasses, tuples)."""
    if dataclasses.is_dataclass(default) and isinstance(value, dict):
        value = _current_names(type(default), value)
        names = {f.name for f in dataclasses.fields(default)}
        unknown = set(value) - names
        if unknown:
            from rae_nwm_jax.errors import UnknownKeyError

            raise UnknownKeyError(f"{type(default).__name__} has no fields {sorted(unknown)}")
        return dataclasses.replace(default, **{k: _from_plain(getattr(default, k), v) for k, v in value.items()})
    return tuple(value) if isinstance(value, list) else value


def job_from_dict(job_cls, data: dict):
    """The job that ``dataclasses.asdict(job)`` (e.g. read back from JSON) describes; keys of renamed
    fields (:func:`renamed_fields`) are read under their new names."""
    data = _current_names(job_cls, data)
    fields = {f.name: f for f in dataclasses.fields(job_cls)}
    unknown = set(data) - set(fields)
    if unknown:
        from rae_nwm_jax.errors import UnknownKeyError

        raise UnknownKeyError(f"{job_cls.__name__} has no fields {sorted(unknown)}")
    kwargs = {}
    for name, value in data.items():
        default = _default_of(fields[name])
        kwargs[name] = _from_plain(default, value) if default is not _REQUIRED else value
    return job_cls(**kwargs)
