"""Image policies started from a perception stage (attclf.training.perception_init)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from attclf.data.perception import load_frames
from attclf.policies.policies import build_policy
from attclf.training.config import TrainingError
from attclf.training.loop import start_from_perception
from attclf.training.perception import PerceptionConfig, estimates, estimator, train_perception
from attclf.training.perception_init import freeze_perceived, load_perception

from .conftest import POLICY


def test_a_policy_starts_with_the_estimators_backbone_and_heads(frames, tmp_path):
    cfg = PerceptionConfig(frames=frames, data="", expert_share=0.0, output=str(tmp_path / "pt"), policy=POLICY,
                           steps=2, batch_size=4)
    train_perception(cfg)
    path = tmp_path / "pt" / "perception.pt"
    src = estimator(cfg)
    src.load_state_dict(torch.load(path, weights_only=True)["model"])
    image = load_frames(frames, "all").image[:5, None]
    want, _ = estimates(src, image)
    for kind in ("e2e_clf", "e2e_clf_uref", "att_clf_image"):
        torch.manual_seed(123)
        net = build_policy(dataclasses.replace(POLICY, kind=kind))
        assert load_perception(net, path) == ["d", "mu", "kappa"]
        got, _ = estimates(net, image)
        torch.testing.assert_close(got, want)
    v = build_policy(dataclasses.replace(POLICY, kind="v_e2e"))
    assert load_perception(v, path) == []
    for k, t in v.backbone.state_dict().items():
        assert torch.equal(t, src.backbone.state_dict()[k]), k
    other = build_policy(dataclasses.replace(POLICY, kind="e2e_clf",
                                             backbone=dataclasses.replace(POLICY.backbone, lstm_hidden=8)))
    with pytest.raises(ValueError, match="does not fit"):
        load_perception(other, path)
    train_cfg = __import__("attclf.training.config", fromlist=["TrainConfig"]).TrainConfig(
        perception=str(tmp_path / "missing.pt"))
    with pytest.raises(TrainingError, match="no such perception.pt"):
        start_from_perception(v, train_cfg, None, False)


def test_a_frozen_stage_stays_fixed_while_the_other_heads_learn(frames):
    torch.manual_seed(0)
    net = build_policy(dataclasses.replace(POLICY, kind="att_clf_image"))
    assert freeze_perceived(net) == ["d", "mu", "kappa"]
    before = {k: v.clone() for k, v in net.state_dict().items()}
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    image = load_frames(frames, "all").image[:4, None]
    from attclf.policies.policies import PolicyInputs

    out = net(PolicyInputs(sensors=torch.ones(4, 1, 2), image=image))
    (out.u.square().sum() + sum(getattr(out.heads, f).square().sum() for f in ("d_mean", "mu_mean", "kappa_mean"))
     ).backward()
    opt.step()
    after = net.state_dict()
    for k in before:
        if k.startswith("backbone"):
            assert torch.equal(before[k], after[k]), k
    names, h0 = net.mlp.names, net.mlp.hidden[0]
    moved = {name for i, name in enumerate(names)
             if not torch.equal(before["mlp.first.weight"][i * h0:(i + 1) * h0],
                                after["mlp.first.weight"][i * h0:(i + 1) * h0])}
    assert moved and not moved & {"d", "mu", "kappa"}, moved
    for k in ("mlp.weights.1", "mlp.biases.1"):
        for name in ("d", "mu", "kappa"):
            assert torch.equal(before[k][names.index(name)], after[k][names.index(name)]), (k, name)
    assert freeze_perceived(build_policy(dataclasses.replace(POLICY, kind="v_e2e"))) == []


def test_freezing_needs_a_stage_and_no_weight_decay():
    from attclf.training.config import TrainConfig, TrainConfigError

    with pytest.raises(TrainConfigError, match="needs --perception"):
        TrainConfig(freeze_perception=True)
    with pytest.raises(TrainConfigError, match="weight-decay"):
        TrainConfig(freeze_perception=True, perception="p.pt", weight_decay=1e-4)
