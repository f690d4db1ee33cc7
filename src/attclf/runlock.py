"""One writer per run folder: an exclusive, non-blocking ``flock`` on a lock file in it.

The lock lives as long as the open file, so a killed process never leaves a stale lock behind
(the kernel releases it); the lock file itself stays and holds the pid of its last holder, which
the error names.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Iterator
from pathlib import Path

from attclf.errors import UserError

LOCK_NAME = ".lock"


class RunFolderBusyError(UserError):
    """Another process holds the run folder's lock."""


@contextlib.contextmanager
def run_lock(folder: str | Path, command: str, lock_name: str = LOCK_NAME,
             error: type[UserError] = RunFolderBusyError) -> Iterator[Path]:
    """Hold ``folder/lock_name`` for the block (the folder is created if needed).

    Args:
        folder: the run folder.
        command: what holds it, for the error message (e.g. ``"attclf reproduce"``).
        lock_name: the lock file's name.
        error: the :class:`~attclf.errors.UserError` subclass to raise.

    Raises:
        error: another process holds the lock (the message names its pid).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / lock_name
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            raise error(f"{folder} is in use by another {command} (pid {holder}, lock {path}); "
                        "wait for it to finish or pick another --output") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield folder
    finally:
        os.close(fd)  # releases the lock
