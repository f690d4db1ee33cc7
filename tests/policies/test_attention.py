"""Tests for the attention of the att-CLF policies: the band parametrisation of k1, k2, c1
(attclf.policies.heads.band) and the attention profile (attclf.policies.attention)."""

import math

import numpy as np
import pytest
import torch

from attclf.policies import BackboneConfig, HeadOutputs, PolicyConfig, build_policy
from attclf.policies.attention import attention_profile, plot_attention_profile
from attclf.policies.heads import band
from attclf.state import DATASET


@pytest.mark.parametrize("ratio", [1.5, 3.0, 10.0])
def test_band_limits_and_centre(ratio):
    nominal = torch.tensor([[0.5], [0.1], [0.3]], dtype=torch.float64)
    raw = torch.linspace(-40, 40, 801, dtype=torch.float64).expand(3, -1).unsqueeze(-1)
    k = band(raw, nominal, ratio)
    assert k.shape == (3, 801)
    lo, hi = nominal / ratio * (1 - 1e-12), nominal * ratio * (1 + 1e-12)  # the edges up to rounding of exp
    assert ((k >= lo) & (k <= hi)).all()
    torch.testing.assert_close(k[:, 0], nominal[:, 0] / ratio, rtol=1e-12, atol=0)
    torch.testing.assert_close(k[:, -1], nominal[:, 0] * ratio, rtol=1e-12, atol=0)
    assert torch.equal(band(torch.zeros(3, 1, 1, dtype=torch.float64), nominal, ratio), nominal)  # exactly nominal at 0
    # Symmetric in log space: raw and -raw move k by the same factor.
    torch.testing.assert_close(k * k.flip(-1), nominal**2 * torch.ones_like(k), rtol=1e-12, atol=0)


def test_band_gradient_near_and_at_saturation():
    ratio, nominal = 3.0, 0.5
    raw = torch.tensor([-30.0, -3.0, -1.0, 0.0, 1.0, 3.0, 30.0], dtype=torch.float64, requires_grad=True)
    k = band(raw.unsqueeze(-1), nominal, ratio)
    (g,) = torch.autograd.grad(k.sum(), raw)
    t = torch.tanh(raw.detach())
    torch.testing.assert_close(g, k.detach() * math.log(ratio) * (1 - t**2), rtol=1e-12, atol=0)
    assert torch.isfinite(g).all() and (g >= 0).all()
    inside = raw.detach().abs() <= 3
    assert (g[inside] > 1e-3).all()  # below saturation the band still passes a gradient
    assert g[3] == nominal * math.log(ratio)  # the steepest point is the centre


def test_band_in_float32_saturates_without_nan():
    raw = torch.tensor([[-1e4], [1e4], [float("-inf")], [float("inf")]])
    k = band(raw, 0.5, 3.0)
    torch.testing.assert_close(k, torch.tensor([0.5 / 3, 1.5, 0.5 / 3, 1.5]))


def _frames(n_windows: int = 6, T: int = 5, seed: int = 0) -> list[dict]:
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n_windows):
        state = torch.zeros(T, len(DATASET))
        state[:, DATASET.index("d")] = 3 * torch.rand(T, generator=g) - 1.5
        state[:, DATASET.index("v")] = 8.0
        valid = torch.rand(T, generator=g) > 0.2
        out.append({"state": state, "valid": valid})
    return out


def test_attention_profile_bins_the_frames_attention_by_abs_d():
    """A network whose attention is a known function of d: the profile must put every valid
    frame's value next to its own d and average each |d| bin to the hand-computed mean."""
    net = build_policy(PolicyConfig(kind="att_clf_state", backbone=BackboneConfig(height=16, width=32)))

    def heads(inputs, hidden=None):
        d = inputs.state[..., 0]
        return HeadOutputs(v=inputs.sensors[..., 0], delta=inputs.sensors[..., 1], k1=1 + d.abs(), k2=2 - d.abs(),
                           c1=0.3 + 0 * d), None

    net.heads = heads
    data = _frames()
    prof = attention_profile(net, data, bins=4, batch_size=4)
    d_all = np.concatenate([f["state"][f["valid"], DATASET.index("d")].numpy() for f in data])
    np.testing.assert_array_equal(np.sort(prof.d), np.sort(d_all))
    np.testing.assert_allclose(prof.values["k1"], 1 + np.abs(prof.d), rtol=1e-6)
    np.testing.assert_allclose(prof.values["k2"], 2 - np.abs(prof.d), rtol=1e-6)
    edges = np.linspace(0.0, float(np.abs(d_all).max()) + 1e-9, 5)
    for b in range(4):
        sel = (np.abs(d_all) >= edges[b]) & ((np.abs(d_all) < edges[b + 1]) | (b == 3))  # the last bin is closed
        assert prof.bin_count[b] == sel.sum()
        if sel.any():
            np.testing.assert_allclose(prof.bin_mean["k1"][b], 1 + np.abs(d_all[sel]).mean(), rtol=1e-6)
    assert prof.summary()["count"] == prof.bin_count.tolist()


def test_attention_profile_plot_and_errors(tmp_path):
    torch.manual_seed(0)
    net = build_policy(PolicyConfig(kind="att_clf_state", backbone=BackboneConfig(height=16, width=32)))
    prof = attention_profile(net, _frames(), bins=3)
    # Untrained: the attention heads start at the nominal gains on every frame.
    np.testing.assert_array_equal(prof.values["k1"], np.full(prof.d.size, np.float32(net.config.clf.k1)))
    plot_attention_profile(prof, tmp_path / "att.png")
    assert (tmp_path / "att.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="no attention"):
        attention_profile(build_policy(PolicyConfig(kind="v_e2e", backbone=BackboneConfig(height=16, width=32))), _frames())
    empty = [{"state": f["state"], "valid": torch.zeros_like(f["valid"])} for f in _frames(2)]
    with pytest.raises(ValueError, match="no valid frames"):
        attention_profile(net, empty)


def test_format_1_checkpoints_load_with_the_floor_attention(tmp_path):
    """A checkpoint of the floor parametrisation (format 1: no heads.attention field) loads
    with heads.attention = "floor" and drives exactly as the saved network did."""
    from attclf.policies import HeadConfig
    from attclf.policies.checkpoint import CheckpointError, load_net, save_checkpoint

    torch.manual_seed(0)
    cfg = PolicyConfig(kind="att_clf_state", heads=HeadConfig(attention="floor", attention_floor=0.05))
    net = build_policy(cfg)
    with torch.no_grad():
        net.mlp.weights[-1].normal_()
    path = tmp_path / "format1.pt"
    save_checkpoint(path, net)
    ckpt = torch.load(path, weights_only=True)
    ckpt["format_version"] = 1
    for name in ("attention", "attention_ratio"):
        del ckpt["policy_config"]["heads"][name]
    torch.save(ckpt, path)
    loaded = load_net(path)
    assert loaded.config.heads.attention == "floor" and loaded.config.heads.attention_floor == 0.05
    state = torch.zeros(2, 3, len(DATASET))
    state[..., DATASET.index("d")], state[..., DATASET.index("v")] = 0.4, 8.0
    from attclf.policies import policy_inputs

    inputs = policy_inputs("att_clf_state", state, None)
    with torch.no_grad():
        h0, h1 = net.heads(inputs)[0], loaded.heads(inputs)[0]
    assert torch.equal(h0.k1, h1.k1) and (h1.k1 > 0.05).all() and not torch.equal(h1.k1, h1.k2)
    ckpt["format_version"] = 0
    torch.save(ckpt, path)
    with pytest.raises(CheckpointError, match="format version 0"):
        load_net(path)
