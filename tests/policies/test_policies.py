"""Policies: shapes, construction guarantees, the shared QP, gradients, Controller conformance."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from attclf.clf import CLFQPConfig
from attclf.control.base import Controller, Observation
from attclf.control.clf_qp import CLFQPController
from attclf.policies import (
    POLICY_KINDS,
    BackboneConfig,
    HeadOutputs,
    LearnedPolicy,
    MultiHeadMLP,
    PolicyConfig,
    auto_strides,
    build_policy,
    policy_inputs,
)
from attclf.policies.heads_qp import qp_control
from attclf.training.losses import imitation_loss

H, W = 16, 32


def tiny(kind: str, **kw) -> PolicyConfig:
    return PolicyConfig(kind=kind, backbone=BackboneConfig(height=H, width=W), **kw)


def batch(B: int = 2, T: int = 3, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    state = torch.zeros(B, T, 6)
    state[..., 1] = torch.rand(B, T, generator=g) * 2 - 1          # d [m]
    state[..., 2] = (torch.rand(B, T, generator=g) - 0.5) * 0.4    # mu [rad]
    state[..., 3] = 7 + 2 * torch.rand(B, T, generator=g)          # v [m/s]
    state[..., 4] = (torch.rand(B, T, generator=g) - 0.5) * 0.2    # delta [rad]
    state[..., 5] = (torch.rand(B, T, generator=g) - 0.5) * 0.06   # kappa [1/m]
    return {"image": torch.randint(0, 256, (B, T, 3, H, W), generator=g, dtype=torch.uint8), "state": state,
            "control": torch.randn(B, T, 2, generator=g) * 0.3, "valid": torch.ones(B, T, dtype=torch.bool)}


def obs(d=0.3, mu=0.05, v=8.0, delta=0.02, kappa=0.01, seed=0) -> Observation:
    img = np.random.default_rng(seed).integers(0, 256, (H, W, 3), dtype=np.uint8)
    return Observation(state=np.array([0.0, d, mu, v, delta]), kappa=kappa, image=img)


def test_auto_strides_follow_the_input_size():
    assert auto_strides(64, 160) == (2, 2, 2, 2, 1)
    assert auto_strides(200, 320) == (2, 2, 2, 2, 2)
    assert auto_strides(16, 32) == (2, 2, 1, 1, 1)
    assert BackboneConfig(strides=(1, 2, 1, 2, 1)).resolved_strides() == (1, 2, 1, 2, 1)
    with pytest.raises(ValueError, match="groups"):
        BackboneConfig(groups=5)
    with pytest.raises(ValueError, match="strides"):
        BackboneConfig(strides=(2, 2))


@pytest.mark.parametrize("kind", POLICY_KINDS)
def test_shapes_and_heads(kind):
    torch.manual_seed(0)
    net = build_policy(tiny(kind))
    b = batch()
    out = net(policy_inputs(kind, b["state"], b["image"]))
    assert out.u.shape == (2, 3, 2) and out.u.dtype == torch.float32 and torch.isfinite(out.u).all()
    h = out.heads
    assert h.v.shape == (2, 3)
    assert torch.equal(h.v, b["state"][..., 3]) and torch.equal(h.delta, b["state"][..., 4])  # sensors
    has = {f.name for f in dataclasses.fields(h) if getattr(h, f.name) is not None}
    expected = {
        "v_e2e": {"v", "delta", "u_direct"},
        "e2e_clf": {"v", "delta", "d_mean", "d_logvar", "mu_mean", "mu_logvar", "kappa_mean", "kappa_logvar",
                    "v_hat", "delta_hat", "k1", "k2", "c1", "u_ref"},
        "e2e_clf_uref": {"v", "delta", "d_mean", "d_logvar", "mu_mean", "mu_logvar", "kappa_mean", "kappa_logvar",
                         "v_hat", "delta_hat", "k1", "k2", "c1", "u_ref"},
        "att_clf_image": {"v", "delta", "d_mean", "d_logvar", "mu_mean", "mu_logvar", "kappa_mean",
                          "kappa_logvar", "v_hat", "delta_hat", "k1", "k2", "c1", "u_ref"},
        "att_clf_state": {"v", "delta", "d_mean", "mu_mean", "kappa_mean", "k1", "k2", "c1", "u_ref"},
    }[kind]
    assert has == expected
    if kind == "att_clf_state":  # the state policy's QP runs on the true state
        assert torch.equal(h.d_mean, b["state"][..., 1]) and torch.equal(h.kappa_mean, b["state"][..., 5])
    if kind != "v_e2e":
        assert out.hidden is None if kind == "att_clf_state" else out.hidden[0].shape == (1, 2, 64)


def _saturate_last_layer(net, value: float) -> None:
    with torch.no_grad():
        net.mlp.weights[-1].zero_()
        net.mlp.biases[-1].fill_(value)


@pytest.mark.parametrize("value", [-60.0, 60.0])
def test_outputs_bounded_and_attention_in_its_band_by_construction(value):
    b = batch()
    net = build_policy(tiny("v_e2e"))
    _saturate_last_layer(net, value)
    u = net(policy_inputs("v_e2e", b["state"], b["image"])).u
    assert (u[..., 0].abs() <= 7.0).all() and (u[..., 1].abs() <= 1.0).all()
    net = build_policy(tiny("att_clf_image"))
    _saturate_last_layer(net, value)
    with torch.no_grad():  # keep the state means sane: only attention and u_ref are pushed to extremes
        for name in ("d", "mu", "kappa", "v", "delta"):
            net.mlp.biases[-1][net.mlp.names.index(name)].zero_()
    out = net(policy_inputs("att_clf_image", b["state"], b["image"]))
    r, clf = net.config.heads.attention_ratio, net.config.clf
    for name in ("k1", "k2", "c1"):
        k, nominal = getattr(out.heads, name), getattr(clf, name)
        # Saturated raw outputs: at the band's edge on the side of the push, never beyond it.
        edge = nominal * r if value > 0 else nominal / r
        torch.testing.assert_close(k, torch.full_like(k, edge), rtol=1e-5, atol=0)
        assert ((k >= nominal / r * (1 - 1e-6)) & (k <= nominal * r * (1 + 1e-6))).all()
    assert torch.isfinite(out.u).all()
    assert (out.u[..., 0].abs() <= 7.0 + 1e-5).all() and (out.u[..., 1].abs() <= 1.0 + 1e-5).all()


def test_untrained_att_clf_starts_at_the_classical_attention():
    clf = CLFQPConfig()
    b = batch()
    for kind in ("att_clf_image", "att_clf_state", "e2e_clf"):
        torch.manual_seed(1)
        h = build_policy(tiny(kind)).heads(policy_inputs(kind, b["state"], b["image"]))[0]
        for name in ("k1", "k2", "c1"):  # exactly: the attention heads' last layer starts at zero
            assert torch.equal(getattr(h, name), torch.full_like(h.v, getattr(clf, name))), (kind, name)


@pytest.mark.parametrize("value", [-60.0, 60.0])
def test_e2e_clf_uref_learns_the_reference_and_keeps_the_fixed_gains(value):
    """E2E-CLF + learned u_ref: its u_ref comes from its own heads (not E2E-CLF's speed
    reference) and trains; k1, k2, c1 are the fixed ``clf`` gains whatever the network says."""
    from attclf.control.clf_qp import speed_reference

    clf, b = CLFQPConfig(), batch()
    net = build_policy(tiny("e2e_clf_uref"))
    assert not {"k1", "k2", "c1"} & set(net.mlp.names)
    _saturate_last_layer(net, value)
    with torch.no_grad():  # sane state means: only u_ref is pushed to an extreme
        for name in ("d", "mu", "kappa", "v", "delta"):
            net.mlp.biases[-1][net.mlp.names.index(name)].zero_()
    out = net(policy_inputs("e2e_clf_uref", b["state"], b["image"]))
    h = out.heads
    for name in ("k1", "k2", "c1"):
        assert torch.equal(getattr(h, name), torch.full_like(h.v, getattr(clf, name))), name
    torch.testing.assert_close(h.u_ref[..., 1], torch.full_like(h.v, (1.0 if value > 0 else -1.0)), rtol=1e-5, atol=0)
    assert not torch.allclose(h.u_ref, speed_reference(h.v, clf.v_target, clf.k_v, net.config.vehicle))
    torch.testing.assert_close(out.u, qp_control(net.qp, h)[0])
    net = build_policy(tiny("e2e_clf_uref"))
    imitation_loss(net(policy_inputs("e2e_clf_uref", b["state"], b["image"])), b)["loss"].backward()
    row = net.mlp.names.index("u_omega")
    assert net.mlp.weights[-1].grad[row].abs().sum() > 0


def test_shared_qp_reproduces_the_classical_clf_qp():
    """E2E-CLF's QP on its estimate == CLFQPController on that state (one QP, one place)."""
    b = batch(B=3, T=2)
    net = build_policy(tiny("e2e_clf"))
    out = net(policy_inputs("e2e_clf", b["state"], b["image"]))
    h = out.heads.flatten()
    x = torch.stack((torch.zeros_like(h.v), h.d_mean, h.mu_mean, h.v, h.delta), dim=-1).double()
    u_classic = CLFQPController(CLFQPConfig()).control(x.detach(), h.kappa_mean.double().detach())
    assert torch.allclose(out.u.reshape(-1, 2).double(), u_classic, atol=1e-5)


