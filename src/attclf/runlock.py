"""One writer per run folder: an exclusive, non-blocking ``flock`` on ``<folder>/.lock``.

The lock lives as long as the open file, so a killed process never leaves a stale lock behind
(the kernel releases it); the empty ``.lock`` file itself is harmless and stays.
"""

from __future__ import annotations

import contextlib
import fcntl
from collections.abc import Iterator
from pathlib import Path

from attclf.errors import UserError

LOCK_NAME = ".lock"


class RunFolderBusyError(UserError):
    """Another process holds the run folder's lock."""


@contextlib.contextmanager
def run_lock(folder: str | Path, command: str) -> Iterator[Path]:
    """Hold ``folder``'s lock for the block (the folder is created if needed).

    Args:
        folder: the run folder.
        command: what holds it, for the error message (e.g. ``"attclf reproduce"``).

    Raises:
        RunFolderBusyError: another process holds the lock.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    handle = open(folder / LOCK_NAME, "w")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError as exc:
        handle.close()
        raise RunFolderBusyError(f"{folder}: another `{command}` is using this folder; wait for it to finish "
                                 "or choose another --output") from exc
    try:
        yield folder
    finally:
        fcntl.flock(handle, fcntl.LOCK_UN)
        handle.close()
