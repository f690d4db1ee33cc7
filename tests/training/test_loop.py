"""Training: learning happens, masking, exact resume, determinism, checkpoint errors, CLI."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch

from attclf.commands.train import main, parse_config
from attclf.policies import BackboneConfig, PolicyConfig, build_policy, policy_inputs
from attclf.policies.checkpoint import (
    CheckpointError,
    load_checkpoint,
    load_controller,
    load_net,
    save_checkpoint,
)
from attclf.training import TrainConfig, fit, plot_training_curves
from attclf.training.config import TrainingError
from attclf.training.losses import imitation_loss
from attclf.training.synthetic import SyntheticConfig, SyntheticLaneDataset, synthetic_splits

H, W = 16, 32


SYN = SyntheticConfig(episodes=6, episode_len=24, seq_len=4, window_stride=4, height=H, width=W)


@pytest.fixture(scope="module")
def data():
    return synthetic_splits(SYN, val_episodes=2)


def cfg(tmp_path, kind="att_clf_image", **kw) -> TrainConfig:
    base = dict(policy=PolicyConfig(kind=kind, backbone=BackboneConfig(height=H, width=W)), seq_len=4,
                epochs=2, batch_size=4, output=str(tmp_path / kind), progress=False, synthetic=SYN, max_batches=2,
                val_max_batches=1, threads=1)
    return TrainConfig(**{**base, **kw})


def test_dataset_follows_the_schema():
    ds = SyntheticLaneDataset(dataclasses.replace(SYN, invalid_fraction=0.3))
    item = ds[1]
    assert item["image"].shape == (4, 3, H, W) and item["image"].dtype == torch.uint8
    assert item["state"].shape == (4, 6) and item["state"].dtype == torch.float32
    assert item["control"].shape == (4, 2) and item["valid"].shape == (4,) and item["valid"].dtype == torch.bool
    assert item["episode"].shape == () and item["step"].tolist() == [4, 5, 6, 7]
    assert (ds.control[ds.valid].abs() <= torch.tensor([7.0, 1.0])).all()


def test_state_policy_learns_the_expert(tmp_path, data):
    """att-CLF (state) on the synthetic expert: validation control loss drops below the
    untrained network's. Untrained, the policy is the classical CLF-QP (the centre of the
    attention band), already a lane keeper, so the margin is 10% rather than a factor."""
    train, val = data
    c = cfg(tmp_path, "att_clf_state", epochs=4, batch_size=2, max_batches=0, val_max_batches=0, lr=3e-3)
    res = fit(c, train, val)
    first, last = res.history[0]["val_control"], res.history[-1]["val_control"]
    torch.manual_seed(c.seed)
    untrained = build_policy(c.policy)
    from attclf.training import evaluate_loss

    u0 = evaluate_loss(untrained, val, c)["control"]
    assert last < 0.9 * u0 and last < first, (u0, first, last)


def test_image_policy_loss_goes_down(tmp_path, data):
    """A few Adam steps on one batch of the att-CLF (image): every loss term decreases."""
    train, _ = data
    torch.manual_seed(0)
    net = build_policy(cfg(tmp_path).policy)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    b = torch.utils.data.default_collate([train[i] for i in range(4)])
    losses = []
    for _ in range(12):
        terms = imitation_loss(net(policy_inputs(net.kind, b["state"], b["image"])), b)
        opt.zero_grad()
        terms["loss"].backward()
        opt.step()
        losses.append({k: float(v.detach()) for k, v in terms.items()})
    for k in ("loss", "control", "nll", "aux"):
        assert losses[-1][k] < losses[0][k], (k, losses[0][k], losses[-1][k])


def test_invalid_frames_are_masked(data):
    train, _ = data
    b = torch.utils.data.default_collate([train[i] for i in range(2)])
    b["valid"][0, 1:3] = False
    torch.manual_seed(0)
    net = build_policy(PolicyConfig(kind="att_clf_image", backbone=BackboneConfig(height=H, width=W)))
    out = net(policy_inputs(net.kind, b["state"], b["image"]))
    ref = imitation_loss(out, b)
    b2 = {k: v.clone() for k, v in b.items()}
    b2["control"][0, 1:3] = float("nan")
    b2["state"][0, 1:3, 1:] = 1e6
    other = imitation_loss(out, b2)
    for k in ref:
        assert torch.isfinite(other[k]) and torch.equal(ref[k], other[k]), k
    other["loss"].backward()
    assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)


def test_resume_is_exact_and_same_seed_same_result(tmp_path, data):
    train, val = data
    full = fit(cfg(tmp_path / "a"), train, val)
    first = fit(cfg(tmp_path / "b", epochs=1), train, val)
    assert first.history[0] == {**full.history[0], "train_s": first.history[0]["train_s"],
                                "samples_per_s": first.history[0]["samples_per_s"]}
    resumed = fit(cfg(tmp_path / "b", resume=True), train, val)
    assert len(resumed.history) == 2
    strip = lambda h: {k: v for k, v in h.items() if k not in ("train_s", "samples_per_s")}  # noqa: E731
    assert [strip(h) for h in resumed.history] == [strip(h) for h in full.history]
    sa, sb = full.net.state_dict(), resumed.net.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    ckpt = load_checkpoint(tmp_path / "b" / "att_clf_image" / "last.pt")
    assert ckpt["epoch"] == 2 and ckpt["kind"] == "att_clf_image" and ckpt["code_version"]["attclf"]
    assert ckpt["train_config"]["lr"] == 1e-3 and ckpt["config"] == resumed.net.config
    assert (tmp_path / "b" / "att_clf_image" / "best.pt").exists()
    lines = (tmp_path / "b" / "att_clf_image" / "metrics.jsonl").read_text().splitlines()
    assert sum(json.loads(line)["kind"] == "epoch" for line in lines) == 2
    with pytest.raises(TrainingError, match="resume"):
        fit(cfg(tmp_path / "b"), train, val)
    with pytest.raises(CheckpointError, match="lr"):
        fit(cfg(tmp_path / "b", resume=True, epochs=3, lr=5e-4), train, val)


def test_incompatible_checkpoints_error_clearly(tmp_path):
    net = build_policy(PolicyConfig(kind="att_clf_state"))
    path = tmp_path / "p.pt"
    save_checkpoint(path, net)
    assert isinstance(load_controller(path, kind="att_clf_state").act.__self__.net, type(net))
    with pytest.raises(CheckpointError, match="expected 'v_e2e'"):
        load_net(path, kind="v_e2e")
    ckpt = torch.load(path, weights_only=True)
    for change, message in (
        ({"format_version": 99}, "format version 99"),
        ({"format": "something"}, "not an attclf policy checkpoint"),
        ({"policy_config": {**ckpt["policy_config"], "new_field": 1}}, "new_field"),
        ({"policy_config": {**ckpt["policy_config"],
                            "heads": {**ckpt["policy_config"]["heads"], "hidden": [16, 16]}}}, "shape mismatch"),
        ({"kind": "v_e2e"}, "disagrees"),
    ):
        bad = tmp_path / "bad.pt"
        torch.save({**ckpt, **change}, bad)
        with pytest.raises(CheckpointError, match=message):
            load_net(bad)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable"):
        load_net(tmp_path / "junk.pt")
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_net(tmp_path / "missing.pt")


def test_cli_presets_and_flags(tmp_path):
    paper = parse_config(["--preset", "paper"])
    assert (paper.data, paper.seq_len, paper.batch_size, paper.epochs) == ("data/paper", 16, 32, 30)
    assert (paper.policy.backbone.height, paper.policy.backbone.width) == (200, 320)  # attclf generate --preset paper
    demo = parse_config(["--lr", "0.01", "--policy.kind", "v_e2e", "--policy.heads.hidden", "16", "16"])
    assert demo.lr == 0.01 and demo.policy.kind == "v_e2e" and demo.policy.heads.hidden == (16, 16)
    assert demo.epochs == parse_config([]).epochs
    big = parse_config(["--policy.backbone.height", "200", "--policy.backbone.width", "320"])
    assert (big.policy.backbone.height, big.policy.backbone.width) == (200, 320)
    with pytest.raises(SystemExit):
        parse_config(["--policy.kind", "nope"])
    with pytest.raises(ValueError, match="batch_size"):
        TrainConfig(batch_size=0)
    out = tmp_path / "cli"
    argv = ["--data", "synthetic", "--output", str(out), "--epochs", "1", "--batch-size", "4", "--seq-len", "4",
            "--max-batches", "2", "--threads", "1", "--progress", "false", "--policy.kind", "att_clf_state",
            "--synthetic.episodes", "4", "--synthetic.episode-len", "12"]
    assert main(argv) == 0
    assert (out / "best.pt").exists() and (out / "attention_profile.png").exists() and (out / "history.csv").exists()
    from attclf.report.run_folder import read_history

    plot_training_curves({"att_clf_state": read_history(out)}, tmp_path / "curves.png")
    assert (tmp_path / "curves.png").stat().st_size > 1000


def test_data_flag_opens_the_sequence_dataset(monkeypatch):
    """``--data PATH`` reads attclf.data.SequenceDataset's train and val splits."""
    import attclf.data

    calls = []

    class Fake:
        def __init__(self, path, split, seq_len, images):
            calls.append((path, split, seq_len, images))

    monkeypatch.setattr(attclf.data, "SequenceDataset", Fake)
    from attclf.training import open_datasets

    open_datasets(TrainConfig(data="some/folder", seq_len=5))
    assert calls == [("some/folder", "train", 5, True), ("some/folder", "val", 5, True)]
    calls.clear()
    # The state policy never sees frames, so they are not decompressed for it.
    open_datasets(TrainConfig(data="some/folder", seq_len=5, policy=PolicyConfig(kind="att_clf_state")))
    assert calls == [("some/folder", "train", 5, False), ("some/folder", "val", 5, False)]