def test_qp_control_names_missing_heads():
    one = torch.ones(1, dtype=torch.float64)
    net = build_policy(tiny("e2e_clf"))
    with pytest.raises(ValueError, match="needs head outputs"):
        qp_control(net.qp, HeadOutputs(v=one, delta=one))


@pytest.mark.parametrize("kind", ["att_clf_image", "att_clf_state"])
def test_gradients_reach_the_attention_heads_through_the_qp(kind):
    torch.manual_seed(0)
    net = build_policy(tiny(kind))
    b = batch(B=4, T=2)
    b["state"][..., 1] = 1.2  # far off-centre: the CLF row is active, so attention matters
    out = net(policy_inputs(kind, b["state"], b["image"]))
    for name in ("k1", "k2", "c1"):
        getattr(out.heads, name).retain_grad()
    imitation_loss(out, b)["control"].backward()
    for name in ("k1", "k2", "c1"):
        g = getattr(out.heads, name).grad
        assert g is not None and g.abs().max() > 0, name
        k = net.mlp.names.index(name)
        assert net.mlp.weights[-1].grad[k].abs().max() > 0, name
    if kind == "att_clf_image":
        assert any(p.grad is not None and p.grad.abs().max() > 0 for p in net.backbone.encoder.parameters())


def test_heads_are_independent():
    torch.manual_seed(0)
    mlp = MultiHeadMLP(6, {"a": 1, "b": 2, "c": 1})
    out = mlp(torch.randn(5, 6))
    assert out["a"].shape == (5, 1) and out["b"].shape == (5, 2)
    out["b"].sum().backward()
    for k, name in enumerate(mlp.names):
        for W in mlp.weights:
            assert (W.grad[k].abs().sum() > 0) == (name == "b")
    block = mlp.first.weight.grad.reshape(3, 32, 6).abs().sum((1, 2))
    assert block[1] > 0 and block[0] == 0 and block[2] == 0


