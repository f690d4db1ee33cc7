"""Controllers by name: parsing ``--controller`` / ``--checkpoint``, checking, building.

The names, kinds and variants are those of :mod:`attclf.methods`. A
:class:`ControllerSpec` is a picklable factory: ``spec()`` builds its controller (in a worker
process, so an NMPC's CasADi problem or a network is built where it runs).
"""

from __future__ import annotations

import hashlib
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from attclf.control.base import Observation
from attclf.control.nmpc_config import avoiding_nmpc
from attclf.errors import UserError
from attclf.evaluation.wrappers import OracleController, UncertaintyController
from attclf.methods import (
    CONTROLLER_NAMES,
    LEARNED_NAMES,
    ORACLE_NAMES,
    PERCEPTION_NAMES,
    UP_NAMES,
    method,
    split_name,
)

DEFAULT_UP_SAMPLES = 50
# Uncertainty propagation solves one QP per sample and step, so a step's memory grows linearly
# with the sample count; a count above this is refused before any episode starts.
MAX_UP_SAMPLES = 1000


class EvaluationError(UserError, ValueError):
    """Bad evaluation input (controller, checkpoint, suite), raised before any episode runs."""


@dataclass(frozen=True)
class ControllerSpec:
    """One controller to evaluate, by name; calling it builds the controller.

    Attributes:
        name: the key in results.json, e.g. ``att-clf-image+up``.
        base: one of :data:`~attclf.methods.CONTROLLER_NAMES`.
        checkpoint: policy checkpoint path (learned controllers only).
        uncertainty_samples: uncertainty propagation with this many samples, or None (off).
        oracle: feed the true ``d, mu, kappa`` to the policy's QP (:class:`~attclf.evaluation.wrappers.OracleController`).
        perception: the perception stage's ``perception.pt``: the state policy runs on its
            camera estimates of ``d, mu, kappa`` (``+perception``,
            :class:`~attclf.policies.modular.PerceptionStatePolicy`); None: off.
        dt: control period [s] an NMPC is built for (None: ``NMPCConfig``'s default); it must
            equal the suite's.
        device: ``cpu`` or ``cuda``: where a learned controller's network runs (uncertainty
            propagation samples and solves its QPs on the CPU either way).
        obstacle_slots: the NMPC's obstacle slots (``NMPCConfig.max_obstacles``, with
            :func:`avoiding_nmpc`); 0: the lane-keeping expert. The runner sets it for a suite
            with obstacles.
    """

    name: str
    base: str
    checkpoint: str | None = None
    uncertainty_samples: int | None = None
    oracle: bool = False
    perception: str | None = None
    dt: float | None = None
    device: str = "cpu"
    obstacle_slots: int = 0

    def __post_init__(self) -> None:
        if self.device not in ("cpu", "cuda"):
            raise EvaluationError(f"controller {self.name!r}: device must be cpu or cuda, got {self.device!r}")
        if self.base not in CONTROLLER_NAMES:
            raise EvaluationError(f"unknown controller {self.base!r}; known: {', '.join(CONTROLLER_NAMES)} "
                                  f"(learned ones optionally with a +up or +oracle suffix)")
        if self.base in LEARNED_NAMES and not self.checkpoint:
            raise EvaluationError(f"controller {self.name!r} needs a checkpoint (--checkpoint {self.base}=PATH)")
        if self.base not in LEARNED_NAMES and self.checkpoint:
            raise EvaluationError(f"controller {self.name!r} takes no checkpoint, got {self.checkpoint!r}")
        if self.uncertainty_samples is not None:
            if self.base not in UP_NAMES:
                raise EvaluationError(f"uncertainty propagation needs Gaussian state heads and a QP: only "
                                      f"{', '.join(UP_NAMES)} have them, not {self.base!r}")
            if not (isinstance(self.uncertainty_samples, int) and 1 <= self.uncertainty_samples <= MAX_UP_SAMPLES):
                raise EvaluationError(f"controller {self.name!r}: uncertainty samples must be an int in "
                                      f"[1, {MAX_UP_SAMPLES}], got {self.uncertainty_samples!r}")
        if self.oracle:
            if self.base not in ORACLE_NAMES:
                raise EvaluationError(f"the oracle probe replaces a CLF policy's state estimates: only "
                                      f"{', '.join(ORACLE_NAMES)} have them, not {self.base!r}")
            if self.uncertainty_samples is not None:
                raise EvaluationError(f"controller {self.name!r}: +oracle and +up do not combine")
        if self.perception is not None:
            if self.base not in PERCEPTION_NAMES:
                raise EvaluationError(f"a perception stage feeds a state policy: only {', '.join(PERCEPTION_NAMES)} "
                                      f"runs on one, not {self.base!r}")
            if not self.perception:
                raise EvaluationError(f"controller {self.name!r}: the perception checkpoint path is empty")
            if self.oracle or self.uncertainty_samples is not None:
                raise EvaluationError(f"controller {self.name!r}: +perception combines with neither +oracle nor +up")
        if self.dt is not None and not (isinstance(self.dt, (int, float)) and math.isfinite(self.dt) and self.dt > 0):
            raise EvaluationError(f"controller {self.name!r}: dt must be positive and finite, got {self.dt!r}")
        if isinstance(self.obstacle_slots, bool) or not (isinstance(self.obstacle_slots, int)
                                                         and 0 <= self.obstacle_slots <= 8):
            raise EvaluationError(f"controller {self.name!r}: obstacle_slots must be an int in [0, 8], "
                                  f"got {self.obstacle_slots!r}")
        if self.obstacle_slots and self.base != "nmpc":
            raise EvaluationError(f"controller {self.name!r}: only nmpc takes obstacle slots")

    @property
    def kind(self) -> str | None:
        """Policy kind the checkpoint must hold (None for nmpc, clf, cbf-clf)."""
        return method(self.base).kind

    @property
    def observation(self) -> str:
        """``"image"`` or ``"state"``: what the controller looks at (Table 1's Obs. column;
        ``"image"`` for a state policy on a perception stage)."""
        return "image" if self.perception is not None else method(self.base).observation

    @property
    def control_period(self) -> float | None:
        """The step [s] the controller's predictions assume (the NMPC's ``dt``), or None."""
        if self.base != "nmpc":
            return None
        return _default_period() if self.dt is None else float(self.dt)

    def describe(self) -> dict:
        """The spec plus the checkpoint's SHA-256 (for results.json and resume keys)."""
        out = asdict(self)
        if self.device == "cpu":  # absent on the CPU: the resume keys of CPU runs stay as they are
            del out["device"]
        if not self.oracle:
            del out["oracle"]
        if self.perception is None:  # absent without: the resume keys of other runs stay as they are
            del out["perception"]
        else:
            out["perception_sha256"] = _sha256(self.perception)
        if self.dt is None or self.control_period == _default_period():  # absent at the default
            del out["dt"]
        if not self.obstacle_slots:  # absent for lane keeping: the resume keys stay as they are
            del out["obstacle_slots"]
        out["kind"] = self.kind
        out["checkpoint_sha256"] = _sha256(self.checkpoint) if self.checkpoint else None
        return out

    def __call__(self):
        """Build the controller (see :func:`build_controller`)."""
        return build_controller(self)


