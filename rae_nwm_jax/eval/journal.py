"""A job's finished pieces on disk as they are produced, so that a failure late in a run loses
nothing already computed, and a rerun with the same settings picks up where it stopped.

``<out>/<name>.partial.jsonl``: the first line holds the job's settings, every later line one
finished unit ``{"unit": key, "value": ...}`` (JSON, written and flushed as soon as it is done).
A rerun whose settings are equal reuses those units (each unit's randomness comes from its own
key, e.g. ``fold_in(key, batch)``, so a resumed run gives the same numbers as an uninterrupted one);
other settings start the journal over. The finished report replaces the journal
(:meth:`Journal.finish`).

Values survive the round trip exactly: float32 and float64 (JSON keeps a float64's digits), numpy
arrays (with their dtype) and dicts with integer keys (e.g. frames ahead).
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


def _plain(x):
    if isinstance(x, dict):
        if all(isinstance(k, str) for k in x):
            return {k: _plain(v) for k, v in x.items()}
        return {"__items__": [[_plain(k), _plain(v)] for k, v in x.items()]}  # int keys stay ints
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return {"__array__": x.tolist(), "dtype": str(x.dtype)}
    if isinstance(x, np.generic):
        return x.item()
    return x


def _restore(x):
    if isinstance(x, dict):
        if "__array__" in x:
            return np.asarray(x["__array__"], dtype=x["dtype"])
        if "__items__" in x:
            return {_restore(k): _restore(v) for k, v in x["__items__"]}
        return {k: _restore(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_restore(v) for v in x]
    return x


def variables_digest(tree) -> str:
    """sha256 of a pytree's leaf paths, shapes, dtypes and bytes: which weights a journal was made with."""
    import hashlib

    import jax

    h = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{jax.tree_util.keystr(path)}:{a.shape}:{a.dtype}".encode())
        h.update(a.reshape(-1).view(np.uint8))
    return h.hexdigest()


class Journal:
    """The finished units of one job in ``out_dir`` (module docstring). ``settings``: JSON-able;
    equal settings on a rerun resume, others start over. ``Journal(None, ...)`` keeps nothing."""

    def __init__(self, out_dir, name: str, settings: dict):
        self.path = None if out_dir is None else Path(out_dir) / f"{name}.partial.jsonl"
        self.settings = json.loads(json.dumps(_plain(settings), sort_keys=True, default=str))
        self.units: dict[str, object] = {}
        self._file = None
        if self.path is not None and self.path.is_file():
            self._load()
        self.resumed = len(self.units)  # units reused from an earlier run

    def _load(self) -> None:
        lines = self.path.read_text().splitlines()
        try:
            head = json.loads(lines[0]) if lines else None
        except ValueError:
            head = None
        if not isinstance(head, dict) or head.get("settings") != self.settings:
            log.info("%s was written with other settings: starting over", self.path)
            return
        for line in lines[1:]:
            try:
                rec = json.loads(line)
                self.units[rec["unit"]] = _restore(rec["value"])
            except (ValueError, KeyError, TypeError):
                break  # a line cut short by the failure that stopped the run: redo from there

    def get(self, unit: str):
        """The value of a finished ``unit``, or None."""
        return self.units.get(unit)

    def put(self, unit: str, value) -> None:
        """Record a finished ``unit`` (written and flushed at once)."""
        if self.path is None:
            self.units[unit] = value
            return
        if self._file is None:  # rewritten whole once: a line cut short by an earlier failure goes
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "w")
            self._file.write(json.dumps({"settings": self.settings}) + "\n")
            for done, v in self.units.items():
                self._file.write(json.dumps({"unit": done, "value": _plain(v)}) + "\n")
        self.units[unit] = value
        self._file.write(json.dumps({"unit": unit, "value": _plain(value)}) + "\n")
        self._file.flush()

    def finish(self) -> None:
        """The job's report is written: the journal goes."""
        if self._file is not None:
            self._file.close()
            self._file = None
        if self.path is not None and self.path.is_file():
            os.remove(self.path)
