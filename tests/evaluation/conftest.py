"""Fixtures shared by the evaluation tests."""

from __future__ import annotations

import pytest
import torch

from attclf.policies import PolicyConfig, build_policy
from attclf.policies.checkpoint import save_checkpoint


@pytest.fixture(scope="session")
def checkpoints(tmp_path_factory):
    """Untrained checkpoints (weights drawn with seed 0) of the policy kinds the tests drive:
    ``{kind: path}``."""
    root = tmp_path_factory.mktemp("ckpt")
    paths = {}
    for kind in ("att_clf_state", "att_clf_image", "e2e_clf", "att_clf_cbf_state"):
        torch.manual_seed(0)
        paths[kind] = root / f"{kind}.pt"
        save_checkpoint(paths[kind], build_policy(PolicyConfig(kind=kind)))
    return paths


@pytest.fixture(scope="session")
def perception(tmp_path_factory):
    """An untrained perception stage's ``perception.pt`` (a small CNN+LSTM at the camera's size,
    weights drawn with seed 0), as :func:`attclf.training.perception.save_perception` writes it."""
    from attclf.policies import BackboneConfig, HeadConfig
    from attclf.training.perception import PerceptionConfig, estimator, save_perception

    small = BackboneConfig(channels=(8, 8, 8, 8, 8), groups=4, lstm_hidden=16)
    cfg = PerceptionConfig(policy=PolicyConfig(kind="att_clf_image", backbone=small,
                                               heads=HeadConfig(sensors_to_estimates=False)),
                           frames="frames", data="data", seed=0)
    path = tmp_path_factory.mktemp("perception") / "perception.pt"
    save_perception(path, estimator(cfg), cfg)
    return path