def _default_period() -> float:
    from attclf.control.nmpc import NMPCConfig

    return NMPCConfig().dt


def _sha256(path: str) -> str | None:
    p = Path(path)
    if not p.is_file():
        return None
    h = hashlib.sha256()
    with p.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def parse_controllers(names: list[str], checkpoints: list[str] | None = None,
                      uncertainty_samples: int = DEFAULT_UP_SAMPLES, dt: float | None = None,
                      perception: str | None = None) -> list[ControllerSpec]:
    """Specs from ``--controller`` names and ``--checkpoint`` values.

    Args:
        names: e.g. ``["nmpc", "att-clf-image", "att-clf-image+up"]``; duplicates are an error.
        checkpoints: ``NAME=PATH`` entries (NAME a learned base name; it serves ``NAME`` and its
            variants), or one bare ``PATH`` when exactly one learned base name is asked for.
        uncertainty_samples: N for a bare ``+up`` suffix.
        dt: control period [s] to build the NMPC for (the suite's; None: its default).
        perception: the perception stage's ``perception.pt`` for the ``+perception`` variant
            (``att-clf-state+perception``: the state policy on its camera estimates).
    """
    if not names:
        raise EvaluationError(f"no controller given; use --controller NAME (known: {', '.join(CONTROLLER_NAMES)})")
    parsed: list[tuple[str, str, int | None, str]] = []
    for name in names:
        try:
            base, variant, n = split_name(name)
        except ValueError as exc:
            raise EvaluationError(str(exc)) from None
        if base not in CONTROLLER_NAMES:
            raise EvaluationError(f"unknown controller {name!r}; known: {', '.join(CONTROLLER_NAMES)} "
                                  f"({', '.join(UP_NAMES)} also as NAME+up, NAME+upN or NAME+oracle; "
                                  f"{', '.join(PERCEPTION_NAMES)} as NAME+perception)")
        up = (n if n is not None else uncertainty_samples) if variant == "up" else None
        parsed.append((name, base, up, variant))
    wants = [name for name, _, _, variant in parsed if variant == "perception"]
    if wants and not perception:
        raise EvaluationError(f"controller {wants[0]!r} needs the perception stage's checkpoint "
                              f"(--perception PATH: <run>/train/perception/perception.pt)")
    if perception and not wants:
        raise EvaluationError(f"--perception {perception!r} is given, but no NAME+perception controller is asked for")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise EvaluationError(f"controller(s) {dup} given more than once")
    learned = sorted({base for _, base, _, _ in parsed if base in LEARNED_NAMES})
    paths: dict[str, str] = {}
    for entry in checkpoints or []:
        if "=" in entry:
            key, path = entry.split("=", 1)
            if key not in LEARNED_NAMES:
                raise EvaluationError(f"--checkpoint {entry!r}: {key!r} is not a learned controller "
                                      f"({', '.join(LEARNED_NAMES)})")
            if key in paths:
                raise EvaluationError(f"--checkpoint given twice for {key!r}")
            paths[key] = path
        else:
            if len(learned) != 1 or (checkpoints and len(checkpoints) != 1):
                raise EvaluationError(f"a bare --checkpoint {entry!r} is only allowed with exactly one learned "
                                      f"controller (asked for: {learned or 'none'}); use --checkpoint NAME=PATH")
            paths[learned[0]] = entry
    unused = sorted(set(paths) - set(learned))
    if unused:
        raise EvaluationError(f"--checkpoint given for {unused}, which is not among the controllers asked for")
    return [ControllerSpec(name=name, base=base, checkpoint=paths.get(base), uncertainty_samples=n,
                           oracle=variant == "oracle", perception=perception if variant == "perception" else None,
                           dt=dt if base == "nmpc" else None)
            for name, base, n, variant in parsed]


