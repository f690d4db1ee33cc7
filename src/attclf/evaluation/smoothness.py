"""Smoothness of a control sequence, reported with and without uncertainty propagation.

Sec. 4.2: a noisy state estimate makes the CLF row switch on and off and the control jerky.
Three numbers capture it:

* ``mean_abs_du_omega``: mean ``|u_omega[t+1] - u_omega[t]|`` per step [rad/s],
* ``mean_abs_du_a``: mean ``|u_a[t+1] - u_a[t]|`` per step [m/s^2],
* ``steering_tv``: total variation ``sum_t |delta[t+1] - delta[t]|`` of the steering angle
  [rad]. From a recorded ``delta`` sequence when given (it then includes the plant's steering
  stop); otherwise from the commands, ``dt * sum_t |u_omega[t]|``, which is exact for
  ``delta' = u_omega`` held over each step away from the stop.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from attclf.dynamics import U_A, U_OMEGA

__all__ = ["SmoothnessMetrics", "control_smoothness"]


@dataclass(frozen=True)
class SmoothnessMetrics:
    """See the module docstring. ``num_steps`` is the number of controls T."""

    mean_abs_du_omega: float
    mean_abs_du_a: float
    steering_tv: float
    num_steps: int

    def as_dict(self) -> dict[str, float | int]:
        return asdict(self)


def control_smoothness(u, delta=None, dt: float | None = None) -> SmoothnessMetrics:
    """Smoothness of one episode's controls.

    Args:
        u: ``(T, 2)`` controls ``(u_a [m/s^2], u_omega [rad/s])``, array-like or tensor.
        delta: optional ``(T,)`` or ``(T + 1,)`` steering angles [rad] actually reached.
        dt: control period [s]; needed when ``delta`` is not given.

    Returns:
        :class:`SmoothnessMetrics`; differences over a single step are 0 by definition
        (no change), ``T = 0`` is an error.
    """
    u = np.asarray(u.detach().cpu() if hasattr(u, "detach") else u, dtype=np.float64)
    if u.ndim != 2 or u.shape[1] != 2 or u.shape[0] < 1:
        raise ValueError(f"u must have shape (T, 2) with T >= 1, got {u.shape}")
    if not np.isfinite(u).all():
        raise ValueError("u contains non-finite values")
    du = np.abs(np.diff(u, axis=0))
    mean_du = du.mean(0) if du.shape[0] else np.zeros(2)
    if delta is not None:
        delta = np.asarray(delta.detach().cpu() if hasattr(delta, "detach") else delta, dtype=np.float64)
        if delta.ndim != 1 or delta.shape[0] not in (u.shape[0], u.shape[0] + 1):
            raise ValueError(f"delta must have shape (T,) or (T + 1,) with T = {u.shape[0]}, got {delta.shape}")
        if not np.isfinite(delta).all():
            raise ValueError("delta contains non-finite values")
        tv = float(np.abs(np.diff(delta)).sum())
    else:
        if dt is None or not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"without a delta sequence a positive dt is needed, got dt={dt!r}")
        tv = float(dt * np.abs(u[:, U_OMEGA]).sum())
    return SmoothnessMetrics(mean_abs_du_omega=float(mean_du[U_OMEGA]), mean_abs_du_a=float(mean_du[U_A]),
                             steering_tv=tv, num_steps=int(u.shape[0]))
