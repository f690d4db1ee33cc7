"""The absolute check of a solution: primal feasibility and the KKT conditions, scaled by
the problem's data (pure tensor ops, batch first, so the tensor path can trace it)."""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["kkt_residual"]

_TINY = 1e-300


def _amax(x: Tensor) -> Tensor:
    """Row maxima of ``(B, k)``, 0 for k = 0."""
    return x.amax(1) if x.shape[1] else x.new_zeros(x.shape[0])


def kkt_residual(Q: Tensor, p: Tensor, G: Tensor, h: Tensor, z: Tensor, lam: Tensor,
                 A: Tensor | None = None, b: Tensor | None = None, nu: Tensor | None = None) -> Tensor:
    """The largest relative KKT residual of each problem, ``(B,)`` (NaN inputs give NaN).

    With row scales ``a_i = |h_i| + |g_i|_1 |z|_inf`` and the stationarity scale
    ``c = max_j (|Q||z| + |p| + |G'||lam| + |A'||nu|)_j``:

    - primal feasibility ``max_i (G z - h)_i^+ / a_i`` and ``max_k |A z - b|_k / a_k``,
    - stationarity ``|Q z + p + G' lam + A' nu|_inf / c``,
    - dual feasibility ``max_i (-lam_i)^+ |g_i|_inf / c``,
    - complementarity ``max_i min(|lam_i| |g_i|_inf / c, |h_i - g_i z| / a_i)`` (each row has
      a zero multiplier or is active).

    Args:
        Q ``(B,n,n)``, p ``(B,n)``, G ``(B,m,n)``, h ``(B,m)``, z ``(B,n)``, lam ``(B,m)``,
        optionally A ``(B,q,n)``, b ``(B,q)``, nu ``(B,q)``; any float dtype.
    """
    mv = lambda M, x: (M @ x[..., None])[..., 0]  # noqa: E731
    z_inf = z.abs().amax(1, keepdim=True)
    Gz = mv(G, z)
    row = (h.abs() + G.abs().sum(2) * z_inf).clamp(min=_TINY)
    slack = h - Gz
    stat = mv(Q, z) + p + mv(G.transpose(1, 2), lam)
    c = mv(Q.abs(), z.abs()) + p.abs() + mv(G.abs().transpose(1, 2), lam.abs())
    primal = _amax((-slack).clamp(min=0) / row)
    if A is not None:
        assert b is not None and nu is not None, "equality rows A need b and their multipliers nu"
        row_e = (b.abs() + A.abs().sum(2) * z_inf).clamp(min=_TINY)
        primal = torch.maximum(primal, _amax((mv(A, z) - b).abs() / row_e))
        stat = stat + mv(A.transpose(1, 2), nu)
        c = c + mv(A.abs().transpose(1, 2), nu.abs())
    c = c.amax(1).clamp(min=_TINY)
    g_inf = G.abs().amax(2) if G.shape[2] else G.new_zeros(G.shape[:2])
    stationarity = stat.abs().amax(1) / c
    dual = _amax((-lam).clamp(min=0) * g_inf) / c
    complementarity = _amax(torch.minimum(lam.abs() * g_inf / c[:, None], slack.abs() / row))
    return torch.stack([primal, stationarity, dual, complementarity]).amax(0)
