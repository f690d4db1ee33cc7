from __future__ import annotations

import pytest
import torch

from attclf.policies.backbone import CNNLSTM, PAPER_CHANNELS, BackboneConfig, spatial_softmax


def test_spatial_softmax_finds_a_hot_cell():
    x = torch.zeros(2, 3, 4, 10)
    x[0, 0, 3, 9] = x[0, 1, 0, 0] = x[1, 2, 1, 4] = 50.0  # sharp peaks: the expectation is the cell
    kp = spatial_softmax(x, torch.tensor(1.0))
    assert kp.shape == (2, 6)
    assert kp[0, 0].item() == pytest.approx(1.0, abs=1e-6) and kp[0, 3].item() == pytest.approx(1.0, abs=1e-6)
    assert kp[0, 1].item() == pytest.approx(-1.0, abs=1e-6) and kp[0, 4].item() == pytest.approx(-1.0, abs=1e-6)
    assert kp[1, 2].item() == pytest.approx(-1 + 2 * 4 / 9, abs=1e-6)
    assert kp[1, 5].item() == pytest.approx(-1 + 2 / 3, abs=1e-6)
    # A flat map reads the centre.
    assert torch.allclose(kp[0, 2], torch.tensor(0.0), atol=1e-6) and torch.allclose(kp[0, 5], torch.tensor(0.0), atol=1e-6)


def test_spatial_softmax_of_a_one_wide_axis_reads_zero():
    kp = spatial_softmax(torch.randn(1, 2, 1, 5), torch.tensor(2.0))
    assert torch.equal(kp[:, 2:], torch.zeros(1, 2))


def test_the_keypoint_readout_feeds_the_lstm_and_learns_its_temperature():
    cfg = BackboneConfig(height=32, width=64, readout="keypoints", lstm_hidden=8)
    net = CNNLSTM(cfg)
    assert net.encoder.out_dim == 2 * PAPER_CHANNELS[-1]
    image = torch.randint(0, 255, (2, 3, 3, 32, 64), dtype=torch.uint8)
    feats, _ = net(image)
    assert feats.shape == (2, 3, 8)
    feats.square().sum().backward()
    assert net.encoder.log_alpha.grad is not None and net.encoder.log_alpha.grad.abs() > 0
    # The pool readout has no temperature and its own width.
    pooled = CNNLSTM(BackboneConfig(height=32, width=64, lstm_hidden=8))
    assert not hasattr(pooled.encoder, "log_alpha")
    assert pooled.encoder.out_dim == PAPER_CHANNELS[-1] * 2 * 5


def test_an_unknown_readout_is_an_error():
    with pytest.raises(ValueError, match="readout"):
        BackboneConfig(readout="max")  # type: ignore[arg-type]
