"""Fixtures and helpers shared by the evaluation tests."""

from __future__ import annotations

import pytest
import torch

from attclf.evaluation import EvaluateConfig, evaluate
from attclf.policies import BackboneConfig, PolicyConfig, build_policy
from attclf.policies.checkpoint import save_checkpoint

TIMING = ("inference_ms_median", "inference_ms_p95")
# A small CNN+LSTM at the camera's size: the runners' arithmetic is what is compared, not the net.
SMALL = BackboneConfig(channels=(8, 8, 8, 8, 8), groups=4, lstm_hidden=16)
IMAGE = {"v_e2e": "v-e2e", "e2e_clf": "e2e-clf", "e2e_clf_uref": "e2e-clf-uref", "att_clf_image": "att-clf-image",
         "att_clf_cbf_image": "att-clf-cbf-image"}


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
    from attclf.policies import HeadConfig
    from attclf.training.perception import PerceptionConfig, estimator, save_perception

    cfg = PerceptionConfig(policy=PolicyConfig(kind="att_clf_image", backbone=SMALL,
                                               heads=HeadConfig(sensors_to_estimates=False)),
                           frames="frames", data="data", seed=0)
    path = tmp_path_factory.mktemp("perception") / "perception.pt"
    save_perception(path, estimator(cfg), cfg)
    return path


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """Untrained small image policies, ``{kind: path}`` (weights drawn with seed 1)."""
    root = tmp_path_factory.mktemp("small")
    paths = {}
    for kind in IMAGE:
        torch.manual_seed(1)
        paths[kind] = root / f"{kind}.pt"
        save_checkpoint(paths[kind], build_policy(PolicyConfig(kind=kind, backbone=SMALL)))
    return paths


def both(specs, suite, record=0, **kw):
    """``(per-episode, lockstep)`` results of ``specs`` on ``suite``."""
    run = lambda r: evaluate(specs, suite, EvaluateConfig(output="", workers=1, progress=False,  # noqa: E731
                                                          record_episodes=record, runner=r, **kw))
    return run("episode"), run("lockstep")


def strip(results):
    """The controllers' results without wall times (the runners time different things)."""
    out = {}
    for name, c in results["controllers"].items():
        c = {k: v for k, v in c.items() if k not in TIMING}
        out[name] = c
    return out


def records(results, name):
    return results["controllers"][name]
