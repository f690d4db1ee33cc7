"""The att-CLF QP layer: state, curvature, attention and a reference control in, the car's control out.

    V = (d + k1 xi1)^2 + c1 (mu + k2 xi2)^2                                  (Sec. 5.2)
    min  0.5 |u - u_ref|_H^2 + 0.5 w slack^2,   H = diag(H_a, H_omega)
    s.t. LfV + LgV u + eps V <= slack,  |u_a| <= u_a_max,  |u_omega| <= u_omega_max   (eq. 3, eq. 9)

:class:`AttCLFQP` is built once from an :class:`AttCLFQPConfig` and used by every CLF policy
(E2E-CLF, att-CLF image and state), the classical CLF-QP controller and uncertainty propagation.
Its forward is the same computation in training and under ``no_grad``: the CLF terms of
:func:`attclf.clf.lane_keeping_clf`, the matrices of :func:`attclf.clf.clf_qp_problem`, and
:func:`attclf.qp.solve_qp` (exact, differentiable, batched).

A control step solves one QP of a few dozen numbers, where each of the forward's ~100 tensor
operations costs more than its arithmetic. :meth:`AttCLFQP.solve_one` is that one frame on
Python floats, for a caller that asks for it (a controller's ``act``): the same closed form
(:func:`attclf.clf.lane_keeping_terms` over ``math``), the same matrices
(:func:`attclf.clf.builder.clf_qp_arrays`) and the same compiled solve
(:func:`attclf.qp.solve_qp_arrays`), without gradients; its controls equal the forward's to
round-off (the two libms' ``sin``/``atan``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, get_args

import torch
from torch import Tensor, nn

from attclf.clf.builder import clf_qp_arrays, clf_qp_problem
from attclf.clf.lyapunov import lane_keeping_clf, lane_keeping_terms
from attclf.dynamics import MATH_OPS, VehicleParams
from attclf.qp import _kernel, solve_qp
from attclf.qp._tolerances import DEFAULT_TOLERANCES
from attclf.state import ATTENTION, CONTROL_DIM, STATE_DIM, D

__all__ = ["AttCLFQP", "AttCLFQPConfig", "CLFQPConfig", "QPPath"]

QPPath = Literal["auto", "kernel", "tensor"]
QP_PATHS: tuple[str, ...] = get_args(QPPath)


@dataclass(frozen=True)
class CLFQPConfig:
    """The constants of the lane-keeping CLF-QP (the paper's "CLF" baseline when fixed).

    Attributes:
        k1: gain on d' in ``V`` [s]; E2E-CLF's fixed value and the att-CLF's nominal one.
        k2: gain on mu' in ``V`` [s]; as k1.
        c1: weight of the heading term of ``V`` [-]; as k1.
        eps: required exponential decay rate of ``V`` [1/s].
        v_target: speed the reference control holds [m/s].
        k_v: proportional gain of the speed reference ``u_ref_a = k_v (v_target - v)`` [1/s].
        H_a: cost weight on ``u_a - u_ref_a``: large against ``H_omega``, so the QP meets the
            CLF row by steering rather than by braking and accelerating (as the expert drives).
        H_omega: cost weight on ``u_omega - u_ref_omega``.
        slack_weight: quadratic penalty on the CLF slack.
    """

    # k1, k2, c1, eps chosen by scripts/tune_clf_qp.py (grid; 8 roads x 300 steps): within 1%
    # of the best mean |d| and the smoothest steering rate of the top five. H_a = 49 keeps
    # that mean |d| on the held-out suite (scripts/clf_qp_weights.py) with a third of the |u_a|.
    k1: float = 0.5
    k2: float = 0.1
    c1: float = 0.3
    eps: float = 2.0
    v_target: float = 8.0
    k_v: float = 1.0
    H_a: float = 49.0
    H_omega: float = 1.0
    slack_weight: float = 100.0

    def __post_init__(self) -> None:
        for name in ("k1", "k2", "c1", "eps", "H_a", "H_omega", "slack_weight"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"CLFQPConfig.{name} must be positive and finite, got {value!r}")
        if not (math.isfinite(self.k_v) and self.k_v >= 0 and math.isfinite(self.v_target)):
            raise ValueError(f"CLFQPConfig needs finite v_target and k_v >= 0, got {self.v_target!r}, {self.k_v!r}")


@dataclass(frozen=True)
class AttCLFQPConfig:
    """What an :class:`AttCLFQP` is built from.

    Attributes:
        clf: ``eps``, ``H_a``, ``H_omega`` and ``slack_weight`` of the QP (its gains and speed
            reference are not used by the layer: attention and ``u_ref`` are inputs).
        vehicle: actuator bounds (the QP's box) and the geometry of the CLF.
        qp_path: how :func:`attclf.qp.solve_qp` solves: ``"auto"``, ``"kernel"`` or ``"tensor"``.
        dtype: precision of the CLF terms and the QP (inputs are cast, outputs cast back).
        check: validate every input (finite, attention positive, ``1 - d*kappa`` above the
            singularity margin) and raise a clear error instead of returning a wrong control.
    """

    clf: CLFQPConfig = field(default_factory=CLFQPConfig)
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    qp_path: QPPath = "auto"
    dtype: Literal["float32", "float64"] = "float64"
    check: bool = True

    def __post_init__(self) -> None:
        if self.qp_path not in QP_PATHS:
            raise ValueError(f"AttCLFQPConfig.qp_path must be one of {QP_PATHS}, got {self.qp_path!r}")
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"AttCLFQPConfig.dtype must be float32 or float64, got {self.dtype!r}")


class AttCLFQP(nn.Module):
    """The att-CLF QP (module docstring) as a layer without parameters.

    ``forward(x, kappa, attention, u_ref) -> (u, slack)`` over any leading shape ``(...)``:

    * ``x (..., 5)`` = ``(s, d, mu, v, delta)`` [m, m, rad, m/s, rad] (``s`` does not enter),
    * ``kappa (...)`` [1/m], the curvature held over the control step,
    * ``attention (..., 3)`` = ``(k1, k2, c1)`` [s, s, -], positive,
    * ``u_ref (..., 2)`` = ``(u_a, u_omega)`` [m/s^2, rad/s];

    returns ``u (..., 2)`` and the CLF ``slack (...)`` in the dtype of ``x``, differentiable
    w.r.t. every input. :meth:`solve_one` is one frame of it on floats, without gradients.
    """

    def __init__(self, config: AttCLFQPConfig = AttCLFQPConfig()) -> None:
        super().__init__()
        self.config = config
        self.dtype = getattr(torch, config.dtype)
        c = config.clf
        self._H = (c.H_a, c.H_omega)
        # solve_one computes in Python floats (float64) and solves on the compiled kernel; a
        # float32 layer, one told to solve on the tensor path, or a missing numba runs the
        # forward instead.
        self._float_path = config.dtype == "float64" and config.qp_path != "tensor" and _kernel.AVAILABLE
        self._kernel_tol = DEFAULT_TOLERANCES.kernel_args()  # what solve_qp passes the kernel

    def solve_one(self, x: Sequence[float], kappa: float, attention: Sequence[float],
                  u_ref: Sequence[float]) -> tuple[float, float, float]:
        """The forward of one frame, on floats: ``(u_a, u_omega, slack)`` [m/s^2, rad/s, -].

        Args:
            x: ``(s, d, mu, v, delta)`` [m, m, rad, m/s, rad], five floats (a sequence or a
                ``(5,)`` array).
            kappa: curvature [1/m].
            attention: ``(k1, k2, c1)`` [s, s, -].
            u_ref: ``(u_a, u_omega)`` [m/s^2, rad/s].

        The same checks and errors as :meth:`forward` (``config.check``). A float64 layer
        computes the CLF terms in ``math`` and calls the compiled QP kernel (a few
        microseconds); a float32 one, or ``qp_path="tensor"``, runs :meth:`forward` on a batch
        of one. No gradients: training and anything that differentiates call :meth:`forward`.
        """
        if len(x) != STATE_DIM or len(attention) != len(ATTENTION) or len(u_ref) != CONTROL_DIM:
            raise ValueError(f"AttCLFQP.solve_one expects x (5,), attention (3,), u_ref (2,); got {len(x)}, "
                             f"{len(attention)}, {len(u_ref)} values")
        if not self._float_path:
            return self._forward_one(x, kappa, attention, u_ref)
        s, d, mu, v, delta = (float(a) for a in x)
        k1, k2, c1 = (float(a) for a in attention)
        ua_ref, uo_ref = float(u_ref[0]), float(u_ref[1])
        kappa = float(kappa)
        cfg = self.config
        if cfg.check:
            _check_one((s, d, mu, v, delta), kappa, (k1, k2, c1), (ua_ref, uo_ref), cfg.vehicle.singularity_margin)
        V, LfV, LgV_v, LgV_delta = lane_keeping_terms(d, mu, v, delta, kappa, k1, k2, c1, cfg.vehicle, MATH_OPS)
        Q, p, G, h = clf_qp_arrays(V, LfV, (LgV_v, LgV_delta), (ua_ref, uo_ref), cfg.clf.eps, cfg.vehicle, self._H,
                                   cfg.clf.slack_weight)
        found = _kernel.forward(Q, p, G, h, self._kernel_tol)
        if found[7][0] != _kernel.SOLVED:
            # Not solved to tolerance on the kernel: the forward retries on the interior-point
            # path or names the cause, as it does for a batch.
            return self._forward_one(x, kappa, attention, u_ref)
        u_a, u_omega, slack = found[4][0].tolist()
        return u_a, u_omega, slack

    def _forward_one(self, x: Sequence[float], kappa: float, attention: Sequence[float],
                     u_ref: Sequence[float]) -> tuple[float, float, float]:
        """:meth:`forward` on a batch of one frame given as floats (float64 inputs)."""
        t = lambda v: torch.tensor(v, dtype=torch.float64).unsqueeze(0)  # noqa: E731
        with torch.no_grad():
            u, slack = self(t([float(a) for a in x]), t(float(kappa)), t([float(a) for a in attention]),
                            t([float(a) for a in u_ref]))
        return float(u[0, 0]), float(u[0, 1]), float(slack[0])

    def forward(self, x: Tensor, kappa: Tensor, attention: Tensor, u_ref: Tensor) -> tuple[Tensor, Tensor]:
        lead = x.shape[:-1]
        Q, p, G, h = self._clf_problem(x, kappa, attention, u_ref)[0]
        z = solve_qp(Q, p, G, h, path=self.config.qp_path)
        return z[:, :CONTROL_DIM].to(x.dtype).reshape(*lead, CONTROL_DIM), z[:, CONTROL_DIM].to(x.dtype).reshape(lead)

    def _clf_problem(self, x: Tensor, kappa: Tensor, attention: Tensor,
                     u_ref: Tensor) -> tuple[tuple[Tensor, Tensor, Tensor, Tensor], Tensor, Tensor]:
        """The inputs' shapes and values checked, flattened to ``n`` frames in the layer's dtype:
        the att-CLF QP ``(Q, p, G, h)`` of every frame, ``x (n, 5)`` and ``kappa (n,)``."""
        lead = x.shape[:-1]
        if (x.shape[-1:] != (STATE_DIM,) or kappa.shape != lead or attention.shape != lead + (len(ATTENTION),)
                or u_ref.shape != lead + (CONTROL_DIM,)):
            raise ValueError(f"{type(self).__name__} expects x (..., 5), kappa (...), attention (..., 3), u_ref (..., 2) "
                             f"of one leading shape; got {tuple(x.shape)}, {tuple(kappa.shape)}, "
                             f"{tuple(attention.shape)}, {tuple(u_ref.shape)}")
        n, dt, cfg = lead.numel(), self.dtype, self.config
        x_, kappa_ = x.reshape(n, STATE_DIM).to(dt), kappa.reshape(n).to(dt)
        att, u_ref_ = attention.reshape(n, len(ATTENTION)).to(dt), u_ref.reshape(n, CONTROL_DIM).to(dt)
        if cfg.check:
            self._check(x_, kappa_, att, u_ref_)
        k1, k2, c1 = att.unbind(-1)
        terms = lane_keeping_clf(x_, kappa_, k1, k2, c1, cfg.vehicle, check=False)
        return clf_qp_problem(terms, u_ref_, cfg.clf.eps, cfg.vehicle, self._H, cfg.clf.slack_weight), x_, kappa_

    def _check(self, x: Tensor, kappa: Tensor, attention: Tensor, u_ref: Tensor) -> None:
        """Raise a clear error for the singularity ``1 - d*kappa < margin``, non-positive
        attention ``(n, 3)`` or non-finite inputs; one host sync when everything is fine."""
        margin = self.config.vehicle.singularity_margin
        with torch.no_grad():
            d = x[:, D]
            denom = 1 - d * kappa
            finite = torch.isfinite(x).all() & torch.isfinite(u_ref).all()
            worst = torch.minimum(denom.min() - margin, attention.min())
            if bool(finite & (worst > 0)):  # NaN compares False and is diagnosed below
                return
            if not bool((denom >= margin).all()):
                i = int(torch.nan_to_num(denom, nan=-float("inf")).argmin())
                raise _singularity_error(float(denom[i]), float(d[i]), float(kappa[i]), i, margin)
            for k, name in enumerate(ATTENTION.names):
                a = attention[:, k]
                if not bool((a > 0).all()):
                    raise _attention_error(name, float(a.min()))
            raise ValueError(_NON_FINITE)

    def extra_repr(self) -> str:
        c = self.config
        return (f"eps={c.clf.eps}, H=({c.clf.H_a}, {c.clf.H_omega}), slack_weight={c.clf.slack_weight}, "
                f"qp_path={c.qp_path!r}, dtype={c.dtype}")


_NON_FINITE = "att-CLF QP: non-finite state or reference control input"


def _singularity_error(denom: float, d: float, kappa: float, frame: int, margin: float) -> ValueError:
    return ValueError(f"att-CLF QP: 1 - d*kappa = {denom:.4g} (d = {d:.4g} m, kappa = {kappa:.4g} 1/m, frame {frame}) "
                      f"is below the singularity margin {margin}")


def _attention_error(name: str, minimum: float) -> ValueError:
    return ValueError(f"att-CLF QP: attention {name} must be positive and finite (Sec. 4.1), got min {minimum:.4g}")


def _check_one(x: tuple[float, ...], kappa: float, attention: tuple[float, float, float], u_ref: tuple[float, float],
               margin: float) -> None:
    """:meth:`AttCLFQP._check` of one frame on floats: the same conditions, order and errors."""
    d = x[D]
    denom = 1 - d * kappa
    if not denom >= margin:  # NaN fails too, as in the batched check
        raise _singularity_error(denom, d, kappa, 0, margin)
    for name, a in zip(ATTENTION.names, attention):
        if not a > 0:
            raise _attention_error(name, a)
    if not all(map(math.isfinite, (*x, *u_ref))):
        raise ValueError(_NON_FINITE)
