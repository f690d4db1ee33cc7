"""What the QP is fed in training, and best.pt chosen by the validation control loss."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from attclf.policies import BackboneConfig, PolicyConfig, build_policy, policy_inputs
from attclf.policies.checkpoint import load_checkpoint
from attclf.training import TrainConfig, fit
from attclf.training.losses import LossConfig, imitation_loss
from attclf.training.synthetic import SyntheticConfig, synthetic_splits
from attclf.training.trainee import Trainee, privilege

H, W = 16, 32
SYN = SyntheticConfig(episodes=5, episode_len=16, seq_len=4, window_stride=4, height=H, width=W)


@pytest.fixture(scope="module")
def data():
    return synthetic_splits(SYN, val_episodes=2)


@pytest.fixture(scope="module")
def batch(data):
    return torch.utils.data.default_collate([data[0][i] for i in range(3)])


def _net(kind="att_clf_image"):
    torch.manual_seed(0)
    return build_policy(PolicyConfig(kind=kind, backbone=BackboneConfig(height=H, width=W)))


def test_detached_estimates_get_no_gradient_from_the_qp(batch):
    grads = {}
    for detach in (False, True):
        net = _net()
        trainee = Trainee(net, detach_estimates=detach)
        heads, _ = net.heads(policy_inputs(net.kind, batch["state"], batch["image"]))
        net.heads = lambda inputs, hidden=None, _h=heads: (_h, None)  # the same heads for both terms
        out = trainee(policy_inputs(net.kind, batch["state"], batch["image"]), batch["state"])
        control = imitation_loss(out, batch, LossConfig(nll=0.0, aux=0.0))["control"]
        grads[detach] = torch.autograd.grad(control, [heads.d_mean, heads.k1], allow_unused=True)
    (d_attached, k1_attached), (d_detached, k1_detached) = grads[False], grads[True]
    assert d_attached is not None and float(d_attached.abs().sum()) > 0
    assert d_detached is None  # the control loss does not reach the estimate of d
    assert k1_detached is not None and torch.equal(k1_detached, k1_attached)  # attention still learns


@pytest.mark.parametrize("kind", ["att_clf_image", "e2e_clf_uref"])
def test_privileged_qp_reads_the_true_state(batch, kind):
    net = _net(kind)
    inputs = policy_inputs(net.kind, batch["state"], batch["image"])
    trainee = Trainee(net)
    trainee.privilege = 1.0
    with torch.no_grad():
        u = trainee(inputs, batch["state"]).u
        heads, _ = net.heads(inputs)
        s = batch["state"]
        oracle = net.control(dataclasses.replace(heads, d_mean=s[..., 1], mu_mean=s[..., 2], kappa_mean=s[..., 5]))
        trainee.privilege = 0.0
        own = trainee(inputs, batch["state"]).u
        plain = net(inputs).u
    assert torch.equal(u, oracle) and torch.equal(own, plain) and not torch.equal(u, own)
    assert [privilege(e, 2) for e in range(4)] == [1.0, 0.5, 0.0, 0.0] and privilege(0, 0) == 0.0


def test_curriculum_is_recorded_per_epoch(tmp_path, data):
    c = TrainConfig(policy=PolicyConfig(kind="e2e_clf", backbone=BackboneConfig(height=H, width=W)), seq_len=4,
                    epochs=3, batch_size=4, max_batches=2, val_max_batches=1, threads=1, progress=False,
                    privileged_epochs=2, detach_estimates=True, output=str(tmp_path / "run"))
    res = fit(c, *data)
    assert [h["privilege"] for h in res.history] == [1.0, 0.5, 0.0]


def test_best_checkpoint_is_the_epoch_of_the_lowest_validation_control_loss(tmp_path, data, monkeypatch):
    """Validation losses where the total and the control L2 disagree: best.pt follows the control."""
    import attclf.training.loop as loop

    val = iter([{"loss": 0.9, "control": 0.5}, {"loss": 1.0, "control": 0.3}, {"loss": 0.2, "control": 0.4}])
    monkeypatch.setattr(loop, "evaluate_loss", lambda net, dataset, cfg, teacher=None: next(val))
    c = TrainConfig(policy=PolicyConfig(kind="att_clf_image", backbone=BackboneConfig(height=H, width=W)),
                    seq_len=4, epochs=3, batch_size=4, max_batches=1, threads=1, progress=False,
                    output=str(tmp_path / "run"))
    res = fit(c, *data)
    best = load_checkpoint(tmp_path / "run" / "best.pt")
    assert best["epoch"] == 2 and best["best_val"] == 0.3 and res.best_val == 0.3
    assert load_checkpoint(tmp_path / "run" / "last.pt")["epoch"] == 3
