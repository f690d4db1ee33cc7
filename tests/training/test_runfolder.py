"""Faults: non-finite data and losses, corrupted checkpoints, resume on other data, two runs
into one folder."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import pytest
import torch

from attclf.errors import UserError
from attclf.policies import BackboneConfig, PolicyConfig, build_policy
from attclf.policies.checkpoint import CheckpointError, load_net, save_checkpoint
from attclf.training import TrainConfig, fit
from attclf.training.config import TrainingError
from attclf.training.runfolder import LOCK_NAME, run_lock
from attclf.training.synthetic import SyntheticConfig, synthetic_splits

H, W = 16, 32
SYN = SyntheticConfig(episodes=5, episode_len=16, seq_len=4, window_stride=4, height=H, width=W)


@pytest.fixture(scope="module")
def data():
    return synthetic_splits(SYN, val_episodes=2)


def cfg(tmp_path, kind="v_e2e", **kw) -> TrainConfig:
    base = dict(policy=PolicyConfig(kind=kind, backbone=BackboneConfig(height=H, width=W)), seq_len=4, epochs=1,
                batch_size=4, output=str(tmp_path / kind), progress=False, synthetic=SYN, max_batches=2,
                val_max_batches=1, threads=1)
    return TrainConfig(**{**base, **kw})


def _poisoned(dataset, field, episode, step, value=float("nan")):
    bad = dataclasses.replace(dataset.config)
    copy = type(dataset).__new__(type(dataset))
    copy.__dict__.update(dataset.__dict__)
    setattr(copy, field, getattr(dataset, field).clone())
    getattr(copy, field)[episode, step] = value
    copy.config = bad
    return copy


@pytest.mark.parametrize("kind", ["v_e2e", "att_clf_image", "att_clf_state"])
@pytest.mark.parametrize("field", ["control", "state"])
def test_nan_in_valid_labels_stops_training_naming_the_data(tmp_path, data, kind, field):
    train, val = data
    poisoned = _poisoned(train, field, episode=1, step=5)
    assert bool(poisoned.valid[1, 5])
    # The batch with episode 1's window holding step 5 is among the first two of epoch 1.
    with pytest.raises(TrainingError, match=rf"non-finite {field} in the data .*episode 1, step 5") as err:
        fit(cfg(tmp_path, kind, max_batches=0), poisoned, val)
    assert isinstance(err.value, UserError) and "\n" not in str(err.value)
    assert "step " in str(err.value) and "epoch 1" in str(err.value)
    assert not list((tmp_path / kind).glob("*.pt"))


def test_nan_labels_in_invalid_frames_are_fine(tmp_path, data):
    train, val = data
    poisoned = _poisoned(train, "control", episode=1, step=5)
    poisoned.valid = train.valid.clone()
    poisoned.valid[1, 5] = False
    res = fit(cfg(tmp_path, max_batches=0), poisoned, val)
    assert all(torch.isfinite(p).all() for p in res.net.parameters())


def test_non_finite_loss_stops_before_the_backward_pass(tmp_path, data):
    train, val = data
    huge = _poisoned(train, "control", episode=0, step=2, value=3e38)  # finite data, infinite loss
    with pytest.raises(TrainingError, match=r"step \d+ \(epoch 1, batch \d+\): non-finite loss \(control = inf"):
        fit(cfg(tmp_path, max_batches=0), huge, val)
    assert not list((tmp_path / "v_e2e").glob("*.pt"))


def test_checkpoints_are_checksummed_and_finite(tmp_path):
    torch.manual_seed(0)
    net = build_policy(PolicyConfig(kind="att_clf_state"))
    path = tmp_path / "c.pt"
    save_checkpoint(path, net)
    load_net(path)
    ckpt = torch.load(path, weights_only=True)
    flipped = {k: v.clone() for k, v in ckpt["model"].items()}
    key = next(k for k, v in flipped.items() if v.is_floating_point())
    flipped[key].view(-1)[0] = torch.nextafter(flipped[key].view(-1)[0], torch.tensor(1.0))  # one bit
    torch.save({**ckpt, "model": flipped}, tmp_path / "flip.pt")
    with pytest.raises(CheckpointError, match="sha256 checksum"):
        load_net(tmp_path / "flip.pt")
    nan = {k: v.clone() for k, v in ckpt["model"].items()}
    nan[key].view(-1)[0] = float("nan")
    from attclf.policies.checkpoint import weights_sha256

    torch.save({**ckpt, "model": nan, "weights_sha256": weights_sha256(nan)}, tmp_path / "nan.pt")
    with pytest.raises(CheckpointError, match=f"non-finite weights in .*{key}"):
        load_net(tmp_path / "nan.pt")
    with torch.no_grad():
        next(net.parameters()).view(-1)[0] = float("inf")
    with pytest.raises(CheckpointError, match="refusing to write"):
        save_checkpoint(tmp_path / "inf.pt", net)
    assert not (tmp_path / "inf.pt").exists()


def test_resume_refuses_another_dataset_naming_it(tmp_path, data):
    train, val = data
    fit(cfg(tmp_path), train, val)
    other = synthetic_splits(dataclasses.replace(SYN, seed=5), val_episodes=2)
    with pytest.raises(CheckpointError, match=r"different dataset \(train\.synthetic\.seed: 0 != 5"):
        fit(cfg(tmp_path, epochs=2, resume=True), *other)
    assert len(fit(cfg(tmp_path, epochs=2, resume=True), train, val).history) == 2


def test_resume_of_a_checkpoint_from_before_a_new_field(tmp_path):
    """A checkpoint whose config lacks a field added since resumes while the field keeps its
    default, and is refused, naming it, when it does not."""
    from attclf.training.runfolder import check_resumable

    c = cfg(tmp_path, kind="att_clf_image")
    stored = dataclasses.asdict(c)
    for key in ("teacher", "teacher_weight"):
        del stored[key]
    check_resumable({"train_config": stored}, c, {})
    with pytest.raises(CheckpointError, match="teacher: None != 'best.pt'"):
        check_resumable({"train_config": stored}, dataclasses.replace(c, teacher="best.pt"), {})
    with pytest.raises(CheckpointError, match="seed: 0 != 1"):
        check_resumable({"train_config": stored}, dataclasses.replace(c, seed=1), {})


def test_resume_refuses_another_generated_dataset(tmp_path):
    from attclf.training.runfolder import dataset_identity

    class Files:
        def __init__(self, folder):
            self.files, self.split = [folder / "chunk_000.h5"], "train"

        def __len__(self):
            return 3

    for name, text in (("a", '{"n_chunks": 1, "config": {"seed": 0}}'), ("b", '{"n_chunks": 1, "config": {"seed": 1}}')):
        (tmp_path / name).mkdir()
        (tmp_path / name / "manifest.json").write_text(text)
    a, b = dataset_identity(Files(tmp_path / "a")), dataset_identity(Files(tmp_path / "b"))
    assert a["windows"] == 3 and a["split"] == "train" and a["sha256"] != b["sha256"]
    assert dataset_identity(Files(tmp_path / "a")) == a


def test_one_writer_per_run_folder(tmp_path, data):
    folder = tmp_path / "v_e2e"
    code = (f"import time; from pathlib import Path; from attclf.training.runfolder import run_lock\n"
            f"with run_lock(Path({str(folder)!r})):\n    print('held', flush=True); time.sleep(30)\n")
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(TrainingError, match=rf"in use by another attclf train \(pid {holder.pid}"):
            fit(cfg(tmp_path), *data)
    finally:
        holder.kill()
        holder.wait()
    assert not (folder / "last.pt").exists()
    fit(cfg(tmp_path), *data)  # the lock died with its process
    with run_lock(folder):
        assert (folder / LOCK_NAME).read_text().strip() == str(__import__("os").getpid())
