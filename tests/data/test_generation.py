"""Guided dataset generation and reading (attclf.data): schema, splits, resume after a kill, errors."""

from __future__ import annotations

import dataclasses
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from attclf.commands.generate import main, parse_config
from attclf.data import (
    DELTA,
    EVAL_SEED_START,
    KAPPA,
    MU,
    STATE_FIELDS,
    D,
    DatasetError,
    GenerateConfig,
    S,
    SequenceDataset,
    V,
    generate,
    split_of,
    tiny_preset,
)
from attclf.data.schema import FRAME_DATASETS, chunk_name

# Flags of the small dataset every test here shares (also given to the killed subprocess).
FLAGS = ["--preset", "tiny", "--episodes", "6", "--steps", "10", "--episodes-per-chunk", "1", "--workers", "1",
         "--progress", "false"]
# Per-frame datasets that must be equal between runs (timings are not).
COMPARED = [k for k in FRAME_DATASETS if k != "status/solve_ms"] + ["episodes/id", "episodes/seed", "episodes/length",
                                                                      "episodes/scene"]


def _cfg(output: Path, **kw) -> GenerateConfig:
    return dataclasses.replace(parse_config(FLAGS + ["--output", str(output)]), **kw)


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """An uninterrupted run of the shared config."""
    out = tmp_path_factory.mktemp("data") / "ref"
    summary = generate(_cfg(out))
    assert summary.total_frames == summary.frames > 0
    return out


def _read(folder: Path) -> dict[int, dict[str, np.ndarray]]:
    """Episode id -> its rows of every compared dataset, over all chunk files."""
    out: dict[int, dict[str, np.ndarray]] = {}
    for path in sorted(folder.glob("chunk-*.h5")):
        with h5py.File(path, "r") as f:
            ids = f["episodes/id"][()]
            for j, eid in enumerate(ids):
                assert int(eid) not in out, f"episode {eid} twice"
                start, length = int(f["episodes/start"][j]), int(f["episodes/length"][j])
                rows = {k: f[k][start:start + length] for k in COMPARED if not k.startswith("episodes/")}
                rows.update({k: f[k][j] for k in COMPARED if k.startswith("episodes/")})
                out[int(eid)] = rows
    return out


def _assert_same(a: dict, b: dict) -> None:
    assert sorted(a) == sorted(b)
    for eid in a:
        for k in COMPARED:
            np.testing.assert_array_equal(a[eid][k], b[eid][k], err_msg=f"episode {eid} {k}")


def test_file_and_items_follow_schema(reference: Path) -> None:
    assert STATE_FIELDS == ("s", "d", "mu", "v", "delta", "kappa") and tuple(range(6)) == (S, D, MU, V, DELTA, KAPPA)
    with h5py.File(reference / chunk_name(0), "r") as f:
        assert f.attrs["format_version"] == 2 and f.attrs["complete"]
        assert f.attrs["identity/kind"] == "guided" and f.attrs["identity/chunk"] == 0
        assert f["image"].dtype == np.uint8 and f["image"].shape[1:] == (3, 16, 32)
        assert f["image"].compression == "gzip" and f["image"].fletcher32
        n = f.attrs["n_frames"]
        assert f["action"].shape == f["control"].shape == (n, 2)
        # The label is the expert's; the executed action carries noise (and disturbances).
        assert not np.allclose(f["action"][()], f["control"][()])
        np.testing.assert_array_equal(f["valid"][()], f["status/success"][()] & (f["status/fallback"][()] == 0))
        assert np.all(np.diff(f["step"][()]) == 1)
    ds = SequenceDataset(reference, split="all", seq_len=4, stride=2)
    # 6 episodes x 10 frames -> windows at 0, 2, 4, 6: 4 per episode (none ends early on these seeds).
    assert len(ds) == 6 * 4
    item = ds[3]
    assert item["image"].shape == (4, 3, 16, 32) and item["image"].dtype == torch.uint8
    assert item["state"].shape == (4, 6) and item["state"].dtype == torch.float32
    assert item["control"].shape == (4, 2) and item["control"].dtype == torch.float32
    assert item["valid"].dtype == torch.bool and item["episode"].shape == () and item["episode"].dtype == torch.int64
    assert item["step"].tolist() == [6, 7, 8, 9]
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=3)))
    assert batch["state"].shape == (3, 4, 6)
    # Perturbed starts: |d0| up to 1.5 m, |mu0| up to 0.3 rad, speed about 8 m/s.
    first = torch.stack([ds[i]["state"][0] for i in range(0, len(ds), 4)])
    assert first[:, D].abs().max() <= 1.5 and first[:, MU].abs().max() <= 0.3 and first[:, D].abs().max() > 0.3
    assert torch.all((first[:, V] - 8.0).abs() <= 0.5)


