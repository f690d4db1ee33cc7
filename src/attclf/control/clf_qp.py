"""The classical CLF-QP lane keeper (the paper's "CLF" baseline) as a :class:`Controller`.

Fixed attention ``(k1, k2, c1)`` and decay rate from :class:`attclf.clf.CLFQPConfig`, a
speed-holding reference control (:func:`speed_reference`), the true state, and the QP of
:class:`attclf.clf.AttCLFQP` (the same layer every CLF policy uses): its batched forward in
:meth:`CLFQPController.control`, its one-frame float path (:meth:`AttCLFQP.solve_one`) in
:meth:`CLFQPController.act`, the control step.
"""

from __future__ import annotations

import time
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from attclf.clf import AttCLFQP, AttCLFQPConfig, CLFQPConfig
from attclf.clf.layer import QPPath
from attclf.control.base import Observation
from attclf.dynamics import VehicleParams
from attclf.state import STATE_DIM, V

__all__ = ["CLFQPConfig", "CLFQPController", "speed_reference", "speed_reference_one"]

_DTYPE_NAMES: dict[torch.dtype, Literal["float32", "float64"]] = {torch.float32: "float32", torch.float64: "float64"}


def speed_reference(v: Tensor, v_target: float, k_v: float, params: VehicleParams) -> Tensor:
    """``u_ref = (k_v (v_target - v), 0)`` bounded to the actuator range, shape ``(..., 2)``.

    Args:
        v: speed ``(...)`` [m/s]; v_target [m/s]; k_v [1/s]; params: ``u_a_max`` [m/s^2].
    """
    u_a = torch.clamp(k_v * (v_target - v), -params.u_a_max, params.u_a_max)
    return torch.stack((u_a, torch.zeros_like(u_a)), dim=-1)


def speed_reference_one(v: float, v_target: float, k_v: float, params: VehicleParams) -> tuple[float, float]:
    """:func:`speed_reference` of one speed ``v`` [m/s] on floats: ``(u_a, 0.0)``, the same arithmetic."""
    return min(max(k_v * (v_target - v), -params.u_a_max), params.u_a_max), 0.0


class CLFQPController:
    """The classical CLF-QP lane keeper: fixed ``k1, k2, c1, eps``, state known.

    Implements :class:`attclf.control.Controller`. :meth:`act` runs the layer's one-frame
    float path (:meth:`attclf.clf.AttCLFQP.solve_one`: the controls of :meth:`control` to
    round-off, without tensors); :meth:`control` the batched, differentiable forward.
    ``last_solve_ms`` holds the time of the last :meth:`act` (CLF terms, QP build and solve);
    ``last_slack`` the CLF slack of the last single-frame control.

    Args:
        config: gains, decay rate, speed reference and QP weights.
        params: vehicle geometry and actuator bounds.
        dtype: precision of the CLF terms and the QP (float32 or float64).
        qp_path: solver path of :func:`attclf.qp.solve_qp`.
    """

    observation = "state"  # the true state only: evaluation runs it without the camera

    def __init__(self, config: CLFQPConfig = CLFQPConfig(), params: VehicleParams = VehicleParams(),
                 dtype: torch.dtype = torch.float64, qp_path: QPPath = "auto") -> None:
        if dtype not in _DTYPE_NAMES:
            raise ValueError(f"CLFQPController dtype must be torch.float32 or torch.float64, got {dtype}")
        self.config, self.params, self.dtype = config, params, dtype
        self.layer = AttCLFQP(AttCLFQPConfig(clf=config, vehicle=params, qp_path=qp_path, dtype=_DTYPE_NAMES[dtype]))
        self._attention = torch.tensor([config.k1, config.k2, config.c1], dtype=dtype)
        self._attention_one = (config.k1, config.k2, config.c1)
        self.last_solve_ms = float("nan")
        self.last_slack = float("nan")

    def reset(self) -> None:
        self.last_solve_ms = float("nan")

    def control(self, x: Tensor, kappa: Tensor) -> Tensor:
        """Batched control ``u (B, 2)`` for states ``x (B, 5)`` and curvatures ``kappa (B,)``."""
        c = self.config
        u_ref = speed_reference(x[..., V], c.v_target, c.k_v, self.params)
        attention = self._attention.to(x.dtype).expand(*x.shape[:-1], 3)
        u, slack = self.layer(x, kappa, attention, u_ref)
        self.last_slack = float(slack[0]) if slack.shape == (1,) else float("nan")
        return u

    def act(self, obs: Observation) -> np.ndarray:
        t0 = time.perf_counter()
        state = np.asarray(obs.state, dtype=np.float64)
        if state.shape != (STATE_DIM,):
            raise ValueError(f"obs.state must have shape ({STATE_DIM},) = (s, d, mu, v, delta), got {state.shape}")
        c = self.config
        u_ref = speed_reference_one(float(state[V]), c.v_target, c.k_v, self.params)
        u_a, u_omega, self.last_slack = self.layer.solve_one(state.tolist(), obs.kappa, self._attention_one, u_ref)
        self.last_solve_ms = (time.perf_counter() - t0) * 1e3
        return np.array([u_a, u_omega])
