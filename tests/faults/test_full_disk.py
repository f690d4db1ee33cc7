"""A full disk: every artefact is written atomically, so ``export``, ``drive``, ``train`` and
``generate`` on a nearly full file system (a 3 MB tmpfs with a few KB left) end with one line
``no space left on <path>``, exit code 2, and leave no partial or temporary file behind.
Skipped where a tmpfs cannot be mounted (not root, no mount namespace)."""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from attclf import atomic, cli
from attclf.policies import BackboneConfig, HeadConfig, PolicyConfig, build_policy
from attclf.policies.checkpoint import save_checkpoint

FREE = 16 << 10  # bytes left free on the file system [B]


@pytest.fixture()
def full_disk(tmp_path) -> Iterator[Path]:
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    if shutil.which("mount") is None or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mnt)],
                                                       capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        avail = shutil.disk_usage(mnt).free
        (mnt / "filler").write_bytes(b"\0" * (avail - FREE))
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def _no_space(rc: int, err: str, command: str) -> None:
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc == 2 and len(lines) == 1, err
    assert lines[0].startswith(f"attclf {command}: error: no space left on "), lines[0]


def _leftovers(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if atomic.TMP_MARK in p.name or p.name.endswith(".tmp")]


def test_export_on_a_full_disk(full_disk, tmp_path, capsys):
    ckpt = tmp_path / "policy.pt"
    torch.manual_seed(0)
    save_checkpoint(ckpt, build_policy(PolicyConfig(kind="att_clf_state", backbone=BackboneConfig(
        height=16, width=32, channels=(4, 4, 4, 4, 4), lstm_hidden=8, pool=(1, 2)), heads=HeadConfig(hidden=(16,)))))
    out = full_disk / "export"
    rc = cli.main(["export", str(ckpt), "--output", str(out), "--frames", "4", "--episode-steps", "4"])
    _no_space(rc, capsys.readouterr().err, "export")
    assert not (out / "policy.pt2").exists() and not (out / "policy.onnx").exists() and not _leftovers(full_disk)


def test_drive_on_a_full_disk(full_disk, capsys):
    gif = full_disk / "drive.gif"
    rc = cli.main(["drive", "--controller", "clf", "--steps", "20", "--output", str(gif)])
    _no_space(rc, capsys.readouterr().err, "drive")
    assert not gif.exists() and not _leftovers(full_disk)


def test_train_on_a_full_disk(full_disk, capsys):
    out = full_disk / "train"
    rc = cli.main(["train", "--data", "synthetic", "--output", str(out), "--epochs", "1", "--max-batches", "1",
                   "--progress", "false", "--policy.kind", "att_clf_state"])
    _no_space(rc, capsys.readouterr().err, "train")
    assert not (out / "last.pt").exists() and not _leftovers(full_disk)


def test_generate_on_a_full_disk(full_disk, capsys):
    out = full_disk / "data"
    rc = cli.main(["generate", "--preset", "tiny", "--episodes", "1", "--steps", "40", "--height", "64", "--width",
                   "160", "--output", str(out), "--progress", "false"])
    _no_space(rc, capsys.readouterr().err, "generate")
    assert not list(out.glob("chunk-*.h5")) and not _leftovers(full_disk)


def test_a_rerun_after_freeing_space_works(full_disk, capsys):
    out = full_disk / "data"
    args = ["generate", "--preset", "tiny", "--episodes", "1", "--steps", "40", "--height", "64", "--width", "160",
            "--output", str(out), "--progress", "false"]
    assert cli.main(args) == 2
    (full_disk / "filler").unlink()
    assert cli.main(args) == 0 and len(list(out.glob("chunk-*.h5"))) == 1
    capsys.readouterr()