def test_splits_are_by_episode_and_disjoint(reference: Path) -> None:
    sets = {s: SequenceDataset(reference, split=s, seq_len=4) for s in ("train", "val", "test")}
    ids = {s: d.episode_ids() for s, d in sets.items()}
    assert not (ids["train"] & ids["val"]) and not (ids["train"] & ids["test"]) and not (ids["val"] & ids["test"])
    assert ids["train"] | ids["val"] | ids["test"] == set(range(6))
    for s, d in sets.items():  # every window of a split comes from that split's episodes
        assert {int(d[i]["episode"]) for i in range(len(d))} <= ids[s]
    # The rule is a hash of the seed alone: deterministic, close to the shares.
    seeds = range(20_000)
    names = [split_of(x, (0.8, 0.1, 0.1)) for x in seeds]
    assert names == [split_of(x, (0.8, 0.1, 0.1)) for x in seeds]
    assert abs(names.count("train") / len(names) - 0.8) < 0.01 and abs(names.count("test") / len(names) - 0.1) < 0.01


def test_windows_never_cross_episodes(reference: Path) -> None:
    ds = SequenceDataset(reference, split="all", seq_len=5, stride=1)
    for i in range(len(ds)):
        step = ds[i]["step"]
        assert torch.all(step[1:] - step[:-1] == 1)
    assert len(ds) == 6 * (10 - 5 + 1)


def test_resume_after_kill_equals_uninterrupted(reference: Path, tmp_path: Path) -> None:
    # Killed with two worker processes, resumed with one: chunks depend on neither.
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "attclf.cli", "generate", *FLAGS, "--workers", "2", "--output", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while len(list(out.glob("chunk-*.h5"))) < 2:
        assert proc.poll() is None, proc.stderr.read().decode()
        assert time.monotonic() < deadline, "generation made no progress"
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = len(list(out.glob("chunk-*.h5")))
    assert 2 <= done < 6, f"the run was not interrupted ({done} chunks done)"

    assert main(FLAGS + ["--output", str(out)]) == 0
    assert not list(out.glob("*.tmp"))
    _assert_same(_read(out), _read(reference))
    # Resuming a finished dataset does nothing; another config in the same folder is refused.
    summary = generate(_cfg(out))
    assert summary.new == [] and summary.chunks_done_before == 6
    with pytest.raises(DatasetError, match="steps"):
        generate(_cfg(out, steps=13))


def test_corrupted_truncated_and_missing_files_name_the_file(reference: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad"
    shutil.copytree(reference, bad)
    victim = bad / chunk_name(3)
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match=chunk_name(3)):
        SequenceDataset(bad, split="all")
    # A flipped byte inside the image data: fletcher32 turns it into an error naming the file.
    shutil.copy(reference / chunk_name(3), victim)
    with h5py.File(victim, "r") as f:
        offset = f["image"].id.get_chunk_info(0).byte_offset
    raw = bytearray(victim.read_bytes())
    raw[offset + 40] ^= 0xFF
    victim.write_bytes(bytes(raw))
    ds = SequenceDataset(bad, split="all", seq_len=4)
    rows = [i for i in range(len(ds)) if int(ds._windows[i, 0]) == 3]
    with pytest.raises(DatasetError, match=chunk_name(3)):
        ds[rows[0]]
    victim.unlink()
    with pytest.raises(DatasetError, match="incomplete"):
        SequenceDataset(bad)
    with pytest.raises(DatasetError, match="no such"):
        SequenceDataset(tmp_path / "nowhere")


def test_failed_labels_are_flagged_and_masked(tmp_path: Path) -> None:
    from attclf.control.nmpc import NMPCConfig, NMPCController
    from attclf.data.generation import rollout_chunk

    # One SQP iteration cannot converge from a perturbed start: failures on purpose.
    cfg = dataclasses.replace(tiny_preset(), episodes=1, steps=6, nmpc=NMPCConfig(max_iter=1))
    arrays = rollout_chunk(cfg, 0, NMPCController(cfg.nmpc))
    n = len(arrays["step"])
    valid, success, fallback = arrays["valid"], arrays["status/success"], arrays["status/fallback"]
    assert (~valid).sum() > 0
    # Frame by frame: valid exactly when the solve converged and no fallback was used, and
    # every failed solve fell back to a plan or the safe default.
    np.testing.assert_array_equal(valid, success & (fallback == 0))
    assert np.all(fallback[~success] > 0)
    from attclf.data.generation import write_chunk

    path = tmp_path / chunk_name(0)
    write_chunk(path, arrays, cfg, 0, 0.0)
    item = SequenceDataset(path, split="all", seq_len=n)[0]
    assert torch.all(torch.isnan(item["control"][~item["valid"]]))
    assert torch.all(torch.isfinite(item["control"][item["valid"]]))


