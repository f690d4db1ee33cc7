"""The att-CLF QP layer shared by every QP policy (E2E-CLF, att-CLF image, att-CLF state).

One function, :func:`att_clf_qp`, turns a state estimate, the stability attention and a
reference control into the car's control:

    V = (d + k1 xi1)^2 + c1 (mu + k2 xi2)^2                        (Sec. 5.2)
    min  0.5 |u - u_ref|_H^2 + 0.5 w slack^2
    s.t. LfV + LgV u + eps V <= slack,  |u_a| <= 7,  |u_omega| <= 1  (eq. 3 with eq. 9)

built from :func:`attclf.clf.lane_keeping_clf` and :func:`attclf.control.clf_qp.clf_qp_matrices`
and solved by :func:`attclf.qp.solve_qp` (exact, differentiable, batched). Issue 6's uncertainty
propagation calls the same function on N sampled states at once.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from attclf.clf import lane_keeping_clf, lane_keeping_terms
from attclf.control.clf_qp import CLFQPConfig, clf_qp_arrays, clf_qp_matrices, clf_qp_step
from attclf.dynamics import NUMPY_OPS, VehicleParams
from attclf.policies.heads import HeadOutputs
from attclf.qp import solve_qp, solve_qp_arrays


def att_clf_qp(d: Tensor, mu: Tensor, v: Tensor, delta: Tensor, kappa: Tensor,
               k1: Tensor | float, k2: Tensor | float, c1: Tensor | float, u_ref: Tensor,
               clf: CLFQPConfig = CLFQPConfig(), params: VehicleParams = VehicleParams(),
               dtype: torch.dtype = torch.float64, check: bool = True) -> tuple[Tensor, Tensor]:
    """Solve the att-CLF QP for a batch of frames.

    Args:
        d [m], mu [rad], v [m/s], delta [rad], kappa [1/m]: the state the QP uses, ``(...)``.
        k1, k2 [s], c1: attention, ``(...)`` or floats, positive.
        u_ref: reference control ``(..., 2)`` [m/s^2, rad/s].
        clf: ``eps`` (decay rate), ``H_a``, ``H_omega`` (cost weights) and ``slack_weight``.
        params: actuator bounds and geometry.
        dtype: precision of the CLF terms and the QP (the network stays float32).
        check: validate attention positivity and the curvilinear singularity (raises).

    Returns:
        ``u (..., 2)`` in the dtype of ``d`` and the CLF ``slack (...)``; differentiable w.r.t.
        every tensor argument.
    """
    lead, out_dtype = d.shape, d.dtype
    n = d.numel()
    # Pack every per-frame input into one (n, 10) tensor: one dtype cast and one validity
    # sync instead of one each per input (at batch 1 the per-op overhead is the cost).
    cols = [t if isinstance(t, Tensor) else torch.full_like(d, float(t))
            for t in (d, mu, v, delta, kappa, k1, k2, c1)]
    packed = torch.cat([torch.stack(cols, dim=-1).reshape(n, 8), u_ref.reshape(n, 2)], dim=-1).to(dtype)
    if dtype == torch.float64 and packed.device.type == "cpu" and not (torch.is_grad_enabled() and packed.requires_grad):
        u = _solve_without_grad(packed, clf, params, check)
        return u[:, :2].to(out_dtype).reshape(*lead, 2), u[:, 2].to(out_dtype).reshape(lead)
    d_, mu_, v_, delta_, kappa_, k1_, k2_, c1_ = packed[:, :8].unbind(-1)
    if check:
        _check(d_, kappa_, packed[:, 5:8], params)
    x = torch.stack((torch.zeros_like(d_), d_, mu_, v_, delta_), dim=-1)  # s does not enter V
    terms = lane_keeping_clf(x, kappa_, k1_, k2_, c1_, params, check=False)
    Q, p, G, h = clf_qp_matrices(terms, packed[:, 8:], clf.eps, params, (clf.H_a, clf.H_omega), clf.slack_weight)
    z = solve_qp(Q, p, G, h)
    return z[:, :2].to(out_dtype).reshape(*lead, 2), z[:, 2].to(out_dtype).reshape(lead)


def _solve_without_grad(packed: Tensor, clf: CLFQPConfig, params: VehicleParams, check: bool) -> Tensor:
    """The same QP without gradients on the CPU (a control step, uncertainty samples): the
    CLF terms in plain floats (one frame) or NumPy, the QP by the compiled kernel; at these
    sizes each torch op costs more than its arithmetic. ``packed (n, 10)`` float64 ->
    ``z (n, 3)``."""
    a = packed.numpy()
    if check:
        denom, attention = 1 - a[:, 0] * a[:, 4], a[:, 5:8]
        if not (denom.min() >= params.singularity_margin and attention.min() > 0 and np.isfinite(a).all()):
            _check(packed[:, 0], packed[:, 4], packed[:, 5:8], params)  # raises the detailed error
    H = (clf.H_a, clf.H_omega)
    if a.shape[0] == 1:
        *state, u_a, u_omega = a[0].tolist()
        z = clf_qp_step(*state, (u_a, u_omega), clf, params)
        if z is not None:
            return torch.from_numpy(np.array([z]))
    V, LfV, Lv, Ld = lane_keeping_terms(*a[:, :8].T, params, NUMPY_OPS)
    Q, p, G, h = clf_qp_arrays(V, LfV, np.stack((Lv, Ld), -1), a[:, 8:], clf.eps, params, H, clf.slack_weight)
    return torch.from_numpy(solve_qp_arrays(Q, p, G, h))  # names the failure if there is one


def _check(d: Tensor, kappa: Tensor, attention: Tensor, params: VehicleParams) -> None:
    """Raise a clear error for the singularity ``1 - d*kappa < margin`` or non-positive
    attention ``(n, 3) = (k1, k2, c1)``; one host sync when everything is fine."""
    with torch.no_grad():
        denom = 1 - d * kappa
        worst = torch.minimum(denom.min() - params.singularity_margin, attention.min())
        if bool(worst > 0):  # NaN compares False and is diagnosed below
            return
        if not bool((denom >= params.singularity_margin).all()):
            i = int(torch.nan_to_num(denom, nan=-float("inf")).argmin())
            raise ValueError(f"att-CLF QP: 1 - d*kappa = {float(denom[i]):.4g} (d = {float(d[i]):.4g} m, "
                             f"kappa = {float(kappa[i]):.4g} 1/m, frame {i}) is below the singularity margin "
                             f"{params.singularity_margin}")
        for k, name in enumerate(("k1", "k2", "c1")):
            a = attention[:, k]
            if not bool((a > 0).all()):
                raise ValueError(f"att-CLF QP: attention {name} must be positive and finite (Sec. 4.1), "
                                 f"got min {float(a.min()):.4g}")
        raise ValueError("att-CLF QP: non-finite state or attention input")


def qp_control(heads: HeadOutputs, clf: CLFQPConfig = CLFQPConfig(), params: VehicleParams = VehicleParams(),
               dtype: torch.dtype = torch.float64, check: bool = True) -> tuple[Tensor, Tensor]:
    """:func:`att_clf_qp` on a :class:`HeadOutputs` (needs d_mean, mu_mean, kappa_mean, k1, k2, c1, u_ref).

    Returns ``u (..., 2)`` and ``slack (...)`` over the heads' leading dimensions.
    """
    missing = [n for n in ("d_mean", "mu_mean", "kappa_mean", "k1", "k2", "c1", "u_ref") if getattr(heads, n) is None]
    if missing:
        raise ValueError(f"the att-CLF QP needs head outputs {missing}, which are None")
    return att_clf_qp(heads.d_mean, heads.mu_mean, heads.v, heads.delta, heads.kappa_mean, heads.k1, heads.k2, heads.c1,
                      heads.u_ref, clf, params, dtype, check)
