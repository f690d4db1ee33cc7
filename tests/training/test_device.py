"""The device option: CPU everywhere, CUDA where torch sees a GPU (those tests skip otherwise)."""

from __future__ import annotations

import json

import pytest
import torch

from attclf.policies import BackboneConfig, PolicyConfig, build_policy, policy_inputs
from attclf.policies.checkpoint import CheckpointError, load_checkpoint, load_net
from attclf.training import TrainConfig, fit
from attclf.training.config import TrainConfigError
from attclf.training.synthetic import SyntheticConfig, synthetic_splits

H, W = 16, 32
SYN = SyntheticConfig(episodes=5, episode_len=16, seq_len=4, window_stride=4, height=H, width=W)
cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


@pytest.fixture(scope="module")
def data():
    return synthetic_splits(SYN, val_episodes=2)


def cfg(tmp_path, kind="att_clf_image", **kw) -> TrainConfig:
    base = dict(policy=PolicyConfig(kind=kind, backbone=BackboneConfig(height=H, width=W)), seq_len=4, epochs=1,
                batch_size=4, output=str(tmp_path / kind), progress=False, synthetic=SYN, max_batches=2,
                val_max_batches=1, threads=1, warmup_steps=2)
    return TrainConfig(**{**base, **kw})


def test_auto_device_is_resolved_and_recorded(tmp_path, data):
    fit(cfg(tmp_path, "att_clf_state"), *data)
    stored = json.loads((tmp_path / "att_clf_state" / "config.json").read_text())
    assert stored["device"] == ("cuda" if torch.cuda.is_available() else "cpu")
    assert load_checkpoint(tmp_path / "att_clf_state" / "last.pt")["train_config"]["device"] == stored["device"]
    with pytest.raises(TrainConfigError, match="device must be"):
        cfg(tmp_path, device="tpu")


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error on a machine without CUDA")
def test_cuda_and_amp_without_a_gpu_are_clear_errors(tmp_path, data):
    with pytest.raises(TrainConfigError, match="no CUDA GPU"):
        fit(cfg(tmp_path, device="cuda"), *data)
    with pytest.raises(TrainConfigError, match="amp true needs the CUDA device"):
        fit(cfg(tmp_path, device="auto", amp=True), *data)
    assert not (tmp_path / "att_clf_image").exists()


@cuda
@pytest.mark.parametrize("kind", ["v_e2e", "e2e_clf", "att_clf_image", "att_clf_state"])
def test_training_runs_on_cuda_and_loads_on_either_device(tmp_path, data, kind):
    res = fit(cfg(tmp_path, kind, device="cuda"), *data)
    assert all(p.device.type == "cuda" for p in res.net.parameters())
    path = tmp_path / kind / "last.pt"
    ckpt = load_checkpoint(path)
    assert all(t.device.type == "cpu" for t in ckpt["model"].values())
    b = torch.utils.data.default_collate([data[1][i] for i in range(2)])
    outs = {}
    for device in ("cpu", "cuda"):
        net = load_net(path, device=device)
        inputs = policy_inputs(net.kind, b["state"].to(device), b["image"].to(device))
        with torch.no_grad():
            outs[device] = net(inputs).u.cpu()
    torch.testing.assert_close(outs["cpu"], outs["cuda"], rtol=1e-4, atol=1e-4)
    with pytest.raises(CheckpointError, match="device"):
        fit(cfg(tmp_path, kind, device="cpu", epochs=2, resume=True), *data)
    resumed = fit(cfg(tmp_path, kind, device="cuda", epochs=2, resume=True), *data)
    assert len(resumed.history) == 2


@cuda
def test_amp_runs_the_cnn_in_bfloat16(tmp_path, data):
    plain = fit(cfg(tmp_path / "fp32", device="cuda"), *data)
    amp = fit(cfg(tmp_path / "amp", device="cuda", amp=True), *data)
    assert amp.net.backbone.encoder.autocast_dtype == torch.bfloat16
    assert all(torch.isfinite(p).all() for p in amp.net.parameters())
    a, b = plain.net.state_dict(), amp.net.state_dict()
    assert any(not torch.equal(a[k], b[k]) for k in a if k.startswith("backbone.encoder."))
    feats = amp.net.backbone.encoder(torch.zeros(2, 3, H, W, dtype=torch.uint8, device="cuda"))
    assert feats.dtype == torch.float32


def test_checkpoint_tensors_are_saved_on_the_cpu(tmp_path):
    torch.manual_seed(0)
    net = build_policy(PolicyConfig(kind="att_clf_state"))
    from attclf.policies.checkpoint import save_checkpoint

    opt = torch.optim.Adam(net.parameters())
    net(policy_inputs(net.kind, torch.zeros(1, 2, 6), None)).u.sum().backward()
    opt.step()
    save_checkpoint(tmp_path / "c.pt", net, opt)
    raw = torch.load(tmp_path / "c.pt", weights_only=True)
    state = [t for s in raw["optimizer"]["state"].values() for t in s.values()]
    assert all(t.device.type == "cpu" for t in [*raw["model"].values(), *state])
    assert next(load_net(tmp_path / "c.pt", device="cpu").parameters()).device.type == "cpu"
