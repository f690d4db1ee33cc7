"""Reused data carries the identity of the run that wrote it: a dataset chunk of another run
is refused by the resumed ``generate`` and by ``train``, naming the file and the field, before
any new work starts; ``generate(workers=1)`` leaves the calling process as it found it."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import h5py
import pytest
import torch

from attclf.commands.generate import main as generate_main
from attclf.data import DatasetError, SequenceDataset, generate, tiny_preset
from attclf.data import generation as gen
from attclf.data.schema import chunk_name

GEN = ["--preset", "tiny", "--episodes", "2", "--steps", "4", "--episodes-per-chunk", "1", "--progress", "false",
       "--workers", "1"]


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory) -> tuple[Path, Path]:
    """The same tiny dataset with seeds 0 and 500."""
    root = tmp_path_factory.mktemp("identity")
    for seed in (0, 500):
        assert generate_main(GEN + ["--seed", str(seed), "--output", str(root / f"s{seed}")]) == 0
    return root / "s0", root / "s500"


def _mixed(two_runs, tmp_path: Path) -> Path:
    """The seed-0 folder with its chunk 1 swapped for the seed-500 run's chunk 1."""
    mine, foreign = two_runs
    out = tmp_path / "mixed"
    shutil.copytree(mine, out)
    shutil.copy(foreign / chunk_name(1), out / chunk_name(1))
    return out


def test_generate_resume_refuses_a_chunk_of_another_seed(two_runs, tmp_path, capsys, monkeypatch):
    out = _mixed(two_runs, tmp_path)
    ran = []
    monkeypatch.setattr(gen, "_run", lambda *a: ran.append(a) or [])
    assert generate_main(GEN + ["--output", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(out / chunk_name(1)) in err[0] and "identity/seed is 500" in err[0], err
    assert not ran  # refused before any new work


def test_train_refuses_a_chunk_of_another_seed(two_runs, tmp_path):
    out = _mixed(two_runs, tmp_path)
    with pytest.raises(DatasetError, match=rf"{chunk_name(1)}: identity/seed is 500, this dataset's is 0"):
        SequenceDataset(out, split="all", seq_len=2)
    SequenceDataset(two_runs[0], split="all", seq_len=2)  # the clean folder reads


def test_a_chunk_under_another_index_or_without_identity_is_refused(two_runs, tmp_path):
    out = tmp_path / "renamed"
    shutil.copytree(two_runs[0], out)
    (out / chunk_name(1)).unlink()
    shutil.copy(two_runs[0] / chunk_name(0), out / chunk_name(1))
    with pytest.raises(DatasetError, match=r"identity/chunk is 0, this dataset's is 1"):
        SequenceDataset(out, split="all", seq_len=2)
    with h5py.File(out / chunk_name(1), "a") as f:
        del f.attrs["identity/chunk"]
    with pytest.raises(DatasetError, match=r"chunk-000001.h5: no identity/chunk attribute"):
        generate(dataclasses.replace(tiny_preset(), episodes=2, steps=4, output=str(out), progress=False))


def test_a_chunk_whose_episode_seeds_disagree_with_its_identity_is_malformed(two_runs, tmp_path):
    path = tmp_path / chunk_name(0)
    shutil.copy(two_runs[0] / chunk_name(0), path)
    with h5py.File(path, "a") as f:
        f["episodes/seed"][0] = 7
    with pytest.raises(DatasetError, match=r"episodes/seed of episodes \[0\] is not identity/seed"):
        SequenceDataset(path, split="all", seq_len=2)


def test_generate_in_process_restores_threads_and_worker_state(tmp_path):
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        generate(dataclasses.replace(tiny_preset(), episodes=1, steps=3, output=str(tmp_path / "d"), progress=False))
        assert torch.get_num_threads() == 2
        assert gen._WORKER == {}
    finally:
        torch.set_num_threads(threads)
