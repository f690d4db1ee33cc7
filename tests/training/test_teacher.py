"""The privileged teacher: its terms, its frozen weights, its guards, and no change without it."""

from __future__ import annotations

import json
import math

import pytest
import torch

from attclf.clf import CLFQPConfig
from attclf.policies import BackboneConfig, PolicyConfig, build_policy, policy_inputs
from attclf.policies.checkpoint import save_checkpoint
from attclf.training import TrainConfig, fit
from attclf.training.config import TrainConfigError, TrainingError
from attclf.training.loop import train_step
from attclf.training.losses import imitation_loss
from attclf.training.synthetic import SyntheticConfig, synthetic_splits
from attclf.training.teacher import load_teacher
from attclf.training.trainee import Trainee

H, W = 16, 32
SYN = SyntheticConfig(episodes=5, episode_len=16, seq_len=4, window_stride=4, height=H, width=W)


@pytest.fixture(scope="module")
def data():
    return synthetic_splits(SYN, val_episodes=2)


@pytest.fixture(scope="module")
def batch(data):
    return torch.utils.data.default_collate([data[0][i] for i in range(4)])


def _save(path, kind="att_clf_state", clf=CLFQPConfig()):
    """A checkpoint of ``kind`` whose attention and u_ref heads vary with the state (an untrained
    state policy would sit exactly at the nominal gains, where the student starts)."""
    torch.manual_seed(1)
    net = build_policy(PolicyConfig(kind=kind, clf=clf, backbone=BackboneConfig(height=H, width=W)))
    with torch.no_grad():
        for p in net.mlp.parameters():
            p.normal_(0.0, 0.5)
    save_checkpoint(path, net)
    return path


@pytest.fixture(scope="module")
def teacher_path(tmp_path_factory):
    return _save(tmp_path_factory.mktemp("teacher") / "best.pt")


def cfg(tmp_path, **kw) -> TrainConfig:
    base = dict(policy=PolicyConfig(kind="att_clf_image", backbone=BackboneConfig(height=H, width=W)), seq_len=4,
                epochs=1, batch_size=4, output=str(tmp_path / "student"), progress=False, synthetic=SYN,
                max_batches=3, val_max_batches=1, threads=1, device="cpu")
    return TrainConfig(**{**base, **kw})


def _steps(c, batch, n, teacher=None):
    torch.manual_seed(c.seed)
    net = build_policy(c.policy)
    model = Trainee(net, c.detach_estimates)
    opt = torch.optim.Adam(net.parameters(), lr=c.lr)
    terms = [{k: float(v) for k, v in train_step(model, opt, batch, c, teacher=teacher).items()} for _ in range(n)]
    return net, terms


def test_the_teacher_terms_enter_the_loss_and_fall(tmp_path, batch, teacher_path):
    c = cfg(tmp_path, teacher=str(teacher_path), teacher_weight=2.0, lr=3e-3)
    teacher = load_teacher(c)
    assert teacher is not None
    before = {k: v.clone() for k, v in teacher.net.state_dict().items()}
    _, terms = _steps(c, batch, 15, teacher)
    first, last = terms[0], terms[-1]
    parts = first["control"] + first["nll"] + first["aux"]
    assert math.isclose(first["loss"], parts + 2.0 * (first["teacher_attention"] + first["teacher_u_ref"]),
                        rel_tol=1e-5)
    for k in ("teacher_attention", "teacher_u_ref"):
        assert first[k] > 0 and last[k] < 0.8 * first[k], (k, first[k], last[k])
    after = teacher.net.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)  # the teacher does not learn
    assert not teacher.net.training and all(p.grad is None and not p.requires_grad for p in teacher.net.parameters())


def test_the_teacher_reads_the_true_state_as_in_its_own_training(tmp_path, batch, teacher_path):
    teacher = load_teacher(cfg(tmp_path, teacher=str(teacher_path)))
    assert teacher is not None
    heads, _ = teacher.net.heads(policy_inputs("att_clf_state", batch["state"], None))
    got = teacher.targets(batch["state"])
    assert torch.equal(got.k1, heads.k1) and torch.equal(got.u_ref, heads.u_ref)
    moved = batch["state"].clone()
    moved[..., 1] += 0.5  # another lateral offset d, another attention
    assert not torch.equal(teacher.targets(moved).k1, got.k1)


