"""Output paths checked before a subcommand starts its work, so an unwritable output fails in
the first second with one line instead of after the work is done."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from attclf.errors import UserError


class OutputError(UserError):
    """An output path that cannot be written."""


def _probe(folder: Path, flag: str) -> None:
    """Create and remove a file in ``folder`` (``os.access`` says yes to root on read-only mounts)."""
    try:
        fd, name = tempfile.mkstemp(prefix=".attclf-probe-", dir=folder)
    except OSError as exc:
        raise OutputError(f"{flag} {str(folder)!r}: cannot write there ({exc.strerror or exc})") from exc
    os.close(fd)
    os.unlink(name)


def writable_dir(path: str | Path, flag: str = "--output") -> Path:
    """Create folder ``path`` (and its parents) if needed and check that files can be written in it."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{flag} {str(path)!r} is a file, not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{flag} {str(path)!r}: cannot create the folder ({exc.strerror or exc})") from exc
    _probe(path, flag)
    return path


def writable_file(path: str | Path, flag: str = "--output") -> Path:
    """Check that file ``path`` can be written: not a folder, its folder creatable and writable."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{flag} {str(path)!r} is a folder; give a file path")
    writable_dir(path.parent if str(path.parent) else Path("."), flag)
    if path.exists() and not os.access(path, os.W_OK):
        raise OutputError(f"{flag} {str(path)!r}: the file exists and is read-only")
    return path