def check_specs(specs: list[ControllerSpec], image_shape: tuple[int, int] | None = None) -> None:
    """Load every checkpoint once (kind, format, weights) so bad input fails before any work.

    Args:
        image_shape: camera ``(H, W)`` of the suite; image policies must have been built for it.
    """
    from attclf.policies.checkpoint import CheckpointError, load_net
    from attclf.policies.modular import load_perception_net

    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise EvaluationError(f"controller names must be unique, got {names}")
    for spec in specs:
        if spec.checkpoint is None:
            continue
        try:
            net = load_net(spec.checkpoint, spec.kind)
        except CheckpointError as exc:
            raise EvaluationError(f"controller {spec.name!r}: {exc}") from exc
        seeing = (spec.checkpoint, net)
        if spec.perception is not None:
            try:
                seeing = (spec.perception, load_perception_net(spec.perception))
            except CheckpointError as exc:
                raise EvaluationError(f"controller {spec.name!r}: {exc}") from exc
        path, bc = seeing[0], seeing[1].config.backbone
        if spec.observation == "image" and image_shape is not None and (bc.height, bc.width) != tuple(image_shape):
            raise EvaluationError(f"controller {spec.name!r}: {path} expects {bc.height}x{bc.width} images, "
                                  f"the suite's camera gives {image_shape[0]}x{image_shape[1]}")


def build_controller(spec: ControllerSpec):
    """The :class:`attclf.control.Controller` for ``spec`` (NMPC builds its CasADi problem here)."""
    if spec.base == "nmpc":
        from attclf.control.nmpc import NMPCConfig, NMPCController
        cfg = NMPCConfig() if spec.dt is None else NMPCConfig(dt=float(spec.dt))
        if spec.obstacle_slots:
            cfg = avoiding_nmpc(cfg, spec.obstacle_slots)
        return NMPCController(cfg)
    if spec.base == "clf":
        from attclf.control.clf_qp import CLFQPConfig, CLFQPController
        return CLFQPController(CLFQPConfig())
    if spec.base == "cbf-clf":
        from attclf.control.cbf_clf_qp import CBFCLFQPController
        return CBFCLFQPController()
    from attclf.policies.checkpoint import load_controller, load_net
    if spec.checkpoint is None:
        raise EvaluationError(f"controller {spec.base!r} needs a checkpoint")
    if spec.perception is not None:
        from attclf.policies.modular import PerceptionStatePolicy, load_perception_net

        return PerceptionStatePolicy(load_perception_net(spec.perception, spec.device),
                                     load_net(spec.checkpoint, spec.kind, spec.device), spec.device)
    policy = load_controller(spec.checkpoint, spec.kind, spec.device)
    if spec.uncertainty_samples is not None:
        return UncertaintyController(policy, spec.uncertainty_samples)
    if spec.oracle:
        return OracleController(policy)
    return policy


def attention_of(controller) -> tuple[float, float, float] | None:
    """``(k1, k2, c1)`` of the controller's last step, if it exposes attention."""
    heads = getattr(controller, "last_heads", None)
    if heads is None or getattr(heads, "k1", None) is None:
        return None
    return float(heads.k1.reshape(-1)[0]), float(heads.k2.reshape(-1)[0]), float(heads.c1.reshape(-1)[0])


def estimate_of(controller) -> tuple[float, float] | None:
    """The image policy's estimate ``(d_hat, mu_hat)`` of its last step, if any."""
    heads = getattr(controller, "last_heads", None)
    if heads is None or getattr(heads, "d_logvar", None) is None:
        return None
    return float(heads.d_mean.reshape(-1)[0]), float(heads.mu_mean.reshape(-1)[0])


def timed_act(controller, obs: Observation) -> tuple[np.ndarray, float]:
    """``(u (2,), wall time of act alone [ms])``."""
    t0 = time.perf_counter()
    u = controller.act(obs)
    return np.asarray(u, dtype=np.float64), (time.perf_counter() - t0) * 1e3
