"""The linear probe of image features: it recovers what the features hold, and no more."""

import numpy as np
import pytest
import torch

from attclf.experiments.perception import linear_probe
from attclf.state import DATASET, ESTIMATE


class _Backbone:
    """Features ``(1, T, 4)``: the image's mean brightness per channel and one constant."""

    def __call__(self, image: torch.Tensor, hidden=None):
        return torch.cat((image.float().mean((-1, -2)), torch.ones(*image.shape[:2], 1)), -1), None


class _Net:
    backbone = _Backbone()


def _windows(seed: int, n: int = 60, T: int = 4) -> list[dict]:
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n):
        state = torch.zeros(T, len(DATASET.names))
        est = torch.rand(T, 3, generator=g) * torch.tensor([1.0, 0.2, 0.05]) - torch.tensor([0.5, 0.1, 0.025])
        state[:, DATASET.take(ESTIMATE)] = est
        # Channel 0 shows d, channel 1 mu; kappa is nowhere in the image.
        level = torch.stack((128 + 200 * est[:, 0], 128 + 500 * est[:, 1], torch.full((T,), 50.0)), -1)
        out.append({"image": level.round().to(torch.uint8)[:, :, None, None].expand(T, 3, 2, 2), "state": state})
    return out


def test_probe_recovers_what_the_features_hold_and_nothing_else():
    q = linear_probe(_Net(), _windows(0), _windows(1))
    assert q["d"]["corr"] > 0.999 and q["d"]["rmse"] < 0.01 * q["d"]["std"] + 0.003
    assert q["mu"]["corr"] > 0.99 and q["mu"]["rmse"] < 0.002
    assert abs(q["kappa"]["corr"]) < 0.3 and q["kappa"]["rmse"] == pytest.approx(q["kappa"]["std"], rel=0.15)
    assert set(q) == set(ESTIMATE.names) and all(set(v) == {"corr", "rmse", "std"} for v in q.values())
    assert np.isfinite([v["rmse"] for v in q.values()]).all()
