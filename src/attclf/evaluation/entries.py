"""What the runner knows of each controller before any is built: its name, what it observes,
its control period, its description and the resume key of its episodes.

A controller comes as a :class:`~attclf.evaluation.controllers.ControllerSpec`, a
:class:`attclf.control.Controller` instance or a factory (a zero-argument callable that builds
one); :func:`controller_entries` turns each into an :class:`Entry` and checks the names.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from attclf.control.base import Controller
from attclf.evaluation.controllers import ControllerSpec, EvaluationError
from attclf.evaluation.sidecar import RECORD_VERSION
from attclf.evaluation.suite import SuiteConfig
from attclf.methods import LEARNED_KINDS, controller_name, method

__all__ = ["Controllers", "Entry", "check_period", "controller_entries", "is_instance", "period_of", "run_key"]

ControllerFactory = Callable[[], Controller]
Controllers = Mapping[str, "Controller | ControllerFactory"] | Sequence[ControllerSpec]


@dataclass(frozen=True)
class Entry:
    """One controller as the runner sees it: ``source`` is an instance or a factory."""

    name: str
    source: Any
    observation: str
    spec: dict
    key: str | None  # resume key; None: not resumable (nothing says what the controller is)
    period: float | None


def is_instance(obj: Any) -> bool:
    return isinstance(obj, Controller) and not isinstance(obj, ControllerSpec)


def _observation(obj: Any) -> str:
    # A controller (or a class, or a functools.partial of one) may say what it looks at.
    obs = getattr(obj, "observation", None) or getattr(getattr(obj, "func", None), "observation", None)
    if obs in ("image", "state"):
        return obs
    kind = getattr(obj, "kind", None)
    if kind in LEARNED_KINDS:
        return method(controller_name(kind)).observation
    return "image"  # unknown: render; the episode is the same either way


def period_of(obj: Any) -> float | None:
    period = getattr(obj, "control_period", None)
    return None if period is None else float(period)


def check_period(name: str, period: float | None, suite: SuiteConfig) -> None:
    if period is not None and not math.isclose(period, suite.dt, rel_tol=1e-9, abs_tol=1e-12):
        raise EvaluationError(f"controller {name!r} runs at dt {period} s, the suite steps at dt {suite.dt} s; "
                              f"build it for the suite's dt (or change --dt)")


def run_key(describe: dict, suite: SuiteConfig) -> str:
    """Identifies an episode result: same controller (checkpoint bytes included), same suite."""
    blob = json.dumps({"spec": describe, "suite": suite.describe(), "record": RECORD_VERSION}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def controller_entries(controllers: Controllers, suite: SuiteConfig, device: str = "cpu") -> list[Entry]:
    items: list[tuple[object, object]]
    if isinstance(controllers, Mapping):
        items = list(controllers.items())
    else:
        items = [(getattr(c, "name", None), c) for c in controllers]
    if not items:
        raise EvaluationError("no controllers to evaluate")
    out = []
    for name, obj in items:
        if not (isinstance(name, str) and name):
            raise EvaluationError(f"controllers need names (a mapping name -> controller), got {name!r}")
        if isinstance(obj, ControllerSpec):
            spec = obj if obj.name == name else dataclasses.replace(obj, name=name)
            if spec.checkpoint and spec.device != device:  # a learned controller: its network on the device
                spec = dataclasses.replace(spec, device=device)
            if spec.base == "nmpc" and suite.obstacles is not None and not spec.obstacle_slots:
                spec = dataclasses.replace(spec, obstacle_slots=suite.obstacles.count)  # the expert sees them
            describe = spec.describe()
            out.append(Entry(name, spec, spec.observation, describe, run_key(describe, suite), spec.control_period))
        elif is_instance(obj) or callable(obj):
            describe_fn = getattr(obj, "describe", None)
            described = describe_fn() if callable(describe_fn) else None
            # What it is: the class of an instance, the class or function a factory calls.
            kind = getattr(obj, "func", obj) if not is_instance(obj) else type(obj)
            desc = {"name": name, "type": f"{kind.__module__}.{getattr(kind, '__qualname__', repr(kind))}",
                    **(described or {})}
            out.append(Entry(name, obj, _observation(obj), desc,
                              run_key(desc, suite) if described is not None else None,
                              period_of(obj) if is_instance(obj) else None))
        else:
            raise EvaluationError(f"controller {name!r}: expected a Controller (reset, act) or a factory "
                                  f"returning one, got {type(obj).__name__}")
    names = [e.name for e in out]
    if len(set(names)) != len(names):
        raise EvaluationError(f"controller names must be unique, got {names}")
    return out
