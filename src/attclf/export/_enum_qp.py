"""The small dense QP in pure tensor ops, for export: every candidate active set at once.

Solves, for every batch element, ``min 0.5 z'Qz + p'z  s.t.  G z <= h`` (Q positive
definite), the form of the relaxed CLF-QP (eq. 3 with eq. 9; n = 3 variables ``(u_a,
u_omega, slack)``, m = 5 rows). The method is the one of :mod:`attclf.qp`, written without
host synchronisation or data-dependent Python branches so that ``torch.export`` and the ONNX
exporter can trace it:

1. ``Q^{-1}`` by Gauss-Jordan elimination unrolled over the n columns (no pivoting: Q is
   positive definite).
2. Dual LCP ``w = M lam + c >= 0, lam >= 0, lam'w = 0`` with ``M = G Q^{-1} G'``,
   ``c = h + G Q^{-1} p``, rows scaled to unit ``Q^{-1}``-norm (``diag(M) = 1``, so the
   tolerances are relative).
3. Every subset S of at most ``min(m, n)`` rows (26 for m = 5, n = 3) is one padded
   ``k x k`` system ``M_SS lam_S = -c_S`` (padding rows are identity rows with zero right-hand
   side), built with constant 0/1 selection matrices and solved by unrolled elimination. A
   pivot at or below the pivot tolerance means dependent rows: the candidate is discarded.
4. The candidate with the smallest violation ``max(-lam, -w)`` wins; ties within round-off
   go to the first candidate in (size, lexicographic) order, i.e. the smallest S. Then
   ``z = -Q^{-1}(p + G' lam)``.

The minimiser of a strictly convex QP is unique, so ``z`` agrees with :func:`attclf.qp.solve_qp`
to round-off whenever both solve the problem.
"""

from __future__ import annotations

import itertools

import torch
from torch import Tensor, nn

# The same tolerances as attclf.qp (relative to unit-normalised rows).
PIVOT_TOL = 1e-12
Q_PIVOT_TOL = 1e-12
TIE_TOL = 1e-10
ACCEPT_TOL = 1e-8


def _selections(m: int, k: int) -> tuple[Tensor, Tensor]:
    """``P (N, k, m)``: row i of candidate S selects row ``S[i]`` (zero for padding), and
    ``pad (N, k)``: 1 on padding rows; candidates ordered by size, then lexicographically."""
    subsets = [s for size in range(k + 1) for s in itertools.combinations(range(m), size)]
    P = torch.zeros(len(subsets), k, m, dtype=torch.float64)
    pad = torch.ones(len(subsets), k, dtype=torch.float64)
    for a, s in enumerate(subsets):
        for i, r in enumerate(s):
            P[a, i, r] = 1.0
            pad[a, i] = 0.0
    return P, pad


def _eliminate(A: Tensor, R: Tensor) -> tuple[Tensor, Tensor]:
    """Gauss-Jordan without pivoting, unrolled: ``A (..., k, k)``, ``R (..., k, r)`` ->
    ``A^{-1} R`` and the smallest pivot relative to its diagonal entry ``(...)``."""
    k = A.shape[-1]
    aug = torch.cat((A, R), dim=-1)
    eye = torch.eye(k, dtype=A.dtype, device=A.device)
    rel = None
    for j in range(k):
        piv = aug[..., j, j]
        ratio = piv / A[..., j, j].abs().clamp_min(1e-300)
        rel = ratio if rel is None else torch.minimum(rel, ratio)
        row = aug[..., j, :] / piv.unsqueeze(-1)
        # every row i != j loses aug_ij * row; row j becomes row itself
        aug = aug - (aug[..., :, j:j + 1] - eye[:, j:j + 1]) * row.unsqueeze(-2)
    return aug[..., k:], rel


