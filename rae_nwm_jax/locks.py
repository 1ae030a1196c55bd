"""One job per output folder at a time: an advisory lock on ``<folder>/.rae-nwm.lock``.

Two ``rae-nwm train --workdir W`` at once would write every metric step twice and delete each
other's checkpoints; two ``cache-tokens`` or ``prepare`` runs into one folder would race on the
same files. Each such job holds :func:`folder_lock` for as long as it writes: a second one is
refused at once with the holder's process id, host, command and start time.

The lock is ``fcntl.flock`` on a file that is never deleted (deleting it would let two processes
hold locks on two different files). The kernel releases it when the holder exits, however it
exits (``kill -9`` included), so a stale lock file never blocks a later run. On network file
systems ``flock`` is as reliable as the mount makes it (NFSv4 emulates it with byte-range locks).
In a multi-process (``jax.distributed``) run only process 0 takes the lock: the processes of one
run share its workdir.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import socket
import sys
from pathlib import Path

from rae_nwm_jax.errors import InputError

LOCK_NAME = ".rae-nwm.lock"


class FolderLockedError(InputError):
    """Another process holds the folder's lock."""


def _holder(path: Path) -> str:
    try:
        info = json.loads(path.read_text())
        return (f"pid {info['pid']} on {info['host']}, started {info['started']} "
                f"({info['command']})")  # fmt: skip
    except (OSError, ValueError, KeyError, TypeError):
        return "a process that has not yet written its details"


@contextlib.contextmanager
def folder_lock(folder, what: str, *, enabled: bool = True):
    """Hold the lock of ``folder`` (created if missing) while the block runs.

    ``what`` names the job in the refusal ("training", "token caching", ...). ``enabled=False``
    (e.g. processes other than 0 of a multi-process run) makes it a no-op. Raises
    :class:`FolderLockedError` (an ``InputError``: the CLI exits with code 2) when another process
    holds it.
    """
    if not enabled:
        yield
        return
    import fcntl

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise FolderLockedError(
                f"{folder} is in use: another {what} holds {path}: {_holder(path)}. Wait for it to finish (or "
                f"stop it), or use another folder") from None  # fmt: skip
        info = {"pid": os.getpid(), "host": socket.gethostname(), "command": " ".join(sys.argv) or sys.executable,
                "started": datetime.datetime.now().astimezone().isoformat(timespec="seconds"), "job": what}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the lock
