"""Configuration of ``attclf train``: :class:`TrainConfig` and its presets (Sec. 5.2)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from attclf.errors import UserError
from attclf.policies.backbone import BackboneConfig
from attclf.policies.heads import HeadConfig
from attclf.policies.policies import PolicyConfig
from attclf.training.losses import LossConfig
from attclf.training.synthetic import SyntheticConfig


class TrainConfigError(UserError, ValueError):
    """A :class:`TrainConfig` field has a value training cannot use."""


class TrainingError(UserError):
    """A run cannot start or go on: its folder, its data or its numbers are wrong."""


@dataclass(frozen=True)
class TrainConfig:
    """Imitation training of one policy.

    Attributes:
        policy: the network and its QP.
        loss: weights of the loss terms.
        data: dataset folder written by ``attclf generate`` (its demo preset writes
            ``data/demo``), or ``synthetic`` for the built-in synthetic dataset (tests, benchmarks).
        output: run folder (checkpoints, logs).
        seq_len: frames per training window (truncated BPTT length).
        epochs: passes over the training set.
        batch_size: windows per optimizer step.
        lr: Adam learning rate.
        weight_decay: Adam weight decay.
        grad_clip: largest gradient norm (0 = no clipping).
        seed: seed of the initialization and the shuffling.
        threads: torch CPU threads (0 = torch's default; the run's config records the number
            used). Part of the run's identity, so a resume must keep it: the weights of an
            image policy depend on it, because the backward passes of oneDNN's convolution
            (weight and bias gradients) and LSTM, and of torch's native group norm on
            channels-last tensors (input gradient), split their sums by thread.
        device: where the whole training step runs: ``cpu``, ``cuda`` or ``auto`` (CUDA when
            torch sees a GPU); the run's config records the device used.
        amp: the CNN in bfloat16 autocast (CUDA only); the LSTM, heads, QP and losses stay in
            their own precision.
        num_workers: DataLoader worker processes (for a dataset read from disk every epoch).
        data_cache_gb: decode the training and validation windows once into memory when they
            fit in this many GiB (0 = never: read and decompress them every epoch).
        max_batches: optimizer steps per epoch at most (0 = the whole training set).
        val_max_batches: validation batches per epoch at most (0 = all).
        log_every: optimizer steps between step-level log records.
        progress: show tqdm progress bars.
        resume: continue from ``<output>/last.pt`` (it must exist and match this config).
        warmup_steps: Adam steps of a single-frame warm-up of the CNN before the windowed
            training (0 = none): the encoder and a throw-away linear layer regress d and mu
            (L2, in units of the data's spread) from each frame alone, so the vision features
            exist before the LSTM, the Gaussian heads and the sensor inputs can settle on a
            shortcut that ignores them. Image policies only; skipped on resume.
        detach_estimates: the QP of an image CLF policy reads its estimates of d, mu, kappa
            detached, so only the state losses train the estimate heads (they stay calibrated)
            and the QP's gradient trains the attention and u_ref (:mod:`attclf.training.trainee`).
        privileged_epochs: epochs of the privileged curriculum of the image CLF policies: the
            QP reads ``a * true + (1 - a) * estimated`` d, mu, kappa, ``a`` falling linearly
            from 1 at the first epoch to 0 at this one (0 = none). Validation always uses the
            estimates.
        perception: a perception stage's ``perception.pt`` (:mod:`attclf.training.perception`)
            the image policy starts from: its backbone and, where the policy has them, its
            estimate heads (empty: from scratch, the paper's protocol). The warm-up is skipped
            then. Image policies only; ignored on resume (the weights are in ``last.pt``).
        freeze_perception: with ``perception``, what the stage trained stays fixed in the
            policies that estimate the state: the backbone (CNN + LSTM) and the d, mu, kappa
            heads (:func:`attclf.training.perception_init.freeze_perceived`); imitation trains the
            other heads on the stage's features. V-E2E (no estimate heads) trains its backbone
            either way.
        teacher: an att-CLF (state) ``best.pt`` whose attention and u_ref at the true state
            supervise the student's (:mod:`attclf.training.teacher`, the privileged teacher of
            Learning by Cheating); empty: none. att-CLF (image) only; the file must exist when
            training starts and share the student's CLF and vehicle.
        teacher_weight: weight ``w`` of the teacher's terms, ``w * (L_att + L_uref)`` (0 logs
            them without training on them).
        synthetic: the synthetic dataset, when ``data`` is ``synthetic`` (its seq_len, height
            and width are taken from seq_len and the backbone).
    """

    policy: PolicyConfig = field(default_factory=PolicyConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    data: str = "data/demo"
    output: str = "runs/train"
    seq_len: int = 8
    epochs: int = 4
    batch_size: int = 8
    lr: float = 1e-3
    weight_decay: float = 0.0
    grad_clip: float = 10.0
    seed: int = 0
    threads: int = 0
    device: Literal["auto", "cpu", "cuda"] = "auto"
    amp: bool = False
    num_workers: int = 0
    data_cache_gb: float = 4.0
    max_batches: int = 0
    val_max_batches: int = 0
    log_every: int = 10
    progress: bool = True
    resume: bool = False
    warmup_steps: int = 0
    detach_estimates: bool = False
    privileged_epochs: int = 0
    perception: str = ""
    freeze_perception: bool = False
    teacher: str = ""
    teacher_weight: float = 1.0
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)

    def __post_init__(self) -> None:
        for name in ("seq_len", "epochs", "batch_size", "log_every"):
            if getattr(self, name) < 1:
                raise TrainConfigError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)!r}")
        for name in ("threads", "num_workers", "max_batches", "val_max_batches", "warmup_steps",
                     "privileged_epochs"):
            if getattr(self, name) < 0:
                raise TrainConfigError(f"TrainConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        if not (math.isfinite(self.data_cache_gb) and self.data_cache_gb >= 0):
            raise TrainConfigError(f"TrainConfig.data_cache_gb must be finite and >= 0, got {self.data_cache_gb!r}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise TrainConfigError(f"TrainConfig.lr must be positive, got {self.lr!r}")
        if not (self.weight_decay >= 0 and self.grad_clip >= 0):
            raise TrainConfigError(f"TrainConfig needs weight_decay >= 0 and grad_clip >= 0, got "
                             f"{self.weight_decay!r}, {self.grad_clip!r}")
        if not self.data:
            raise TrainConfigError("TrainConfig.data must name a dataset folder or 'synthetic'")
        if self.device not in ("auto", "cpu", "cuda"):
            raise TrainConfigError(f"TrainConfig.device must be auto, cpu or cuda, got {self.device!r}")
        if self.freeze_perception and not self.perception:
            raise TrainConfigError("--freeze-perception true needs --perception (the stage whose weights stay fixed)")
        if self.freeze_perception and self.weight_decay:
            raise TrainConfigError("--freeze-perception true needs --weight-decay 0 (decay would move the frozen weights)")
        if self.teacher and self.policy.kind != "att_clf_image":
            raise TrainConfigError(f"--teacher supervises the attention and u_ref of the image att-CLF: it needs "
                                   f"--policy.kind att_clf_image, got {self.policy.kind!r}")
        if not (math.isfinite(self.teacher_weight) and self.teacher_weight >= 0):
            raise TrainConfigError(f"TrainConfig.teacher_weight must be finite and >= 0, got {self.teacher_weight!r}")


def demo_preset() -> TrainConfig:
    """Each policy on the ~10k-frame demo dataset in a few minutes on a 2-core CPU.

    Departures from the paper's settings, all so that the image policies see the lane in the
    short CPU budget (docs/policies.md, "Known problem"; measured there): the sky above the
    horizon (rows 0-19 of 64) is cropped, like the paper's region of interest; the sensors
    stay out of the estimate heads (``sensors_to_estimates=False``); the state means are fitted
    with L2 in units of the data's spread (``state_mean="l2"``); and 300 single-frame warm-up
    steps train the CNN on d and mu first. Adam runs at the paper's 1e-3: 3e-3 saturates the
    LSTM gates and the estimates go constant.
    """
    policy = PolicyConfig(backbone=BackboneConfig(crop_top=20), heads=HeadConfig(sensors_to_estimates=False))
    return TrainConfig(policy=policy, loss=LossConfig(state_mean="l2"), data="data/demo", output="runs/train-demo",
                       seq_len=8, epochs=6, batch_size=8, lr=1e-3, warmup_steps=300,
                       synthetic=SyntheticConfig(episodes=100, episode_len=100, seq_len=8, window_stride=8))


def paper_preset() -> TrainConfig:
    """The paper's scale: the ~200k-frame dataset of ``attclf generate --preset paper`` at
    200 x 320 (VISTA's frame size after resizing), longer windows, bigger batches, many
    epochs. Hours on a CPU."""
    policy = PolicyConfig(backbone=BackboneConfig(height=200, width=320, crop_top=60))  # sky: rows 0-59
    return TrainConfig(policy=policy, data="data/paper", output="runs/train-paper", seq_len=16, epochs=30,
                       batch_size=32, num_workers=4, log_every=50)


PRESETS = {"demo": demo_preset, "paper": paper_preset}

# Fields that may differ between a run and its resumption without changing its numbers.
RESUME_MAY_CHANGE = {"epochs", "resume", "progress", "output", "data", "num_workers", "log_every",
                     "data_cache_gb", "perception"}