class EnumQP(nn.Module):
    """The enumeration solve for fixed sizes: ``forward(Q, p, G, h) -> (z, ok)``.

    The candidate tables are buffers built once here, so a traced graph holds them as
    constants (built inside a trace they would be the tracer's placeholders).
    """

    def __init__(self, n: int, m: int) -> None:
        super().__init__()
        if not (1 <= n <= 4 and 1 <= m <= 10):
            raise ValueError(f"EnumQP is for n <= 4 variables and m <= 10 rows, got n={n}, m={m}")
        self.n, self.m = n, m
        P, pad = _selections(m, min(m, n))
        self.register_buffer("P", P, persistent=False)
        self.register_buffer("pad", pad, persistent=False)

    def forward(self, Q: Tensor, p: Tensor, G: Tensor, h: Tensor) -> tuple[Tensor, Tensor]:
        """Solve a batch of QPs in pure tensor ops (traceable).

        Args:
            Q: ``(B, n, n)`` positive definite (its symmetric part is used); p: ``(B, n)``;
            G: ``(B, m, n)``; h: ``(B, m)``; float64.

        Returns:
            ``z (B, n)`` and ``ok (B,)`` bool: inputs finite, Q positive definite and the best
            candidate satisfies the KKT conditions to ``ACCEPT_TOL`` (relative). Where ``ok``
            is False, ``z`` is meaningless (it may be NaN).
        """
        B, m, n = G.shape
        if (m, n) != (self.m, self.n):
            raise ValueError(f"EnumQP was built for m={self.m}, n={self.n}; got G of shape {tuple(G.shape)}")
        P, pad = self.P.to(Q.dtype), self.pad.to(Q.dtype)
        Qs = 0.5 * (Q + Q.transpose(-1, -2))
        eye = torch.eye(n, dtype=Q.dtype, device=Q.device).expand(B, n, n)
        Qinv, q_rel = _eliminate(Qs, eye)
        QiG = Qinv @ G.transpose(-1, -2)  # (B, n, m)
        Qip = (Qinv @ p.unsqueeze(-1)).squeeze(-1)  # (B, n)
        M = G @ QiG  # (B, m, m)
        c = h + (G @ Qip.unsqueeze(-1)).squeeze(-1)
        d = torch.diagonal(M, dim1=-2, dim2=-1)
        s = torch.where(d > 0, d, torch.ones_like(d)).rsqrt()  # zero rows keep scale 1
        Mn = M * (s.unsqueeze(-1) * s.unsqueeze(-2))
        cn = c * s

        Pb = P.unsqueeze(0)  # (1, N, k, m)
        MS = Pb @ Mn.unsqueeze(1) @ Pb.transpose(-1, -2) + torch.diag_embed(pad)  # (B, N, k, k)
        cS = (Pb @ cn[:, None, :, None]).squeeze(-1)  # (B, N, k)
        lamS, rel = _eliminate(MS, -cS.unsqueeze(-1))
        lam = (Pb.transpose(-1, -2) @ lamS).squeeze(-1)  # (B, N, m)
        w = (Mn.unsqueeze(1) @ lam.unsqueeze(-1)).squeeze(-1) + cn.unsqueeze(1)
        viol = torch.maximum((-lam).amax(-1), (-w).amax(-1))  # on S, w is zero up to round-off
        valid = (rel > PIVOT_TOL) & torch.isfinite(viol)
        scale = cn.abs().amax(-1, keepdim=True) + 1
        score = torch.where(valid, viol.clamp_min(TIE_TOL * scale), torch.full_like(viol, float("inf")))
        best = torch.argmin(score, dim=-1, keepdim=True)  # first minimum: the smallest S
        viol_best = score.gather(-1, best).squeeze(-1)
        lam_best = lam.gather(1, best.unsqueeze(-1).expand(B, 1, m)).squeeze(1) * s
        z = -(Qip + (QiG @ lam_best.unsqueeze(-1)).squeeze(-1))
        finite = torch.isfinite(Q).flatten(1).all(-1) & torch.isfinite(p).all(-1) & torch.isfinite(G).flatten(1).all(-1) \
            & torch.isfinite(h).all(-1)
        ok = finite & (q_rel > Q_PIVOT_TOL) & (viol_best <= ACCEPT_TOL * scale.squeeze(-1))
        return z, ok
