"""The perception stage (attclf.training.perception): loss, training, scores, initialising policies."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from attclf.data.perception import load_frames
from attclf.policies.policies import PolicyConfig
from attclf.training.perception import (
    TARGETS,
    PerceptionConfig,
    estimates,
    estimator,
    fit,
    perception_loss,
    train_perception,
)
from attclf.training.perception_batches import window_starts

from .conftest import POLICY


def test_the_variance_term_never_pulls_on_the_mean():
    mean = torch.tensor([[0.3, 0.1, 0.01]], requires_grad=True)
    logvar = torch.zeros(1, 3, requires_grad=True)
    target, spread = torch.zeros(1, 3), torch.tensor([1.0, 0.2, 0.05])
    terms = perception_loss(mean, logvar, target, spread, variance=True)
    terms["nll"].backward()
    assert mean.grad is None or torch.all(mean.grad == 0)
    assert logvar.grad is not None and torch.any(logvar.grad != 0)
    # Before the variance phase the loss is the standardized mean L2 alone.
    off = perception_loss(mean, logvar, target, spread, variance=False)
    assert torch.equal(off["loss"], off["mean_l2"])
    np.testing.assert_allclose(float(off["mean_l2"].detach()), np.mean((np.array([0.3, 0.1, 0.01]) / [1.0, 0.2, 0.05]) ** 2),
                               rtol=1e-6)


def test_an_output_variance_fit_moves_the_log_variance_weights_alone(frames):
    net = estimator(PerceptionConfig(frames=frames, data="", expert_share=0.0, policy=POLICY))
    fs = load_frames(frames, "train")
    image, target = fs.image[:6, None], fs.state[:6, None, TARGETS]
    spread = torch.tensor([1.0, 0.2, 0.05])
    shared, detached = estimates(net, image), estimates(net, image, detach_variance=True)
    for a, b in zip(shared, detached):
        torch.testing.assert_close(a, b)
    perception_loss(*detached, target, spread, variance=True)["nll"].backward()
    moved = {k for k, p in net.named_parameters() if p.grad is not None and torch.any(p.grad != 0)}
    assert moved == {"mlp.weights.1", "mlp.biases.1"}, moved
    # ... and in those, only the log-variance column (1) of the Gaussian heads.
    grad = net.mlp.weights[-1].grad
    assert torch.all(grad[..., 0] == 0) and torch.any(grad[..., 1] != 0)
    net.zero_grad()
    perception_loss(*shared, target, spread, variance=True)["nll"].backward()
    assert any(k.startswith("backbone") and p.grad is not None and torch.any(p.grad != 0)
               for k, p in net.named_parameters())  # the shared fit does reach the backbone


def test_windows_without_encoder_gradient_train_the_lstm_and_heads_alone(frames):
    net = estimator(PerceptionConfig(frames=frames, data="", expert_share=0.0, policy=POLICY))
    fs = load_frames(frames, "all")
    rows = window_starts(fs, 4)[:3, None] + torch.arange(4)
    image, target = fs.image[rows], fs.state[rows][..., TARGETS]
    spread = torch.tensor([1.0, 0.2, 0.05])
    for window in (image, image[:, :1]):  # the LSTM's sequence path and its one-step path
        net.zero_grad()
        full, frozen = estimates(net, window, True), estimates(net, window, True, encoder_grad=False)
        for a, b in zip(full, frozen):
            torch.testing.assert_close(a, b)
        perception_loss(*frozen, target[:, :window.shape[1]], spread, variance=True)["loss"].backward()
        moved = {k.split(".")[1] for k, p in net.named_parameters() if p.grad is not None and torch.any(p.grad != 0)}
        assert "encoder" not in moved and {"lstm", "weights"} <= moved, moved


def test_fit_takes_the_frame_sets_its_config_names(frames):
    cfg = PerceptionConfig(frames=frames, data="", expert_share=0.0, policy=POLICY, steps=3, batch_size=4,
                           windows_from=0.5)
    fs = load_frames(frames, "train")
    net, record, history = fit(cfg, fs, None)
    assert record["steps"] == 3 and record["expert_frames"] == 0 and history[-1]["step"] == 3
    assert not net.training
    with pytest.raises(ValueError, match="frame sets"):
        fit(cfg, fs, fs)


def _train_loss(net, fs, spread) -> float:
    with torch.no_grad():
        mean, logvar = estimates(net, fs.image[:, None])
        return float(perception_loss(mean, logvar, fs.state[:, None, TARGETS], spread, False)["mean_l2"])


def test_training_fits_the_frames_and_writes_its_record(frames, tmp_path):
    cfg = PerceptionConfig(frames=frames, data="", expert_share=0.0, output=str(tmp_path / "pt"), policy=POLICY,
                           steps=120, batch_size=16, lr=3e-3, seed=1)
    train = load_frames(frames, "train")
    spread = train.state[:, TARGETS].std(0)
    before = _train_loss(estimator(cfg), train, spread)
    record = train_perception(cfg)
    net = estimator(cfg)
    net.load_state_dict(torch.load(tmp_path / "pt" / "perception.pt", weights_only=True)["model"])
    after = _train_loss(net, train, spread)
    assert after < 0.95 * before, (before, after)
    saved = json.loads((tmp_path / "pt" / "perception.json").read_text())
    assert saved["steps"] == 120 and saved["history"][-1]["lr"] < 1e-4  # cosine decay to 0
    assert record["val_expert"]["all"]["n"] > 0


def test_restarts_keep_the_seed_with_the_best_validation_score(frames, tmp_path):
    cfg = PerceptionConfig(frames=frames, data="", expert_share=0.0, output=str(tmp_path / "pt"), policy=POLICY,
                           steps=30, batch_size=8, lr=3e-3, seed=3, restarts=3)
    record = train_perception(cfg)
    tried = record["restarts"]
    assert [t["seed"] for t in tried] == [3, 1003, 2003]
    assert len({t["val_loss"] for t in tried}) == 3  # three different networks
    best = min(tried, key=lambda t: t["val_loss"])
    assert record["seed"] == best["seed"] and record["val_expert"]["all"]["d"] == best["val_d"]
    saved = torch.load(tmp_path / "pt" / "perception.pt", weights_only=False)
    assert saved["config"]["seed"] == best["seed"] and saved["config"]["restarts"] == 1
    # the kept network is that seed's own training, weight for weight
    alone, _, _ = fit(dataclasses.replace(cfg, seed=best["seed"], restarts=1), load_frames(frames, "train"), None)
    for name, w in alone.state_dict().items():
        assert torch.equal(saved["model"][name], w), name
    with pytest.raises(ValueError, match="restarts"):
        dataclasses.replace(cfg, restarts=0)


def test_a_try_within_accept_d_ends_the_restarts(frames, tmp_path):
    cfg = PerceptionConfig(frames=frames, data="", expert_share=0.0, output=str(tmp_path / "pt"), policy=POLICY,
                           steps=10, batch_size=8, lr=3e-3, seed=3, restarts=3, accept_d=100.0)
    record = train_perception(cfg)
    assert [t["seed"] for t in record["restarts"]] == [3] and record["seed"] == 3
    # a bound no try meets trains all of them
    missed = train_perception(dataclasses.replace(cfg, accept_d=1e-9, output=str(tmp_path / "all")))
    assert [t["seed"] for t in missed["restarts"]] == [3, 1003, 2003]
    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError, match="accept_d"):
            dataclasses.replace(cfg, accept_d=bad)


def test_the_accepted_try_is_kept_even_where_an_earlier_score_is_lower(frames, tmp_path, monkeypatch):
    import attclf.training.perception as perception
    import attclf.training.perception_scores as scores

    d = iter([0.06, 0.045, 0.01])  # the second try meets accept_d = 0.05; its score is the worse one
    loss = iter([0.07, 0.075, 0.01])
    monkeypatch.setattr(scores, "score", lambda net, fs: {"all": {"d": next(d), "mu": 0.0, "kappa": 0.0}})
    monkeypatch.setattr(perception, "validation_loss", lambda s, spread: next(loss))
    cfg = PerceptionConfig(frames=frames, data="", expert_share=0.0, output=str(tmp_path / "pt"), policy=POLICY,
                           steps=2, batch_size=4, seed=3, restarts=3, accept_d=0.05)
    record = train_perception(cfg)
    assert [t["seed"] for t in record["restarts"]] == [3, 1003] and record["seed"] == 1003


def test_bad_configs_are_errors():
    with pytest.raises(ValueError, match="sensors"):
        PerceptionConfig(frames="x", policy=PolicyConfig())
    with pytest.raises(ValueError, match="expert_share"):
        PerceptionConfig(frames="", data="d", policy=POLICY, expert_share=0.5)
    with pytest.raises(ValueError, match="lr_final"):
        PerceptionConfig(frames="x", policy=POLICY, lr=1e-3, lr_final=1e-2)
    with pytest.raises(ValueError, match="window_weight"):
        PerceptionConfig(frames="x", policy=POLICY, window_weight=-1.0)
    with pytest.raises(ValueError, match="windows_from"):
        PerceptionConfig(frames="x", policy=POLICY, windows_from=1.0)
    with pytest.raises(ValueError, match="unmarked_share"):
        PerceptionConfig(frames="x", policy=POLICY, unmarked_share=1.0)
    with pytest.raises(ValueError, match="edgeless_share"):
        PerceptionConfig(frames="x", policy=POLICY, edgeless_share=-0.1)
    with pytest.raises(ValueError, match="not both"):
        PerceptionConfig(frames="x", policy=POLICY, unmarked_share=0.1, edgeless_share=0.1)
    with pytest.raises(ValueError, match="variance_grad"):
        PerceptionConfig(frames="x", policy=POLICY, variance_grad="none")  # type: ignore[arg-type]


def test_imitation_starts_from_the_stage(frames, tmp_path):
    from attclf.training import train
    from attclf.training.config import TrainConfig
    from attclf.training.synthetic import SyntheticConfig

    cfg = PerceptionConfig(frames=frames, data="", expert_share=0.0, output=str(tmp_path / "pt"), policy=POLICY,
                           steps=2, batch_size=4)
    train_perception(cfg)
    path = tmp_path / "pt" / "perception.pt"
    t = TrainConfig(policy=dataclasses.replace(POLICY, kind="e2e_clf"), data="synthetic", perception=str(path),
                    warmup_steps=5, seq_len=4, epochs=1, batch_size=2, max_batches=1, val_max_batches=1, threads=1,
                    progress=False, output=str(tmp_path / "run"),
                    synthetic=SyntheticConfig(episodes=4, episode_len=8, seq_len=4, window_stride=4, height=16, width=32))
    train(t)
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    kinds = [r["kind"] for r in records]
    assert "perception" in kinds and "warmup" not in kinds  # the stage replaces the warm-up
    assert next(r for r in records if r["kind"] == "perception")["heads"] == "d,mu,kappa"
    # Frozen, imitation leaves the stage's backbone and estimate heads as the stage wrote them.
    frozen = train(dataclasses.replace(t, freeze_perception=True, warmup_steps=0, output=str(tmp_path / "frozen")))
    stage = estimator(cfg)
    stage.load_state_dict(torch.load(path, weights_only=True)["model"])
    image = load_frames(frames, "all").image[:3, None]
    torch.testing.assert_close(estimates(frozen.net.cpu(), image), estimates(stage, image), rtol=0, atol=0)
