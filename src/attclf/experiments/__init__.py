"""Experiments that produce a run folder: the CLF-QP demo (``clf_demo``), one drive as a video
(``drive``) and the paper's reproduction (``reproduce``: its config in ``config``, resumable
stages in ``stages``, perception checks in ``perception``)."""

from __future__ import annotations

from attclf.experiments.clf_demo import DemoConfig, run_demo
from attclf.experiments.config import ReproduceConfig
from attclf.experiments.drive import DriveConfig, drive, render_frame
from attclf.experiments.reproduce import reproduce

__all__ = ["DemoConfig", "DriveConfig", "ReproduceConfig", "drive", "render_frame", "reproduce", "run_demo"]
