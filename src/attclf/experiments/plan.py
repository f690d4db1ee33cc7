"""The configs of an ``attclf reproduce`` run, built (and so validated) before anything is written.

Everything a run will do follows from its :class:`~attclf.experiments.config.ReproduceConfig`:
the data and perception-frame configs, one training config per (policy kind, seed) with the
perception stage and the privileged teacher wired in, the held-out suites and the controller
specs of every seed. :func:`make_plan` builds them all; the stages in
:mod:`attclf.experiments.reproduce` run them.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from attclf.experiments.config import (
    GLARE_METHODS,
    OBSTACLE_METHODS,
    PERCEPTION_STEPS,
    PERCEPTION_TRIES,
    PRETRAINED_EPOCHS,
    TEACHER_WEIGHT,
    ReproduceConfig,
)
from attclf.methods import (
    IMAGE_KINDS,
    LEARNED_NAMES,
    OBSTACLE_KINDS,
    policy_kind,
    seeded,
    split_name,
)

__all__ = ["Plan", "controller_specs", "data_config", "make_plan", "perception_checkpoint", "perception_config",
           "perception_data_config", "perception_dir", "perception_plan", "perception_threads", "suite_config",
           "train_config", "train_config_base", "train_dir", "with_perception", "with_teacher"]


def train_dir(cfg: ReproduceConfig, kind: str | None, k: int = 0) -> Path:
    """The training folder of policy ``kind`` with the k-th seed (None: a method that is not
    learned, which has none)."""
    if kind is None:
        raise ValueError("nmpc and clf are not trained: they have no training folder")
    return cfg.run_dir / "train" / seeded(kind, k)


def data_config(cfg: ReproduceConfig):
    from attclf.data import PRESETS

    gen_cfg = replace(PRESETS[cfg.base_preset](), output=str(cfg.run_dir / "data"), workers=max(cfg.workers, 1),
                      backend=cfg.backend, address=cfg.address)
    if cfg.preset == "tiny":  # the evaluation's camera: policies see the same frames in both
        gen_cfg = replace(gen_cfg, height=64, width=160, episodes=8, split=(0.5, 0.25, 0.25),
                          progress=False)
    return replace(gen_cfg, obstacles=True) if cfg.obstacles else gen_cfg


def train_config(cfg: ReproduceConfig, kind: str, k: int = 0):
    base = train_config_base(cfg)
    out = train_dir(cfg, kind, k)
    # One thread per training: the thread count is part of a run's identity (it changes the
    # weights), and the workers train several policies side by side instead.
    t = replace(base, policy=replace(base.policy, kind=kind), data=str(cfg.run_dir / "data"), output=str(out),
                seed=cfg.seed + k, resume=(out / "last.pt").exists(), device=cfg.device, threads=1)
    t = with_teacher(cfg, with_perception(cfg, t, kind, k), kind, k)
    return replace(t, epochs=cfg.train_epochs) if cfg.train_epochs else t


def suite_config(cfg: ReproduceConfig, scenario: str):
    from attclf.evaluation import SuiteConfig

    return SuiteConfig(episodes=cfg.suite_episodes, steps=cfg.suite_steps, scenario=scenario)


def controller_specs(cfg: ReproduceConfig, methods: tuple[str, ...]) -> list:
    """The specs of ``methods`` for every training seed: a learned method ``m`` is evaluated as
    ``m`` (seed 0) and ``m@k`` (seed k), each with its own checkpoint; variants (``+up``) share
    their base's (``+up``, ``+oracle``: on every seed, so each pairs with its base seed by seed);
    ``+perception`` runs on the perception stage of the same seed."""
    from attclf.evaluation import parse_controllers

    learned = sorted({split_name(m)[0] for m in methods} & set(LEARNED_NAMES))
    modular = any(split_name(m)[1] == "perception" for m in methods)
    first = parse_controllers(list(methods), [f"{b}={train_dir(cfg, policy_kind(b)) / 'best.pt'}" for b in learned],
                              uncertainty_samples=cfg.uncertainty_samples,
                              perception=str(perception_checkpoint(cfg)) if modular else None)
    return first + [replace(s, name=seeded(s.name, k), checkpoint=str(train_dir(cfg, s.kind, k) / "best.pt"),
                            perception=None if s.perception is None else str(perception_checkpoint(cfg, k)))
                    for k in range(1, cfg.n_seeds) for s in first if s.checkpoint]


@dataclass(frozen=True)
class Plan:
    """Every sub-config of a run, built (and so validated) before anything is written."""

    data: object
    train: dict[tuple[str, int], object]
    suites: dict[str, object]
    specs: dict[str, list]
    perception: dict[int, object] = field(default_factory=dict)


def make_plan(cfg: ReproduceConfig) -> Plan:
    from attclf.evaluation.runner import resolve_device

    resolve_device(cfg.device)  # --device cuda without a GPU fails here, before any stage
    scenarios = {"obstacles": OBSTACLE_METHODS} if cfg.obstacles else {"normal": cfg.normal_methods,
                                                                       "sun-glare": GLARE_METHODS}
    return Plan(data=data_config(cfg),
                train={(kind, k): train_config(cfg, kind, k) for k in range(cfg.n_seeds) for kind in cfg.kinds},
                suites={s: suite_config(cfg, s) for s in scenarios},
                specs={s: controller_specs(cfg, methods) for s, methods in scenarios.items()},
                perception=perception_plan(cfg))


# ------------------------------------------------------------------ the perception stage and the teacher


def perception_dir(cfg: ReproduceConfig, k: int = 0) -> Path:
    """The folder of the perception stage of the k-th training seed."""
    return cfg.run_dir / "train" / seeded("perception", k)


def perception_checkpoint(cfg: ReproduceConfig, k: int = 0) -> Path:
    """The ``perception.pt`` of the k-th seed's perception stage."""
    return perception_dir(cfg, k) / "perception.pt"


