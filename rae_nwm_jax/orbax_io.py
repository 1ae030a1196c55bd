"""Orbax reads and writes that fail with one clear message instead of thousands of lines.

When an orbax read fails (a truncated array file, a step left partial by a crash or a bad copy)
or a write fails (a full disk), the operation's other coroutines and threads are still in flight:
each fails on its own and reports it: Python's unraisable-exception hook ("Exception ignored in:
<coroutine object _read_array_index_and_device_put ...>" or "... write_fragment ...", each with a
60-line TensorStore spec; "RuntimeError: Event loop is closed" once orbax has closed its loop),
asyncio ("Task exception was never retrieved") and absl ("_SignalingThread.run() raised an
exception" with a traceback, once per writer thread). One unreadable step of a few hundred arrays
gave 10,000-50,000 lines after the one warning that said which step was skipped; a full disk gave
~2,600 lines.

Every orbax read and save in the package goes through this module: after a failure
(:func:`failed`), those late reports of orbax's and TensorStore's own coroutines, tasks and threads
are dropped (counted in :data:`DROPPED`); anything else still reaches its usual handler. A full
disk is recognised (:func:`is_disk_full`) and raised as :class:`DiskFullError`, an ``InputError``
that names the folder (the CLI prints one line and exits with code 2).
"""

from __future__ import annotations

import contextlib
import errno
import logging
import sys
import types

from rae_nwm_jax.errors import InputError

DROPPED = {"unraisable": 0, "asyncio": 0, "absl": 0}
_PACKAGES = ("/orbax/", "/tensorstore/")
_DISK_FULL = ("No space left on device", "RESOURCE_EXHAUSTED", "Disk quota exceeded")
_failed = False


class DiskFullError(InputError, OSError):
    """A write failed because the disk (or the user's quota) is full."""


def is_disk_full(e: BaseException) -> bool:
    """Whether ``e`` (or an exception it was raised from) is a full disk or quota: ``OSError``
    ENOSPC / EDQUOT, or TensorStore's RESOURCE_EXHAUSTED write errors as orbax re-raises them."""
    while e is not None:
        if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        if any(s in str(e) for s in _DISK_FULL):
            return True
        e = e.__cause__ or e.__context__
    return False


def _from_orbax(obj) -> bool:
    code = getattr(obj, "cr_code", None) or getattr(obj, "gi_code", None)
    return isinstance(code, types.CodeType) and any(p in code.co_filename.replace("\\", "/") for p in _PACKAGES)


class _QuietFailedOps:
    """``sys.unraisablehook`` that drops the late reports of a failed orbax operation (module
    docstring) and passes anything else to ``previous``."""

    def __init__(self, previous):
        self.previous = previous

    def __call__(self, u):
        closed = isinstance(u.exc_value, RuntimeError) and str(u.exc_value) == "Event loop is closed"
        if closed or (_failed and (_from_orbax(getattr(u, "object", None)) or isinstance(u.exc_value, ImportError))):
            # ImportError: "sys.meta_path is None, Python is likely shutting down", raised in the
            # coroutines of a failed save that are collected at exit.
            DROPPED["unraisable"] += 1
            return
        self.previous(u)


class _DropLateReports(logging.Filter):
    """asyncio's "exception was never retrieved" for each other task of a failed operation, and
    orbax's absl errors of its writer threads on a full disk (reported once, as DiskFullError)."""

    def __init__(self, counter: str):
        super().__init__()
        self.counter = counter

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        late = _failed and "exception was never retrieved" in message
        error = record.exc_info[1] if record.exc_info else None
        full = "/orbax/" in record.pathname.replace("\\", "/") and (
            any(s in message for s in _DISK_FULL) or (error is not None and is_disk_full(error)))
        if late or full:
            DROPPED[self.counter] += 1
            return False
        return True


def install() -> None:
    """Install the hook and the log filters once per process (idempotent)."""
    if not isinstance(sys.unraisablehook, _QuietFailedOps):
        sys.unraisablehook = _QuietFailedOps(sys.unraisablehook)
    for name in ("asyncio", "absl"):
        log = logging.getLogger(name)
        if not any(isinstance(f, _DropLateReports) for f in log.filters):
            log.addFilter(_DropLateReports(name))


def failed() -> None:
    """Record that an orbax operation failed: its late reports are dropped from now on."""
    global _failed
    install()
    _failed = True


@contextlib.contextmanager
def orbax_read():
    """Wrap one orbax read: on an exception the late reports of that read are dropped (the
    exception itself propagates unchanged)."""
    install()
    try:
        yield
    except BaseException:
        failed()
        raise


@contextlib.contextmanager
def orbax_write(where: str, what: str, kept=None):
    """Wrap one orbax save (or the wait for an async one): a full disk becomes
    :class:`DiskFullError` naming ``where`` and ``what`` was being written, and ``kept()`` (a
    callable, asked only then): what is still intact. Other failures propagate unchanged (their
    late reports dropped)."""
    install()
    try:
        yield
    except BaseException as e:
        failed()
        if isinstance(e, Exception) and is_disk_full(e) and not isinstance(e, DiskFullError):
            note = kept() if kept is not None else ""
            raise DiskFullError(f"the disk holding {where} is full: writing {what} failed"
                                + (f"; {note}" if note else "") + ". Free space (or choose another folder) and run "
                                "the same command again") from None  # fmt: skip
        raise
