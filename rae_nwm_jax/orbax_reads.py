"""Reading orbax checkpoints without burying the one error that matters.

When an orbax read fails (a truncated array file, a step left partial by a crash or a bad copy),
the read's other coroutines are still in flight: each later fails on its own and Python reports it
as an unraisable exception ("Exception ignored in: <coroutine object
_read_array_index_and_device_put ...>", with a 60-line TensorStore spec), or as "RuntimeError:
Event loop is closed" once orbax has closed its loop, and asyncio logs "Task exception was never
retrieved" for each. A state of a few hundred arrays gives 10,000-40,000 lines after the one
warning that says which step was unreadable and what was done about it.

Every orbax read in the package goes through :func:`orbax_read`: after a failed read, those late
reports of orbax's and TensorStore's own coroutines are dropped (counted in
:data:`DROPPED`); any other unraisable exception still reaches the previous hook.
"""

from __future__ import annotations

import contextlib
import logging
import sys
import types

# Late reports dropped since the process started (for tests and the curious).
DROPPED = {"unraisable": 0, "asyncio": 0}
_PACKAGES = ("/orbax/", "/tensorstore/")
_failed = False


def _from_orbax(obj) -> bool:
    code = getattr(obj, "cr_code", None) or getattr(obj, "gi_code", None)
    return isinstance(code, types.CodeType) and any(p in code.co_filename.replace("\\", "/") for p in _PACKAGES)


class _QuietFailedReads:
    """``sys.unraisablehook`` that drops the late reports of a failed orbax read (module docstring)
    and passes anything else to ``previous``."""

    def __init__(self, previous):
        self.previous = previous

    def __call__(self, u):
        closed = isinstance(u.exc_value, RuntimeError) and str(u.exc_value) == "Event loop is closed"
        if closed or (_failed and _from_orbax(getattr(u, "object", None))):
            DROPPED["unraisable"] += 1
            return
        self.previous(u)


class _DropOrphanedReads(logging.Filter):
    """asyncio's "exception was never retrieved" for each other read of a failed step."""

    def filter(self, record: logging.LogRecord) -> bool:
        if _failed and "exception was never retrieved" in record.getMessage():
            DROPPED["asyncio"] += 1
            return False
        return True


def install() -> None:
    """Install the hook and the asyncio log filter once per process (idempotent)."""
    if not isinstance(sys.unraisablehook, _QuietFailedReads):
        sys.unraisablehook = _QuietFailedReads(sys.unraisablehook)
    asyncio_log = logging.getLogger("asyncio")
    if not any(isinstance(f, _DropOrphanedReads) for f in asyncio_log.filters):
        asyncio_log.addFilter(_DropOrphanedReads())


def failed() -> None:
    """Record that an orbax read failed: its late reports are dropped from now on."""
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