def test_warm_up_and_l2_state_means(tmp_path, data):
    """The perception options: sensor-free estimate heads, L2 means in data units, warm-up."""
    from attclf.policies import HeadConfig
    from attclf.training import state_spread
    from attclf.training.losses import LossConfig

    train, val = data
    policy = PolicyConfig(kind="att_clf_image", backbone=BackboneConfig(height=H, width=W),
                          heads=HeadConfig(sensors_to_estimates=False))
    c = cfg(tmp_path, policy=policy, loss=LossConfig(state_mean="l2"), warmup_steps=3)
    result = fit(c, train, val)
    out = tmp_path / "att_clf_image"
    stored = json.loads((out / "config.json").read_text())
    assert stored["warmup_steps"] == 3
    assert stored["loss"]["mean_scale"] == pytest.approx(list(state_spread(train)))
    assert "val_mean_l2" in result.history[0] and "train_mean_l2" in result.history[0]
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    warm = [r for r in records if r["kind"] == "warmup"]
    assert len(warm) == 1 and warm[0]["steps"] == 3 and math.isfinite(warm[0]["loss"])
    resumed = fit(dataclasses.replace(c, epochs=3, resume=True), train, val)  # measured spread matches
    assert len(resumed.history) == 3
    assert sum(json.loads(line)["kind"] == "warmup" for line in (out / "metrics.jsonl").read_text().splitlines()) == 1
    net = load_net(out / "best.pt")
    assert net.config.heads.sensors_to_estimates is False and net.mlp.input_mask is not None


