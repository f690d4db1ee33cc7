"""The configuration of ``attclf reproduce``: presets, policy seeds, the methods it evaluates."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from attclf.evaluation.controllers import MAX_UP_SAMPLES as MAX_UNCERTAINTY_SAMPLES
from attclf.methods import POLICY_KINDS, controller_name
from attclf.workers import BACKENDS, Backend

# The policies a run trains, in the paper's order (attclf.methods).
KINDS = POLICY_KINDS
# The oracle rows cost only evaluation: they drive the checkpoints of their base policies.
NORMAL_METHODS = ("nmpc", "clf", "att-clf-state", "v-e2e", "e2e-clf", "e2e-clf-uref", "att-clf-image",
                  "att-clf-image+up", "e2e-clf+oracle", "e2e-clf-uref+oracle", "att-clf-image+oracle")
# The modular row, on the normal suite of runs with a perception stage: each seed's perception
# stage's camera estimates into that seed's att-CLF (state); it costs only evaluation as well.
PERCEPTION_METHODS = ("att-clf-state+perception",)
GLARE_METHODS = ("v-e2e", "att-clf-image", "att-clf-image+up")
# The obstacle preset's policies, trained on the obstacle dataset (V-E2E is the same network as
# the lane-keeping one, imitating the avoiding expert).
OBSTACLE_PRESET_KINDS = ("att_clf_cbf_state", "v_e2e", "att_clf_cbf_image")
# The obstacle suite's rows: the avoiding expert, lane keeping alone, the classical barrier, the
# learned ones, and the image barrier policy with the true state and obstacles in its QP (its
# oracle probe, on every seed: what its perception costs; it costs only evaluation).
OBSTACLE_METHODS = ("nmpc", "clf", "cbf-clf", *(controller_name(k) for k in OBSTACLE_PRESET_KINDS),
                    "att-clf-cbf-image+oracle")
PRESETS = ("demo", "paper", "tiny", "study", "obstacles")
# Per preset: held-out episodes per method and scenario, training seeds per learned policy.
SUITE_EPISODES = {"demo": 10, "paper": 100, "tiny": 2, "study": 100, "obstacles": 50}
# Per preset: steps per held-out episode when --steps is not given.
PRESET_STEPS = {"demo": 300, "paper": 300, "tiny": 20, "study": 300, "obstacles": 300}
PRESET_SEEDS = {"demo": 1, "paper": 1, "tiny": 1, "study": 5, "obstacles": 3}
# How the image policies start: from a perception stage of their seed, or from scratch (the paper).
PERCEPTION_MODES = ("pretrained", "none")
# Imitation epochs of the image policies that start from a perception stage (the preset's
# training epochs otherwise): their encoder already sees the lane.
PRETRAINED_EPOCHS = {"demo": 4, "paper": 30, "tiny": 1, "study": 4, "obstacles": 4}
# Per preset: networks a perception stage may train, and the validation RMSE of d [m] that ends
# its tries early (attclf.training.perception.PerceptionConfig.restarts, accept_d; 0.05 m is the
# perception target). With 8,000-step stages the first networks of the study's five seeds
# missed it by far on two seeds (0.077, 0.104 m); at the study's 14,000 steps all five met it
# (0.027-0.042 m), so the tries guard against a weak network; the demo's one stage keeps one
# try to stay within its 12 minutes.
PERCEPTION_TRIES = {"demo": (1, 0.0), "paper": (1, 0.0), "tiny": (1, 0.0), "study": (3, 0.05), "obstacles": (1, 0.0)}
# Stage steps of a preset that trains longer than its stage preset
# (attclf.training.perception.PRESETS; the demo's 10,000): the study, which has no 12-minute
# budget, 14,000 (at 16,000 the two seeds whose 8,000-step networks were weak read d at 0.030 m on
# the validation split, at 10,000 0.042-0.051 m; docs/policies.md, "Results of the study preset").
PERCEPTION_STEPS = {"study": 14_000}
# Weight w of the privileged teacher's terms, w * (L_att + L_uref) (attclf.training.teacher), in
# the image att-CLF's training of a run with ``teacher=True``.
TEACHER_WEIGHT = 1.0
# Fields that may differ between a run and its resumption without changing any number it reports.
# ``device`` among them: the training and evaluation stages check the device they resolve
# against their own records (a training folder's config; CUDA episodes carry their own resume key).
RESUME_MAY_CHANGE = frozenset({"output", "workers", "backend", "address", "device"})
# What a run recorded before the field existed did, where that differs from the field's default:
# the image att-CLF of such a run trained without a teacher.
BEFORE_FIELD = {"teacher": False}


@dataclass(frozen=True)
class ReproduceConfig:
    """One reproduction of the paper's results on our simulator.

    Attributes:
        preset: ``demo`` (one seed, 10 held-out episodes), ``study`` (the demo's data and
            training, 5 seeds of every learned policy, 100 held-out episodes; docs/report.md),
            ``paper`` (the paper's scale), ``obstacles`` (beyond the paper: the demo's data
            generation on obstacle roads, :data:`OBSTACLE_PRESET_KINDS` trained on it with 3 seeds,
            the obstacle suite with 50 episodes; docs/presets.md) or ``tiny`` (a smoke run of
            every stage; tests).
        output: run folder (default ``runs/<preset>``).
        episodes: held-out evaluation episodes per method and scenario (0: the preset's).
        steps: steps per evaluation episode (None: the preset's, 20 for ``tiny``, else 300);
            the effective number is what the config holds and the run folder records.
        workers: worker processes for data generation and evaluation.
        backend: where data generation and evaluation run their tasks: ``local`` (a process
            pool of ``workers``) or ``ray``.
        address: an existing Ray cluster (``backend="ray"``); empty: a local one.
        device: where training and the learned controllers' evaluation run: ``cpu``, ``cuda``
            or ``auto`` (CUDA when torch sees a GPU).
        eval_runner: ``lockstep`` (episodes side by side) or ``episode`` (one at a time, the
            reference); see :class:`attclf.evaluation.EvaluateConfig`.
        uncertainty_samples: state samples of uncertainty propagation (the ``+up`` method).
        train_epochs: training epochs per policy (0: the preset's).
        drive_steps: steps of each saved drive video (0: no videos).
        seed: seed of the first training run of each policy; the k-th uses ``seed + k``.
        seeds: training seeds per learned policy (0: the preset's).
        perception: ``pretrained``: one perception stage per training seed
            (:mod:`attclf.training.perception`, on perception frames rendered without the
            expert plus the expert frames) initialises every image policy of that seed, V-E2E
            included; ``none``: every policy from scratch, the paper's protocol.
        teacher: train the image att-CLF of seed k with that seed's att-CLF (state) ``best.pt``
            as its privileged teacher (:mod:`attclf.training.teacher`, weight
            :data:`TEACHER_WEIGHT`); the state trainings run before the image ones. False: the
            ablation without it. The other policies are the same either way.
    """

    preset: Literal["demo", "paper", "tiny", "study", "obstacles"] = "demo"
    output: str = ""
    episodes: int = 0
    steps: int | None = None
    workers: int = 2
    backend: Backend = "local"
    address: str = ""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    eval_runner: Literal["lockstep", "episode"] = "lockstep"
    uncertainty_samples: int = 50
    train_epochs: int = 0
    drive_steps: int = 150
    seed: int = 0
    seeds: int = 0
    perception: Literal["pretrained", "none"] = "pretrained"
    teacher: bool = True

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise ValueError(f"ReproduceConfig.preset must be one of {', '.join(PRESETS)}, got {self.preset!r}")
        for name in ("episodes", "train_epochs", "drive_steps", "seeds", "workers"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 0):
                raise ValueError(f"ReproduceConfig.{name} must be an int >= 0, got {getattr(self, name)!r}")
        if self.steps is None:  # recorded as the number that runs, so a resume compares like with like
            object.__setattr__(self, "steps", PRESET_STEPS[self.preset])
        if not (isinstance(self.steps, int) and self.steps >= 1):
            raise ValueError(f"ReproduceConfig.steps must be an int >= 1, got {self.steps!r}")
        if not (isinstance(self.uncertainty_samples, int)
                and 2 <= self.uncertainty_samples <= MAX_UNCERTAINTY_SAMPLES):
            raise ValueError(f"ReproduceConfig.uncertainty_samples must be an int in [2, {MAX_UNCERTAINTY_SAMPLES}], "
                             f"got {self.uncertainty_samples!r}")
        if self.backend not in BACKENDS:
            raise ValueError(f"ReproduceConfig.backend must be one of {', '.join(BACKENDS)}, got {self.backend!r}")
        if self.address and self.backend != "ray":
            raise ValueError(f"ReproduceConfig: --address {self.address!r} needs --backend ray")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"ReproduceConfig.device must be auto, cpu or cuda, got {self.device!r}")
        if self.perception not in PERCEPTION_MODES:
            raise ValueError(f"ReproduceConfig.perception must be one of {', '.join(PERCEPTION_MODES)}, "
                             f"got {self.perception!r}")
        if not isinstance(self.teacher, bool):
            raise ValueError(f"ReproduceConfig.teacher must be true or false, got {self.teacher!r}")
        if self.eval_runner not in ("lockstep", "episode"):
            raise ValueError(f"ReproduceConfig.eval_runner must be lockstep or episode, got {self.eval_runner!r}")
        if self.seeds > 100:
            raise ValueError(f"ReproduceConfig.seeds must be at most 100, got {self.seeds!r}")

    @property
    def run_dir(self) -> Path:
        return Path(self.output or f"runs/{self.preset}")

    @property
    def base_preset(self) -> str:
        """The data and training presets the run uses (``study`` is the demo's at more seeds,
        ``obstacles`` the demo's on obstacle roads)."""
        return "demo" if self.preset in ("study", "obstacles") else self.preset

    @property
    def obstacles(self) -> bool:
        """A run of the obstacle suite (``preset="obstacles"``): obstacle data, :data:`OBSTACLE_PRESET_KINDS`,
        the obstacle suite instead of the normal and sun-glare ones."""
        return self.preset == "obstacles"

    @property
    def kinds(self) -> tuple[str, ...]:
        """The policy kinds the run trains: :data:`OBSTACLE_PRESET_KINDS` for the obstacle preset, else :data:`KINDS`."""
        return OBSTACLE_PRESET_KINDS if self.obstacles else KINDS

    @property
    def suite_steps(self) -> int:
        assert self.steps is not None  # resolved in __post_init__
        return self.steps

    @property
    def suite_episodes(self) -> int:
        return self.episodes or SUITE_EPISODES[self.preset]

    @property
    def normal_methods(self) -> tuple[str, ...]:
        """The methods of the normal suite: :data:`NORMAL_METHODS`, then :data:`PERCEPTION_METHODS`
        when the run has perception stages (``perception="pretrained"``)."""
        return NORMAL_METHODS + (PERCEPTION_METHODS if self.perception == "pretrained" else ())

    @property
    def n_seeds(self) -> int:
        return self.seeds or PRESET_SEEDS[self.preset]
