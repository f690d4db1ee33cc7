"""Atomic artefact writes: a reader sees the previous file or the whole new one, never a part.

Every artefact attclf writes (checkpoints, exports, videos, figures, dataset chunks, results,
manifests) goes through :func:`atomic_path`: the writer fills a temporary file in the target's
own folder (same file system, so the final ``os.replace`` is atomic), which is flushed,
fsynced and renamed over the target; the folder is fsynced so the rename survives a crash.
Whatever goes wrong inside, the temporary file is removed. A full disk is
:class:`NoSpaceError` (a :class:`~attclf.errors.UserError`: one line
``no space left on <path>``, exit code 2), also when the writing library hides the ``errno``
(``torch.save`` raises a bare ``RuntimeError``): the free space of the folder decides.

Temporary names are ``.<name>.<pid>.attclf-tmp<suffix>`` (the suffix kept, so writers that
choose the format by extension, imageio and matplotlib, choose the target's), one per
process, so two writers never share one; :func:`stale_temps` lists leftovers of a killed run.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from attclf.errors import UserError

__all__ = ["TMP_MARK", "NoSpaceError", "atomic_path", "is_no_space", "stale_temps", "write_bytes", "write_json",
           "write_text"]

TMP_MARK = ".attclf-tmp"
#: Free bytes below which a failed write is taken for a full disk [bytes].
_NEARLY_FULL = 64 << 10
_NO_SPACE = {errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)}


class NoSpaceError(UserError):
    """The file system holding an output is full; nothing partial was left behind."""


def temp_path(path: Path) -> Path:
    """This process's temporary name for ``path`` (same folder, same suffix)."""
    return path.with_name(f".{path.name}.{os.getpid()}{TMP_MARK}{path.suffix}")


def stale_temps(folder: str | os.PathLike) -> list[Path]:
    """Temporary files left in ``folder`` by interrupted or killed writers."""
    return sorted(Path(folder).glob(f".*{TMP_MARK}*"))


def _free_bytes(folder: Path) -> int | None:
    try:
        st = os.statvfs(folder)
    except OSError:
        return None
    return st.f_bavail * st.f_frsize


def is_no_space(exc: BaseException, folder: Path | None = None) -> bool:
    """Whether ``exc`` (or an exception it was raised from) is a full disk: ``ENOSPC`` /
    ``EDQUOT``, the C libraries' message for it, or any failure while ``folder`` has almost no
    free space left."""
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, NoSpaceError):
            return True
        if isinstance(e, OSError) and e.errno in _NO_SPACE:
            return True
        if "No space left on device" in str(e) or "errno = 28" in str(e):
            return True
        e = e.__cause__ or e.__context__
    if folder is not None:
        free = _free_bytes(folder)
        return free is not None and free < _NEARLY_FULL
    return False


def _fsync_dir(folder: Path) -> None:
    with contextlib.suppress(OSError):  # some file systems cannot open or fsync a folder
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary path to write ``path``'s new content to; committed when the block ends.

    On success: fsync the file, rename it to ``path``, fsync the folder. On any exception:
    remove the temporary file and re-raise, a full disk as :class:`NoSpaceError`.
    """
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    tmp = temp_path(path)
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        full = not isinstance(exc, (KeyboardInterrupt, SystemExit)) and is_no_space(exc, folder)
        with contextlib.suppress(OSError):
            tmp.unlink()
        if full:
            raise NoSpaceError(f"no space left on {path}") from exc
        raise
    _fsync_dir(folder)


def write_with(path: str | os.PathLike, write: Callable[[Path], Any]) -> Path:
    """``write(tmp)`` into a temporary file, then commit it to ``path`` (see :func:`atomic_path`)."""
    with atomic_path(path) as tmp:
        write(tmp)
    return Path(path)


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically."""
    return write_with(path, lambda tmp: tmp.write_bytes(data))


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return write_with(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def write_json(path: str | os.PathLike, obj: Any, *, indent: int | None = 2, sort_keys: bool = False,
               allow_nan: bool = True) -> Path:
    """Write ``obj`` as JSON (and a final newline) to ``path`` atomically."""
    return write_text(path, json.dumps(obj, indent=indent, sort_keys=sort_keys, allow_nan=allow_nan) + "\n")