def perception_data_config(cfg: ReproduceConfig):
    """The perception frames of the run (the preset's, at the driving data's camera)."""
    from attclf.data.config import PERCEPTION_PRESETS

    gen = data_config(cfg)
    p = replace(PERCEPTION_PRESETS[cfg.base_preset](), output=str(cfg.run_dir / "perception-frames"),
                workers=max(cfg.workers, 1), backend=cfg.backend, address=cfg.address, height=gen.height,
                width=gen.width, progress=False)
    if cfg.preset == "tiny":
        p = replace(p, roads=8, frames_per_road=6, roads_per_chunk=4, split=(0.5, 0.5, 0.0))
    return p


def perception_config(cfg: ReproduceConfig, k: int = 0, threads: int = 1):
    """The perception stage of the k-th seed: the image policies' backbone and heads config,
    trained on ``threads`` torch threads, with the preset's :data:`PERCEPTION_TRIES` and
    :data:`PERCEPTION_STEPS`."""
    from attclf.training.perception import PRESETS as PERCEPTION

    policy = train_config_base(cfg).policy
    restarts, accept_d = PERCEPTION_TRIES[cfg.preset]
    steps = {"steps": PERCEPTION_STEPS[cfg.preset]} if cfg.preset in PERCEPTION_STEPS else {}
    return PERCEPTION[cfg.base_preset](policy, frames=str(cfg.run_dir / "perception-frames"),
                                       data=str(cfg.run_dir / "data"), output=str(perception_dir(cfg, k)),
                                       seed=cfg.seed + k, threads=threads, restarts=restarts, accept_d=accept_d,
                                       **steps)


def perception_threads(workers: int, stages: int) -> int:
    """Torch threads of each of ``stages`` perception stages run on ``workers`` processes.

    A stage trains for minutes, the state policies beside it for seconds: the cores that fewer
    stages than workers would leave idle (the demo's one stage on two workers) go to the stages
    as intra-op threads (about 1.5x a stage's wall at two threads, docs/policies.md); with as many
    stages as workers or more, one thread each."""
    if workers <= 1 or stages <= 0:
        return 1
    return max(1, workers // stages)


def perception_plan(cfg: ReproduceConfig) -> dict[int, object]:
    if cfg.perception == "none":
        return {}
    perception_data_config(cfg)
    return {k: perception_config(cfg, k) for k in range(cfg.n_seeds)}


def train_config_base(cfg: ReproduceConfig):
    """The training preset of the run, before the per-policy fields."""
    from attclf.training import PRESETS

    if cfg.preset == "tiny":  # two optimizer steps
        return replace(PRESETS["demo"](), epochs=1, max_batches=2, seq_len=4, batch_size=2, warmup_steps=2,
                       progress=False)
    return PRESETS[cfg.base_preset]()


def with_perception(cfg: ReproduceConfig, t, kind: str, k: int):
    """Training config ``t`` of image policy ``kind`` started from its seed's perception stage
    (and trained for the preset's :data:`PRETRAINED_EPOCHS`); ``t`` itself otherwise.

    The stage's backbone and estimate heads stay fixed (``freeze_perception``: imitation on the
    expert windows alone made a stage's test RMSE d coarser, 0.075 -> 0.092 m; docs/policies.md)
    and the QP reads the estimates detached (``detach_estimates``), so the control loss trains
    the attention and u_ref. A barrier policy's backbone keeps training: its obstacle heads
    must learn to see what the stage's frames never show."""
    if cfg.perception == "none" or kind not in IMAGE_KINDS:
        return t
    return replace(t, perception=str(perception_checkpoint(cfg, k)), warmup_steps=0,
                   epochs=PRETRAINED_EPOCHS[cfg.preset], detach_estimates=True,
                   freeze_perception=kind not in OBSTACLE_KINDS)


def with_teacher(cfg: ReproduceConfig, t, kind: str, k: int):
    """Training config ``t`` of the image att-CLF of seed k with that seed's att-CLF (state)
    ``best.pt`` as its privileged teacher (``cfg.teacher``); ``t`` itself otherwise."""
    if not cfg.teacher or kind != "att_clf_image":
        return t
    return replace(t, teacher=str(train_dir(cfg, "att_clf_state", k) / "best.pt"), teacher_weight=TEACHER_WEIGHT)