def test_warm_up_fits_d_and_mu_with_the_encoder_alone(tmp_path, data):
    """The warm-up's L2 falls, and only the CNN's weights move (LSTM and heads untouched)."""
    from attclf.training import warm_up

    train, _ = data
    c = cfg(tmp_path, warmup_steps=40, batch_size=6)
    torch.manual_seed(0)
    net = build_policy(c.policy)
    before = {k: v.clone() for k, v in net.state_dict().items()}
    warm = warm_up(net, train, c)
    assert warm["steps"] == 40 and warm["loss"] < 0.6 * warm["first_loss"], warm
    after = net.state_dict()
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    assert moved and all(k.startswith("backbone.encoder.") for k in moved), sorted(moved)


def test_thread_count_is_part_of_the_run(tmp_path, data):
    """The backward sums of the CNN and the LSTM depend on the thread count, so a resume with
    another count is refused by name; ``threads=0`` records the count torch used."""
    train, val = data
    fit(cfg(tmp_path / "plain", threads=1, epochs=1), train, val)
    with pytest.raises(CheckpointError, match="threads: 1 != 2"):
        fit(cfg(tmp_path / "plain", threads=2, epochs=2, resume=True), train, val)
    assert torch.get_num_threads() == 1  # fit restores the caller's count
    torch.set_num_threads(2)
    fit(cfg(tmp_path / "default", threads=0, epochs=1), train, val)
    assert json.loads((tmp_path / "default" / "att_clf_image" / "config.json").read_text())["threads"] == 2
    assert torch.get_num_threads() == 2
