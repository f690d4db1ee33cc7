"""The CLF-QP of eq. 3 for lane keeping, as matrices and as a :class:`Controller`.

Decision variable ``z = (u_a, u_omega, slack)``:

    min   0.5 (u - u_ref)' H (u - u_ref) + 0.5 * slack_weight * slack^2
    s.t.  LfV + LgV u + eps*V <= slack          (the relaxed CLF row, eq. 3 / eq. 9)
          |u_a| <= u_a_max,  |u_omega| <= u_omega_max

so ``n = 3`` variables and ``m = 5`` rows. The slack keeps the QP feasible when the CLF
row conflicts with the actuator bounds (Sec. 2, "one usually relaxes the CLF constraint").
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from attclf.clf import CLFTerms, lane_keeping_clf, lane_keeping_terms
from attclf.control.base import Observation
from attclf.dynamics import MATH_OPS, VehicleParams
from attclf.dynamics import V as V_IDX
from attclf.qp import solve_qp, solve_qp_arrays

NUM_VARIABLES = 3
NUM_ROWS = 5


@dataclass(frozen=True)
class CLFQPConfig:
    """Fixed-parameter CLF-QP lane keeper (the paper's "CLF" baseline).

    Attributes:
        k1: gain on d' in ``V`` [s].
        k2: gain on mu' in ``V`` [s].
        c1: weight of the heading term of ``V``.
        eps: required exponential decay rate of ``V`` [1/s].
        v_target: speed the reference control holds [m/s].
        k_v: proportional gain of the speed reference ``u_ref_a = k_v (v_target - v)`` [1/s].
        H_a: cost weight on ``u_a - u_ref_a``.
        H_omega: cost weight on ``u_omega - u_ref_omega``.
        slack_weight: quadratic penalty on the CLF slack.
    """

    # Chosen by scripts/tune_clf_qp.py (grid over k1, k2, c1, eps; 8 roads x 300 steps):
    # within 1% of the best mean |d| and the smoothest steering rate of the top five.
    k1: float = 0.5
    k2: float = 0.1
    c1: float = 0.3
    eps: float = 2.0
    v_target: float = 8.0
    k_v: float = 1.0
    H_a: float = 1.0
    H_omega: float = 1.0
    slack_weight: float = 100.0

    def __post_init__(self) -> None:
        for name in ("k1", "k2", "c1", "eps", "H_a", "H_omega", "slack_weight"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"CLFQPConfig.{name} must be positive and finite, got {value!r}")
        if not (np.isfinite(self.k_v) and self.k_v >= 0 and np.isfinite(self.v_target)):
            raise ValueError(f"CLFQPConfig needs finite v_target and k_v >= 0, got {self.v_target!r}, {self.k_v!r}")


def speed_reference(v: Tensor, v_target: float, k_v: float, params: VehicleParams) -> Tensor:
    """``u_ref = (k_v (v_target - v), 0)`` bounded to the actuator range, shape ``(..., 2)``."""
    u_a = torch.clamp(k_v * (v_target - v), -params.u_a_max, params.u_a_max)
    return torch.stack((u_a, torch.zeros_like(u_a)), dim=-1)


def clf_qp_matrices(terms: CLFTerms, u_ref: Tensor, eps: Tensor | float,
                    params: VehicleParams = VehicleParams(), H: tuple[float, float] | Tensor = (1.0, 1.0),
                    slack_weight: float | Tensor = 100.0) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Build ``(Q, p, G, h)`` of the relaxed CLF-QP for :func:`attclf.qp.solve_qp`.

    Args:
        terms: ``V (B,)``, ``LfV (B,)``, ``LgV (B, 2)``.
        u_ref: reference control ``(B, 2)``.
        eps: decay rate, float or ``(B,)``.
        params: actuator bounds.
        H: control cost weights ``(2,)`` or ``(B, 2)``.
        slack_weight: slack penalty, float or ``(B,)``.

    Returns:
        ``Q (B, 3, 3)``, ``p (B, 3)``, ``G (B, 5, 3)``, ``h (B, 5)``.
    """
    V_, LfV, LgV = terms
    if V_.ndim != 1 or LfV.shape != V_.shape or LgV.shape != V_.shape + (2,) or u_ref.shape != LgV.shape:
        raise ValueError(f"expected V (B,), LfV (B,), LgV (B, 2), u_ref (B, 2); got {tuple(V_.shape)}, "
                         f"{tuple(LfV.shape)}, {tuple(LgV.shape)}, {tuple(u_ref.shape)}")
    B, dtype, device = V_.shape[0], V_.dtype, V_.device
    H = torch.as_tensor(H, dtype=dtype, device=device).expand(B, 2)
    w = torch.as_tensor(slack_weight, dtype=dtype, device=device).expand(B)
    eps = torch.as_tensor(eps, dtype=dtype, device=device)
    Q = torch.diag_embed(torch.cat((H, w.unsqueeze(-1)), dim=-1))
    p = torch.cat((-H * u_ref, torch.zeros(B, 1, dtype=dtype, device=device)), dim=-1)
    box = torch.tensor([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0]],
                       dtype=dtype, device=device)
    clf_row = torch.cat((LgV, -torch.ones(B, 1, dtype=dtype, device=device)), dim=-1)
    G = torch.cat((clf_row.unsqueeze(1), box.expand(B, 4, 3)), dim=1)
    bounds = torch.tensor([params.u_a_max, params.u_a_max, params.u_omega_max, params.u_omega_max],
                          dtype=dtype, device=device)
    h = torch.cat(((-LfV - eps * V_).unsqueeze(-1), bounds.expand(B, 4)), dim=-1)
    return Q, p, G, h