@pytest.mark.parametrize("kind", POLICY_KINDS)
def test_controller_conformance(kind):
    torch.manual_seed(0)
    pol = LearnedPolicy(build_policy(tiny(kind)))
    assert isinstance(pol, Controller)
    pol.reset()
    u = pol.act(obs())
    assert u.shape == (2,) and u.dtype == np.float64 and np.isfinite(u).all()
    assert abs(u[0]) <= 7 and abs(u[1]) <= 1
    assert pol.last_heads.v.shape == (1, 1) and pol.last_step_ms > 0
    if kind == "att_clf_state":
        assert not np.allclose(pol.act(obs(d=1.0, kappa=0.03)), u)  # it reads the true state
        return
    # Image policies see only the image and (v, delta): the true d, mu, kappa and the road don't matter.
    pol.reset()
    u_other = pol.act(dataclasses.replace(obs(d=-1.0, mu=0.2, kappa=-0.05), road=object()))
    assert np.array_equal(u, u_other)
    # LSTM memory: the second step depends on the first until reset().
    pol.reset()
    pol.act(obs(seed=1))
    u_after = pol.act(obs())
    pol.reset()
    assert not np.array_equal(u_after, u) and np.array_equal(pol.act(obs()), u)
    with pytest.raises(ValueError, match="obs.image"):
        pol.act(Observation(state=np.zeros(5), kappa=0.0, image=np.zeros((H + 1, W, 3), np.uint8)))


