"""Closed-loop rollouts on state alone (no camera): a controller drives the car model.

The plant is :func:`attclf.dynamics.plant_step` (RK4 with the car's steering stop and speed
range); the controller sees :class:`attclf.control.Observation` built from the true state.
Used by the CLF-QP demo and the NMPC tests; camera-based runs go through :mod:`attclf.sim`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from attclf.control.base import Controller, Observation
from attclf.dynamics import D, S, VehicleParams, plant_step
from attclf.road import MultiRoadCurvature, Road


@dataclass
class Trajectory:
    """One closed-loop run.

    Attributes:
        t: times ``(T+1,)`` [s].
        x: states ``(T+1, 5)``.
        u: controls ``(T, 2)``.
        kappa: curvature at each state ``(T+1,)`` [1/m].
        step_ms: controller wall time per step ``(T,)`` [ms].
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    kappa: np.ndarray
    step_ms: np.ndarray


def rollout(controller: Controller, road: Road, x0: np.ndarray, steps: int = 300, dt: float = 0.1,
            params: VehicleParams = VehicleParams()) -> Trajectory:
    """Run ``controller`` for ``steps`` control steps of ``dt`` [s] from ``x0 (5,)``.

    Stops early (shorter arrays) if the car leaves the road (``|d| > road.width / 2``).
    """
    x0 = np.asarray(x0, dtype=np.float64)
    if x0.shape != (5,) or not np.all(np.isfinite(x0)):
        raise ValueError(f"x0 must be a finite state of shape (5,), got {x0!r}")
    controller.reset()
    xs, us, ks, ms = [x0], [], [road.kappa_np(x0[S])], []
    x = torch.as_tensor(x0)
    for k in range(steps):
        obs = Observation(state=xs[-1], kappa=float(ks[-1]), road=road, t=k * dt)
        t0 = time.perf_counter()
        u = np.asarray(controller.act(obs), dtype=np.float64)
        ms.append((time.perf_counter() - t0) * 1e3)
        if u.shape != (2,) or not np.all(np.isfinite(u)):
            raise ValueError(f"controller returned {u!r} at step {k}; expected a finite (2,) control")
        x = plant_step(x, torch.as_tensor(u), dt, road.kappa, params)
        xs.append(x.numpy().copy())
        us.append(u)
        ks.append(road.kappa_np(xs[-1][S]))
        if abs(xs[-1][D]) > road.width / 2:
            break
    n = len(xs)
    return Trajectory(t=np.arange(n) * dt, x=np.stack(xs), u=np.stack(us).reshape(-1, 2),
                      kappa=np.asarray(ks), step_ms=np.asarray(ms))


def rollout_batch(control_fn, roads: list[Road], x0: torch.Tensor, steps: int = 300, dt: float = 0.1,
                  params: VehicleParams = VehicleParams()) -> tuple[torch.Tensor, torch.Tensor]:
    """Many cars at once, car ``b`` on ``roads[b]``, with a batched state-feedback law.

    Args:
        control_fn: ``(x (B, 5), kappa (B,)) -> u (B, 2)``.
        roads: one road per car.
        x0: initial states ``(B, 5)``.

    Returns:
        states ``(steps+1, B, 5)`` and controls ``(steps, B, 2)``. A car that leaves the road
        keeps being simulated; callers decide what an off-road step means.
    """
    if x0.ndim != 2 or x0.shape != (len(roads), 5):
        raise ValueError(f"x0 must have shape ({len(roads)}, 5), got {tuple(x0.shape)}")
    kappa_fn = MultiRoadCurvature(roads)
    xs, us = [x0], []
    x = x0
    for _ in range(steps):
        u = control_fn(x, kappa_fn(x[:, S]))
        x = plant_step(x, u, dt, kappa_fn, params)
        xs.append(x)
        us.append(u)
    return torch.stack(xs), torch.stack(us)
