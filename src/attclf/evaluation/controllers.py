"""Controllers by name: parsing ``--controller`` / ``--checkpoint``, checking, building.

Names (``CONTROLLER_NAMES``): ``nmpc`` (expert, state + road preview), ``clf`` (classical
CLF-QP, state), and the learned ``v-e2e``, ``e2e-clf``, ``att-clf-image``, ``att-clf-state``
(each needs a checkpoint of its kind). A ``+up`` suffix (``att-clf-image+up``) adds
uncertainty propagation (Sec. 4.2) with the default sample count, ``+upN`` with N samples;
only the image policies with a QP (``e2e-clf``, ``att-clf-image``) have the Gaussian state
heads it samples.
"""

from __future__ import annotations

import hashlib
import re
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from attclf.control.base import Observation

# CLI name -> policy kind of the checkpoint (None: not a learned policy).
CONTROLLER_KINDS: dict[str, str | None] = {
    "nmpc": None, "clf": None, "v-e2e": "v_e2e", "e2e-clf": "e2e_clf",
    "att-clf-image": "att_clf_image", "att-clf-state": "att_clf_state",
}
CONTROLLER_NAMES: tuple[str, ...] = tuple(CONTROLLER_KINDS)
LEARNED_NAMES: tuple[str, ...] = tuple(n for n, k in CONTROLLER_KINDS.items() if k is not None)
IMAGE_NAMES: tuple[str, ...] = ("v-e2e", "e2e-clf", "att-clf-image")
UP_NAMES: tuple[str, ...] = ("e2e-clf", "att-clf-image")
DEFAULT_UP_SAMPLES = 50
# Uncertainty propagation solves one QP per sample and step, so a step's memory grows linearly
# with the sample count; a count above this is refused before any episode starts.
MAX_UP_SAMPLES = 1000
_UP_SUFFIX = re.compile(r"^(?P<base>[a-z0-9-]+)\+up(?P<n>\d+)?$")


class EvaluationError(ValueError):
    """Bad evaluation input (controller, checkpoint, suite), raised before any episode runs."""


@dataclass(frozen=True)
class ControllerSpec:
    """One controller to evaluate.

    Attributes:
        name: the key in results.json, e.g. ``att-clf-image+up``.
        base: one of ``CONTROLLER_NAMES``.
        checkpoint: policy checkpoint path (learned controllers only).
        uncertainty_samples: uncertainty propagation with this many samples, or None (off).
    """

    name: str
    base: str
    checkpoint: str | None = None
    uncertainty_samples: int | None = None

    def __post_init__(self) -> None:
        if self.base not in CONTROLLER_KINDS:
            raise EvaluationError(f"unknown controller {self.base!r}; known: {', '.join(CONTROLLER_NAMES)} "
                                  f"(learned ones optionally with a +up suffix)")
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

    @property
    def kind(self) -> str | None:
        """Policy kind the checkpoint must hold (None for nmpc, clf)."""
        return CONTROLLER_KINDS[self.base]

    @property
    def observation(self) -> str:
        """``"image"`` or ``"state"``: what the controller looks at (Table 1's Obs. column)."""
        return "image" if self.base in IMAGE_NAMES else "state"

    def describe(self) -> dict:
        """The spec plus the checkpoint's SHA-256 (for results.json and resume keys)."""
        out = asdict(self)
        out["kind"] = self.kind
        out["checkpoint_sha256"] = _sha256(self.checkpoint) if self.checkpoint else None
        return out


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
                      uncertainty_samples: int = DEFAULT_UP_SAMPLES) -> list[ControllerSpec]:
    """Specs from ``--controller`` names and ``--checkpoint`` values.

    Args:
        names: e.g. ``["nmpc", "att-clf-image", "att-clf-image+up"]``; duplicates are an error.
        checkpoints: ``NAME=PATH`` entries (NAME a learned base name; it serves ``NAME`` and
            ``NAME+up``), or one bare ``PATH`` when exactly one learned base name is asked for.
        uncertainty_samples: N for a bare ``+up`` suffix.
    """
    if not names:
        raise EvaluationError(f"no controller given; use --controller NAME (known: {', '.join(CONTROLLER_NAMES)})")
    parsed: list[tuple[str, str, int | None]] = []
    for name in names:
        m = _UP_SUFFIX.match(name)
        if m:
            n = int(m["n"]) if m["n"] else uncertainty_samples
            parsed.append((name, m["base"], n))
        else:
            parsed.append((name, name, None))
    for name, base, _ in parsed:
        if base not in CONTROLLER_KINDS:
            raise EvaluationError(f"unknown controller {name!r}; known: {', '.join(CONTROLLER_NAMES)} "
                                  f"(e2e-clf and att-clf-image also as NAME+up or NAME+upN)")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise EvaluationError(f"controller(s) {dup} given more than once")
    learned = sorted({base for _, base, _ in parsed if base in LEARNED_NAMES})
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
    return [ControllerSpec(name=name, base=base, checkpoint=paths.get(base), uncertainty_samples=n)
            for name, base, n in parsed]


def check_specs(specs: list[ControllerSpec], image_shape: tuple[int, int] | None = None) -> None:
    """Load every checkpoint once (kind, format, weights) so bad input fails before any work.

    Args:
        image_shape: camera ``(H, W)`` of the suite; image policies must have been built for it.
    """
    from attclf.policies.checkpoint import CheckpointError, load_net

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
        bc = net.config.backbone
        if spec.observation == "image" and image_shape is not None and (bc.height, bc.width) != tuple(image_shape):
            raise EvaluationError(f"controller {spec.name!r}: {spec.checkpoint} expects {bc.height}x{bc.width} images, "
                                  f"the suite's camera gives {image_shape[0]}x{image_shape[1]}")


class UncertaintyController:
    """A learned image policy whose QP is replaced by uncertainty propagation (Sec. 4.2).

    Runs the policy's network for the head outputs (``LearnedPolicy.observe``, which advances
    the LSTM), then :class:`attclf.uncertainty.UncertaintyPropagation` instead of the single
    QP at the mean. :meth:`reseed` makes each episode's samples depend on its seed only.
    """

    def __init__(self, policy, num_samples: int) -> None:
        from attclf.uncertainty import UncertaintyConfig, UncertaintyPropagation

        cfg = policy.net.config
        self.policy = policy
        self.prop = UncertaintyPropagation(UncertaintyConfig(num_samples=num_samples), clf=cfg.clf, params=cfg.vehicle)

    @property
    def last_heads(self):
        return self.policy.last_heads

    def reset(self) -> None:
        self.policy.reset()
        self.prop.reset()

    def reseed(self, seed: int) -> None:
        self.prop.generator.manual_seed(int(seed))

    def act(self, obs: Observation) -> np.ndarray:
        heads = self.policy.observe(obs)
        with torch.inference_mode():
            u = self.prop.control(heads)
        return u.reshape(2).to(torch.float64).numpy()


def build_controller(spec: ControllerSpec):
    """The :class:`attclf.control.Controller` for ``spec`` (NMPC builds its CasADi problem here)."""
    if spec.base == "nmpc":
        from attclf.control.nmpc import NMPCConfig, NMPCController
        return NMPCController(NMPCConfig())
    if spec.base == "clf":
        from attclf.control.clf_qp import CLFQPConfig, CLFQPController
        return CLFQPController(CLFQPConfig())
    from attclf.policies.checkpoint import load_controller
    policy = load_controller(spec.checkpoint, spec.kind)
    if spec.uncertainty_samples is not None:
        return UncertaintyController(policy, spec.uncertainty_samples)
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