def test_config_flags_and_seed_range() -> None:
    cfg = parse_config(["--preset", "tiny", "--disturbance.p-start", "0.5", "--disturbance.duration", "2", "4",
                        "--split", "0.7", "0.2", "0.1"])
    assert cfg.preset == "tiny" and cfg.disturbance.p_start == 0.5 and cfg.disturbance.duration == (2, 4)
    assert cfg.split == (0.7, 0.2, 0.1) and cfg.height == 16
    assert parse_config([]).episodes * parse_config([]).steps == 10_000
    assert parse_config(["--preset", "paper"]).episodes * parse_config(["--preset", "paper"]).steps >= 200_000
    with pytest.raises(ValueError, match=str(EVAL_SEED_START)):
        GenerateConfig(seed=EVAL_SEED_START - 10, episodes=20)
    with pytest.raises(ValueError, match="split"):
        GenerateConfig(split=(0.5, 0.2, 0.2))


def test_train_opens_generated_data(reference: Path) -> None:
    from attclf.training import TrainConfig, open_datasets

    train_set, val_set = open_datasets(TrainConfig(data=str(reference), seq_len=4))
    assert isinstance(train_set, SequenceDataset) and train_set.split == "train" and val_set.split == "val"
    assert len(train_set) > 0


def test_items_without_images_are_the_same_items_minus_the_frames(reference: Path) -> None:
    full = SequenceDataset(reference, split="all", seq_len=4)
    bare = SequenceDataset(reference, split="all", seq_len=4, images=False)
    assert len(full) == len(bare)
    a, b = full[1], bare[1]
    assert "image" not in b and set(a) - set(b) == {"image"}
    for key in b:
        assert torch.equal(a[key].nan_to_num(), b[key].nan_to_num())


def test_obstacle_option_stores_slots_and_changes_only_its_own_identity(tmp_path: Path) -> None:
    from attclf.data.folder import dataset_identity, stored_config
    from attclf.data.schema import OBSTACLE_SLOTS

    plain = _cfg(tmp_path / "plain", episodes=2, steps=40)
    # Off, the field is not stored: the identity is that of the config's other fields alone.
    assert "obstacles" not in stored_config(plain) and plain.env_config().obstacles is None
    cfg = dataclasses.replace(plain, output=str(tmp_path / "obst"), obstacles=True)
    assert stored_config(cfg) == {**stored_config(plain), "output": cfg.output, "obstacles": True}
    assert dataset_identity(cfg)["config_hash"] != dataset_identity(plain)["config_hash"]
    assert cfg.expert.max_obstacles == OBSTACLE_SLOTS and plain.expert == plain.nmpc
    assert parse_config(FLAGS + ["--obstacles", "true"]).obstacles and not parse_config(FLAGS).obstacles
    generate(cfg)
    with h5py.File(tmp_path / "obst" / chunk_name(0), "r") as f:
        n = int(f.attrs["n_frames"])
        obst, present, state = f["obstacles"][()], f["obstacle_present"][()], f["state"][()]
    assert obst.shape == (n, OBSTACLE_SLOTS, 4) and present.shape == (n, OBSTACLE_SLOTS) and present[0].all()
    # Relative to the car: s_o - s shrinks as the car drives on, d_o = (d_o - d) + d stays put.
    np.testing.assert_allclose(obst[:, 0, 0] + state[:, S], obst[0, 0, 0] + state[0, S], atol=1e-3)
    np.testing.assert_allclose(obst[:, 0, 1] + state[:, D], obst[0, 0, 1] + state[0, D], atol=1e-4)
    assert np.all(obst[:, :, 2:] > 0) and np.all(obst[:, 0, 0] < obst[:, 1, 0])  # sizes; nearest first
    item = SequenceDataset(tmp_path / "obst", split="all", seq_len=4)[0]
    assert item["obstacles"].shape == (4, OBSTACLE_SLOTS, 4) and item["obstacle_present"].dtype == torch.bool
    assert "obstacles" not in SequenceDataset(_reference_like(tmp_path), split="all", seq_len=4)[0]


def _reference_like(tmp_path: Path) -> Path:
    out = tmp_path / "lane"
    generate(_cfg(out, episodes=1, steps=6))
    return out