def clf_qp_arrays(V: np.ndarray, LfV: np.ndarray, LgV: np.ndarray, u_ref: np.ndarray, eps: float | np.ndarray,
                  params: VehicleParams = VehicleParams(), H: tuple[float, float] = (1.0, 1.0),
                  slack_weight: float = 100.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`clf_qp_matrices` on NumPy arrays (no gradients), for :func:`attclf.qp.solve_qp_arrays`.

    Args:
        V, LfV: ``(B,)``; LgV: ``(B, 2)``; u_ref: ``(B, 2)``; eps: float or ``(B,)``;
        H and slack_weight: floats.

    Returns:
        ``Q (B, 3, 3)``, ``p (B, 3)``, ``G (B, 5, 3)``, ``h (B, 5)``, float64; Q is a read-only
        broadcast view.
    """
    B = V.shape[0]
    Q = np.broadcast_to(np.diag([H[0], H[1], slack_weight]).astype(np.float64), (B, 3, 3))
    p = np.zeros((B, 3))
    p[:, :2] = -np.asarray(H) * u_ref
    G = np.zeros((B, NUM_ROWS, NUM_VARIABLES))
    G[:, 0, :2], G[:, 0, 2] = LgV, -1.0
    G[:, 1:, :2] = ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0))
    h = np.empty((B, NUM_ROWS))
    h[:, 0] = -LfV - eps * V
    h[:, 1:] = (params.u_a_max, params.u_a_max, params.u_omega_max, params.u_omega_max)
    return Q, p, G, h


def clf_qp_lists(V: float, LfV: float, LgV: tuple[float, float], u_ref: tuple[float, float], eps: float,
                 params: VehicleParams = VehicleParams(), H: tuple[float, float] = (1.0, 1.0),
                 slack_weight: float = 100.0) -> tuple[list, list, list, list]:
    """One problem of :func:`clf_qp_matrices` as nested lists of floats (a single control
    step): ``Q (3, 3)``, ``p (3,)``, ``G (5, 3)``, ``h (5,)``."""
    Q = [[H[0], 0.0, 0.0], [0.0, H[1], 0.0], [0.0, 0.0, slack_weight]]
    p = [-H[0] * u_ref[0], -H[1] * u_ref[1], 0.0]
    G = [[LgV[0], LgV[1], -1.0], [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0]]
    h = [-LfV - eps * V, params.u_a_max, params.u_a_max, params.u_omega_max, params.u_omega_max]
    return Q, p, G, h


def clf_qp_step(d: float, mu: float, v: float, delta: float, kappa: float, k1: float, k2: float, c1: float,
                u_ref: tuple[float, float], config: CLFQPConfig, params: VehicleParams) -> list[float] | None:
    """The CLF-QP of one frame: ``z = (u_a, u_omega, slack)``.

    A control step solves one QP of a few dozen numbers, where every torch or NumPy call
    costs more than the arithmetic: the CLF terms are computed on Python floats and the QP
    goes straight to the compiled kernel (:func:`attclf.qp.solve_qp_arrays`). Inputs in the units of
    :func:`attclf.clf.lane_keeping_clf`; no checks (callers validate). A QP that is not solved
    raises the error of :func:`attclf.qp.solve_qp`.
    """
    V, LfV, Lv, Ld = lane_keeping_terms(d, mu, v, delta, kappa, k1, k2, c1, params, MATH_OPS)
    Q, p, G, h = clf_qp_lists(V, LfV, (Lv, Ld), u_ref, config.eps, params, (config.H_a, config.H_omega),
                              config.slack_weight)
    return solve_qp_arrays(np.array([Q]), np.array([p]), np.array([G]), np.array([h]))[0].tolist()


class CLFQPController:
    """The classical CLF-QP lane keeper: fixed ``k1, k2, c1, eps``, state known.

    Implements :class:`attclf.control.Controller`. ``last_solve_ms`` holds the time of the
    last control computation (CLF terms, QP build and solve).
    """

    def __init__(self, config: CLFQPConfig = CLFQPConfig(), params: VehicleParams = VehicleParams(),
                 dtype: torch.dtype = torch.float64) -> None:
        self.config, self.params, self.dtype = config, params, dtype
        self.last_solve_ms = float("nan")
        self.last_slack = float("nan")

    def reset(self) -> None:
        self.last_solve_ms = float("nan")

    def control(self, x: Tensor, kappa: Tensor) -> Tensor:
        """Batched control ``(B, 2)`` for states ``x (B, 5)`` and curvatures ``kappa (B,)``."""
        c = self.config
        terms = lane_keeping_clf(x, kappa, c.k1, c.k2, c.c1, self.params)
        u_ref = speed_reference(x[..., V_IDX], c.v_target, c.k_v, self.params)
        Q, p, G, h = clf_qp_matrices(terms, u_ref, c.eps, self.params, (c.H_a, c.H_omega), c.slack_weight)
        z = solve_qp(Q, p, G, h)
        self.last_slack = float(z[0, 2]) if z.shape[0] == 1 else float("nan")
        return z[..., :2]

    def act(self, obs: Observation) -> np.ndarray:
        t0 = time.perf_counter()
        state = np.asarray(obs.state, dtype=np.float64)
        z = None
        c, P = self.config, self.params
        if self.dtype == torch.float64 and state.shape == (5,) and np.isfinite(state).all():
            _, d, mu, v, delta = state.tolist()
            kappa = float(obs.kappa)
            if 1 - d * kappa >= P.singularity_margin:  # else the tensor path raises
                u_ref = (min(max(c.k_v * (c.v_target - v), -P.u_a_max), P.u_a_max), 0.0)  # speed_reference
                z = clf_qp_step(d, mu, v, delta, kappa, c.k1, c.k2, c.c1, u_ref, c, P)
        if z is None:  # the tensor path: checks and names whatever went wrong
            x = torch.as_tensor(state, dtype=self.dtype).unsqueeze(0)
            z = self.control(x, torch.tensor([obs.kappa], dtype=self.dtype))[0].tolist() + [self.last_slack]
        self.last_slack = z[2]
        self.last_solve_ms = (time.perf_counter() - t0) * 1e3
        return np.array(z[:2])
