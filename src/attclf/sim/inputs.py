"""What a caller passes to the lane-keeping environments, checked: actions and reset options.

Every refusal is one line naming the value (and, in a vector of cars, the car): an
:class:`ActionError` for an action, a :class:`ResetOptionError` for a reset option; both are
:class:`attclf.errors.UserError` and ``ValueError``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from attclf.dynamics import VehicleParams
from attclf.errors import UserError
from attclf.road import Road
from attclf.state import CONTROL_DIM

ACTION_TOL = 1e-6
SEED_LIMIT = 2**63  # seeds are stored as int64 (road_seeds, info["road_seed"])


class ActionError(UserError, ValueError):
    """An action of the wrong shape, not finite, or outside the action box."""


def check_actions(u, n: int, high: np.ndarray) -> np.ndarray:
    """Validate actions ``(n, 2)`` against the box ``[-high, high]``; returns float64 ``(n, 2)``.

    Values within ``ACTION_TOL`` outside the box (float round-off) are moved onto it; anything
    else raises :class:`ActionError`, one line naming the car (for ``n > 1``) and the value.
    """
    try:
        arr = np.asarray(u, dtype=np.float64)
    except (TypeError, ValueError):
        raise ActionError(f"action must be numbers of shape ({n}, {CONTROL_DIM}), got {type(u).__name__}") from None
    if arr.shape != (n, CONTROL_DIM):
        want = f"({CONTROL_DIM},)" if n == 1 else f"({n}, {CONTROL_DIM})"
        raise ActionError(f"action must have shape {want} (u_a [m/s^2], u_omega [rad/s]), got shape "
                          f"{tuple(np.shape(u))}")
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        where = f" of car {i}" if n > 1 else ""
        more = f" (and {int(bad.sum()) - 1} more cars)" if bad.sum() > 1 else ""
        raise ActionError(f"action{where} must be finite, got {arr[i].tolist()}{more}")
    over = np.abs(arr) > high + ACTION_TOL
    if over.any():
        i, j = np.argwhere(over)[0]
        name = ("u_a", "u_omega")[j]
        raise ActionError(f"action {name} = {float(arr[i, j])!r} is outside the action box [-{high[j]:g}, {high[j]:g}]"
                          + (f" (car {i})" if n > 1 else ""))
    return np.clip(arr, -high, high)


class ResetOptionError(UserError, ValueError):
    """A reset option that names no start on the road (out of range, not finite, wrong type)."""


_START = ("s", "d", "mu", "v", "delta")
_OPTIONS = {"road", "road_seed", "scene", "scene_seed", "state", *_START}
# Known only to an environment with obstacles (EnvConfig.obstacles).
_OBSTACLE_OPTION = "obstacles"


def check_options(options, known) -> dict:
    """``options`` as a dict (``None``: empty); anything but a mapping with string keys from
    ``known`` raises :class:`ResetOptionError`."""
    if options is None:
        return {}
    if not isinstance(options, Mapping):
        raise ResetOptionError(f"reset options must be a dict with keys from {sorted(known)}, got "
                               f"{type(options).__name__} {_short(options)}")
    unknown = [k for k in options if k not in known]
    if unknown:
        raise ResetOptionError(f"unknown reset options {sorted(map(str, unknown))}; known: {sorted(known)}")
    return dict(options)


def _short(value, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def _number(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ResetOptionError(f"reset option {name} must be a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise ResetOptionError(f"reset option {name} must be finite, got {value!r}")
    return x


def _seed(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 0 <= value < SEED_LIMIT:
        raise ResetOptionError(f"reset option {name} must be an int in [0, 2**63), got {_short(value)}")
    return int(value)


def check_start(x: np.ndarray, road: Road, vehicle: VehicleParams) -> None:
    """Raise :class:`ResetOptionError` unless ``x = (s, d, mu, v, delta)`` is a start on ``road``:
    ``0 <= s < length``, ``|d| <= width / 2``, ``|mu| < pi / 2``, ``v`` in ``[v_min, v_max]``,
    ``|delta| <= delta_max`` and ``1 - d kappa(s)`` above the curvilinear margin."""
    s, d, mu, v, delta = (float(a) for a in x)
    half = 0.5 * road.width
    checks = (("s", s, 0 <= s < road.length, f"in [0, {road.length:g}) m (the road's length)"),
              ("d", d, abs(d) <= half, f"within the road, |d| <= {half:g} m"),
              ("mu", mu, abs(mu) < math.pi / 2, "in (-pi/2, pi/2) rad (facing along the road)"),
              ("v", v, vehicle.v_min <= v <= vehicle.v_max, f"in [{vehicle.v_min:g}, {vehicle.v_max:g}] m/s"),
              ("delta", delta, abs(delta) <= vehicle.delta_max, f"within |delta| <= {vehicle.delta_max:g} rad"))
    for name, value, ok, want in checks:
        if not ok:
            raise ResetOptionError(f"reset: start {name} = {value!r} must be {want}")
    margin = 1 - d * float(road.kappa_np(s))
    if margin < vehicle.singularity_margin:
        raise ResetOptionError(f"reset: start d = {d!r} at s = {s!r} puts the car at the road's centre of curvature "
                               f"(1 - d kappa = {margin:.3g} < {vehicle.singularity_margin})")
