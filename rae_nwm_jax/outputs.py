"""Output folders and files checked before any work: writable, and with room on their disk.

A job that plans, trains or encodes for minutes must not find out at the end that its output
folder is on a read-only mount, belongs to someone else or sits on a full disk. Every runner
checks its outputs first (``runners.runner`` calls :func:`check_job_outputs` on the job's fields
declared with ``option(path="dir" | "file")``): a probe file is written and removed in an existing
folder, a missing one must be creatable in its nearest existing parent (nothing is created before
the job starts), and the disk must have at least ``min_free`` bytes free (:data:`MIN_FREE`, or a job's own
estimate, e.g. a training run's checkpoint size). What fails is an ``OutputError`` naming the path
and what to do; the CLI exits with code 2 before anything was computed.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
from pathlib import Path

from rae_nwm_jax.errors import InputError

MIN_FREE = 64 << 20  # bytes: a report, a plot, a small array; jobs that write more state their own


class OutputError(InputError, OSError):
    """An output path that cannot be written (not a folder, not writable, no room)."""


def _mib(n: int) -> str:
    return f"{n / (1 << 20):.0f} MiB" if n >= 1 << 20 else f"{n / 1024:.0f} KiB"


def check_free(path, need: int, what: str) -> None:
    """``OutputError`` unless the disk holding ``path`` (an existing folder) has ``need`` bytes free."""
    free = shutil.disk_usage(path).free
    if free < need:
        raise OutputError(f"{what} {path}: its disk has {_mib(free)} free and this job needs at least {_mib(need)}; "
                          "free space or choose another folder")  # fmt: skip


def _writable(folder: Path, what: str, shown: Path) -> None:
    """``OutputError`` unless files can be made in the existing ``folder``: a probe file written and
    removed (which also sees what permission bits do not: a read-only mount, a full quota)."""
    probe = folder / f".rae-nwm-write-check-{os.getpid()}"
    try:
        with open(probe, "wb") as f:
            f.write(b"ok")
        probe.unlink()
    except OSError as e:
        raise OutputError(f"{what} {shown} is not writable ({e.strerror or e}); choose another folder or fix its "
                          "permissions") from None  # fmt: skip


def _creatable(ancestor: Path, what: str, shown: Path) -> None:
    """``OutputError`` unless folders can be made in the existing ``ancestor``, checked without
    writing anything there: not a read-only mount, and writable and searchable for this user."""
    if os.statvfs(ancestor).f_flag & os.ST_RDONLY or not os.access(ancestor, os.W_OK | os.X_OK):
        reason = "read-only file system" if os.statvfs(ancestor).f_flag & os.ST_RDONLY else "permission denied"
        raise OutputError(f"{what} {shown} cannot be created: {ancestor} is not writable ({reason}); choose another "
                          "folder")  # fmt: skip


def _existing_ancestor(path: Path) -> Path:
    for p in (path.absolute(), *path.absolute().parents):
        if p.exists():
            if not p.is_dir():
                raise OutputError(f"{path}: {p} is a file, so no folder can be made under it")
            return p
    raise OutputError(f"{path}: no part of it exists")


def check_output_dir(path, what: str = "output folder", min_free: int = MIN_FREE) -> Path:
    """Check that ``path`` is (or can be made) a folder a file can be written in, on a disk with
    ``min_free`` bytes free. Nothing is created: a missing folder is checked through its nearest
    existing parent (the job makes it when it writes). Returns the path."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{what} {path} exists and is not a folder; name a folder")
    if path.is_dir():
        _writable(path, what, path)
        check_free(path, min_free, what)
    else:
        ancestor = _existing_ancestor(path)
        _creatable(ancestor, what, path)
        check_free(ancestor, min_free, what)
    return path


def check_output_file(path, what: str = "output file", min_free: int = MIN_FREE) -> Path:
    """Check that ``path`` names a file (not a folder) in an existing, writable folder whose disk
    has ``min_free`` bytes free. Returns the path."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{what} {path} is a folder; name the output file")
    parent = path.absolute().parent
    if not parent.is_dir():
        raise OutputError(f"{what} {path}: the folder {parent} does not exist")
    _writable(parent, what, path)
    check_free(parent, min_free, what)
    return path


def check_job_outputs(job) -> None:
    """Check every output field of a job dataclass (``option(path="dir" | "file")``, not None)."""
    for f in dataclasses.fields(job):
        kind, value = f.metadata.get("path"), getattr(job, f.name)
        if kind is None or value is None:
            continue
        what = f"--{f.name.replace('_', '-')}" if not f.metadata.get("positional") else f.name.upper()
        need = MIN_FREE if f.metadata.get("min_free") is None else f.metadata["min_free"]
        if kind == "dir":
            check_output_dir(value, what, need)
        elif kind == "file":
            check_output_file(value, what, need)
