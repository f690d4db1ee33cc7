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
    for kind in ("att_clf_state", "att_clf_image", "e2e_clf"):
        torch.manual_seed(0)
        paths[kind] = root / f"{kind}.pt"
        save_checkpoint(paths[kind], build_policy(PolicyConfig(kind=kind)))
    return paths
