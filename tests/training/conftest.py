"""Shared fixtures of the training tests: a tiny perception-frames folder and its policy config."""

from __future__ import annotations

import dataclasses

import pytest

from attclf.data.config import perception_tiny_preset
from attclf.data.perception import generate_perception
from attclf.policies.backbone import BackboneConfig
from attclf.policies.heads import HeadConfig
from attclf.policies.policies import PolicyConfig

POLICY = PolicyConfig(backbone=BackboneConfig(height=16, width=32, lstm_hidden=16),
                      heads=HeadConfig(sensors_to_estimates=False, hidden=(8, 8)))


@pytest.fixture(scope="module")
def frames(tmp_path_factory) -> str:
    cfg = dataclasses.replace(perception_tiny_preset(), output=str(tmp_path_factory.mktemp("p") / "frames"),
                              roads=4, frames_per_road=16, split=(0.5, 0.5, 0.0), seed=500_004)
    generate_perception(cfg)
    return cfg.output