def test_a_run_with_a_teacher_logs_both_terms(tmp_path, data, teacher_path):
    c = cfg(tmp_path, teacher=str(teacher_path), teacher_weight=0.5)
    res = fit(c, *data)
    record = res.history[0]
    for k in ("train_teacher_attention", "train_teacher_u_ref", "val_teacher_attention", "val_teacher_u_ref"):
        assert math.isfinite(record[k]) and record[k] > 0, k
    lines = [json.loads(line) for line in (tmp_path / "student" / "metrics.jsonl").read_text().splitlines()]
    logged = [r for r in lines if r["kind"] == "teacher"]
    assert len(logged) == 1 and logged[0]["path"] == str(teacher_path) and logged[0]["weight"] == 0.5
    header = (tmp_path / "student" / "history.csv").read_text().splitlines()[0].split(",")
    assert "train_teacher_attention" in header and "val_teacher_u_ref" in header


def test_without_a_teacher_a_step_is_the_imitation_step(tmp_path, batch):
    """The step without a teacher against the imitation step written out: the same weights,
    bit for bit, after a few steps."""
    c = cfg(tmp_path)
    net, terms = _steps(c, batch, 3)
    assert not any(k.startswith("teacher") for k in terms[0])
    torch.manual_seed(c.seed)
    ref = build_policy(c.policy)
    opt = torch.optim.Adam(ref.parameters(), lr=c.lr)
    model = Trainee(ref, c.detach_estimates)
    for _ in range(3):
        out = model(policy_inputs(c.policy.kind, batch["state"], batch["image"]), batch["state"])
        loss = imitation_loss(out, batch, c.loss, c.policy.heads.scaling, c.policy.vehicle)["loss"]
        opt.zero_grad(set_to_none=True)
        (loss * 1.0).backward()
        torch.nn.utils.clip_grad_norm_(ref.parameters(), c.grad_clip)
        opt.step()
    a, b = net.state_dict(), ref.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_teacher_at_weight_zero_changes_no_weight(tmp_path, data, teacher_path):
    """Loading the teacher draws nothing from torch's RNG and its terms at weight 0 add
    nothing to a gradient: the run trains the weights of the run without a teacher."""
    plain = fit(cfg(tmp_path / "a"), *data)
    taught = fit(cfg(tmp_path / "b", teacher=str(teacher_path), teacher_weight=0.0), *data)
    a, b = plain.net.state_dict(), taught.net.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert taught.history[0]["train_control"] == plain.history[0]["train_control"]
    weighted = fit(cfg(tmp_path / "c", teacher=str(teacher_path)), *data).net.state_dict()
    assert not all(torch.equal(a[k], weighted[k]) for k in a)  # at weight 1 the teacher does train


def test_a_wrong_teacher_is_one_line_before_the_run_starts(tmp_path, data):
    image = _save(tmp_path / "image.pt", kind="att_clf_image")
    other = _save(tmp_path / "other.pt", clf=CLFQPConfig(k1=0.7))
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    cases = {str(tmp_path / "missing.pt"): "no such checkpoint", str(image): "'att_clf_state'",
             str(other): "policy.clf", str(tmp_path / "junk.pt"): "not a readable"}
    for path, words in cases.items():
        with pytest.raises(TrainingError, match=words) as err:
            fit(cfg(tmp_path, teacher=path), *data)
        assert "\n" not in str(err.value)
        assert not (tmp_path / "student").exists()  # refused before the run folder is written


def test_teacher_fields_are_validated(tmp_path, teacher_path):
    state = PolicyConfig(kind="att_clf_state")
    with pytest.raises(TrainConfigError, match="att_clf_image"):
        cfg(tmp_path, policy=state, teacher=str(teacher_path))
    for bad in (-1.0, float("nan")):
        with pytest.raises(TrainConfigError, match="teacher_weight"):
            cfg(tmp_path, teacher_weight=bad)
