"""attclf.atomic: a target is replaced whole or not at all; a full disk is NoSpaceError."""

from __future__ import annotations

import errno

import pytest

from attclf import atomic
from attclf.errors import UserError


def test_commit_replaces_the_target_and_leaves_no_temp(tmp_path):
    path = tmp_path / "x.json"
    path.write_text("old")
    atomic.write_json(path, {"a": 1})
    assert path.read_text() == '{\n  "a": 1\n}\n' and not atomic.stale_temps(tmp_path)


def test_a_failed_write_keeps_the_old_file(tmp_path):
    path = tmp_path / "x.txt"
    path.write_text("old")
    with pytest.raises(RuntimeError, match="half way"), atomic.atomic_path(path) as tmp:
        tmp.write_text("half")
        raise RuntimeError("half way")
    assert path.read_text() == "old" and not atomic.stale_temps(tmp_path)


def test_enospc_is_one_line_naming_the_target(tmp_path):
    path = tmp_path / "x.bin"
    with pytest.raises(atomic.NoSpaceError, match=rf"^no space left on {path}$") as info, \
            atomic.atomic_path(path) as tmp:
        tmp.write_bytes(b"12")
        raise OSError(errno.ENOSPC, "No space left on device")
    assert isinstance(info.value, UserError) and not path.exists() and not atomic.stale_temps(tmp_path)


def test_a_library_that_hides_the_errno_is_recognised_by_its_message():
    try:
        raise OSError(errno.ENOSPC, "x")
    except OSError as inner:
        wrapped = RuntimeError("file write failed")
        wrapped.__cause__ = inner
    assert atomic.is_no_space(wrapped)
    assert atomic.is_no_space(RuntimeError("errno = 28, error message = 'No space left on device'"))
    assert not atomic.is_no_space(RuntimeError("file write failed"))


def test_the_temp_name_keeps_the_suffix(tmp_path):
    tmp = atomic.temp_path(tmp_path / "drive.gif")
    assert tmp.suffix == ".gif" and tmp.name.startswith(".drive.gif.") and atomic.TMP_MARK in tmp.name