def test_step_by_step_equals_the_window():
    """The controller carries the LSTM state exactly as the training forward over a window."""
    torch.manual_seed(0)
    net = build_policy(tiny("att_clf_image"))
    b = batch(B=1, T=4)
    with torch.no_grad():
        u_window = net(policy_inputs("att_clf_image", b["state"], b["image"])).u[0]
    pol = LearnedPolicy(net)
    pol.reset()
    for t in range(4):
        st = b["state"][0, t].double().numpy()
        o = Observation(state=st[:5], kappa=float(st[5]), image=b["image"][0, t].permute(1, 2, 0).numpy())
        assert np.allclose(pol.act(o), u_window[t].numpy(), atol=1e-5)


def test_head_outputs_feed_uncertainty_propagation():
    import attclf.uncertainty as unc

    torch.manual_seed(0)
    pol = LearnedPolicy(build_policy(tiny("att_clf_image")))
    pol.reset()
    heads = pol.observe(obs()).flatten()
    res = unc.UncertaintyPropagation(unc.UncertaintyConfig(num_samples=8))(heads)
    assert res.u.shape == (1, 2) and torch.isfinite(res.u).all()


def test_one_step_lstm_cell_equals_nn_lstm():
    """The T = 1 fast path (a hand-written cell) is nn.LSTM's arithmetic, with and without a
    carried state, and differentiable."""
    torch.manual_seed(0)
    net = build_policy(tiny("att_clf_image"))
    bb = net.backbone
    x = torch.randn(3, bb.lstm.input_size, requires_grad=True)
    out0, (h0, c0) = bb.lstm(x.unsqueeze(1))
    fast0, (fh0, fc0) = bb.lstm_step(x)
    torch.testing.assert_close(fast0, out0, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close((fh0, fc0), (h0, c0), rtol=1e-5, atol=1e-6)
    state = (h0.detach(), c0.detach())
    out1, (h1, c1) = bb.lstm(x.unsqueeze(1), state)
    fast1, (fh1, fc1) = bb.lstm_step(x, state)
    torch.testing.assert_close((fast1, fh1, fc1), (out1, h1, c1), rtol=1e-5, atol=1e-6)
    g_fast, = torch.autograd.grad(fast1.sum(), x)
    g_ref, = torch.autograd.grad(out1.sum(), x)
    torch.testing.assert_close(g_fast, g_ref, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("kind", POLICY_KINDS)
def test_packed_decoding_equals_the_per_head_maps(kind):
    """PolicyNet._decode (group-wise on the packed MLP output) == the maps of heads.py applied
    head by head to MultiHeadMLP's dict."""
    from attclf.policies.heads import affine, band, bounded, gaussian

    torch.manual_seed(0)
    net = build_policy(tiny(kind))
    b = batch()
    inputs = policy_inputs(kind, b["state"], b["image"])
    with torch.no_grad():
        h, _ = net.heads(inputs)
        if kind == "att_clf_state":
            sc = net.config.heads.scaling
            z = torch.stack([(inputs.state[..., i] - getattr(sc, n)[0]) / getattr(sc, n)[1]
                             for i, n in enumerate(("d", "mu", "v", "delta", "kappa"))], dim=-1)
        else:
            feats, _ = net.backbone(inputs.image)
            sc = net.config.heads.scaling
            z = torch.cat((feats, torch.stack(((inputs.sensors[..., 0] - sc.v[0]) / sc.v[1],
                                               (inputs.sensors[..., 1] - sc.delta[0]) / sc.delta[1]), -1)), -1)
        raw = net.mlp(z)
    cfg = net.config.heads
    expect = {}
    if "u_a" in raw:
        expect["u_direct" if kind == "v_e2e" else "u_ref"] = bounded(torch.cat((raw["u_a"], raw["u_omega"]), -1), net.u_max)
    for name in ("d", "mu", "kappa"):
        if name in raw:
            expect[name + "_mean"], expect[name + "_logvar"] = gaussian(raw[name], getattr(cfg.scaling, name),
                                                                        cfg.logvar_range)
    if "v" in raw:
        expect["v_hat"], expect["delta_hat"] = affine(raw["v"], cfg.scaling.v), affine(raw["delta"], cfg.scaling.delta)
    for name in ("k1", "k2", "c1"):
        if name in raw:
            expect[name] = band(raw[name], getattr(net.config.clf, name), cfg.attention_ratio)
    for name, value in expect.items():
        torch.testing.assert_close(getattr(h, name), value, rtol=1e-6, atol=1e-6, msg=f"{kind} {name}")


@pytest.mark.parametrize("kind", ["e2e_clf", "att_clf_image"])
def test_estimate_heads_can_be_kept_off_the_sensors(kind):
    """sensors_to_estimates=False: (v, delta) move the control heads, never the estimates."""
    from attclf.policies import HeadConfig

    torch.manual_seed(0)
    net = build_policy(tiny(kind, heads=HeadConfig(sensors_to_estimates=False)))
    with torch.no_grad():  # attention starts constant (zero last layer): give it a trained-like one
        net.mlp.weights[-1].add_(0.1 * torch.randn_like(net.mlp.weights[-1]))
    b = batch()
    moved = b["state"].clone()
    moved[..., 3:5] += torch.tensor([1.5, 0.1])
    h, _ = net.heads(policy_inputs(kind, b["state"], b["image"]))
    g, _ = net.heads(policy_inputs(kind, moved, b["image"]))
    for name in ("d_mean", "d_logvar", "mu_mean", "kappa_logvar", "v_hat", "delta_hat"):
        assert torch.equal(getattr(h, name), getattr(g, name)), name
    if kind == "att_clf_image":
        assert not torch.equal(h.u_ref, g.u_ref) and not torch.equal(h.k1, g.k1)
    # The mask holds whatever the stored weights are (e.g. after an optimizer step).
    with torch.no_grad():
        net.mlp.first.weight.add_(1.0)
    h, _ = net.heads(policy_inputs(kind, b["state"], b["image"]))
    g, _ = net.heads(policy_inputs(kind, moved, b["image"]))
    assert torch.equal(h.d_mean, g.d_mean)
    default = build_policy(tiny(kind))
    h, _ = default.heads(policy_inputs(kind, b["state"], b["image"]))
    g, _ = default.heads(policy_inputs(kind, moved, b["image"]))
    assert not torch.equal(h.d_mean, g.d_mean)  # the default still feeds them


def test_l2_state_mean_loss_leaves_the_mean_to_the_l2():
    from attclf.training.losses import LossConfig

    torch.manual_seed(0)
    net = build_policy(tiny("e2e_clf"))
    b = batch()
    out = net(policy_inputs(net.kind, b["state"], b["image"]))
    terms = imitation_loss(out, b, LossConfig(state_mean="l2", mean_scale=(0.5, 0.1, 0.02)))
    assert set(terms) == {"loss", "control", "nll", "mean_l2", "aux"}
    h = out.heads
    g_nll = torch.autograd.grad(terms["nll"], [h.d_mean, h.d_logvar], retain_graph=True, allow_unused=True)
    assert g_nll[0] is None and g_nll[1].abs().max() > 0  # the NLL fits the variance only
    g_l2 = torch.autograd.grad(terms["mean_l2"], h.d_mean, retain_graph=True)[0]
    ref = 2 * (h.d_mean - b["state"][..., 1]) / 0.5**2 / 3 / b["valid"].sum()
    assert torch.allclose(g_l2, ref, atol=1e-6)
    with pytest.raises(ValueError, match="state_mean"):
        LossConfig(state_mean="l1")
    with pytest.raises(ValueError, match="mean_scale"):
        LossConfig(state_mean="l2", mean_scale=(0.5, 0.0, 0.02))


@pytest.mark.parametrize("kind", ["e2e_clf", "att_clf_image", "att_clf_state"])
def test_float32_qp_through_a_policy_matches_float64(kind):
    torch.manual_seed(0)
    net64 = build_policy(tiny(kind))
    net32 = build_policy(tiny(kind, qp_dtype="float32"))
    net32.load_state_dict(net64.state_dict())
    b = batch(seed=3)
    inputs = policy_inputs(kind, b["state"], b["image"])
    out64, out32 = net64(inputs), net32(inputs)
    assert net32.qp.dtype == torch.float32 and net64.qp.dtype == torch.float64
    assert out32.u.dtype == out64.u.dtype == torch.float32
    assert not torch.equal(out32.u, out64.u)  # the float32 QP really ran
    torch.testing.assert_close(out32.u, out64.u, atol=1e-4, rtol=1e-4)
    out32.u.sum().backward()  # and is differentiable
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in net32.parameters())
