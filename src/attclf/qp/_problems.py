"""Generated QP families with known feasibility: the hard cases of the interior-point path,
shared by the tests and ``benchmarks/bench_qp.py``.

Every generator returns batch-first float64 ``Q (B,n,n), p (B,n), G (B,m,n), h (B,m), A (B,q,n),
b (B,q)``, with Q positive definite and a known feasible point, so every problem is feasible and
well-posed (a unique minimiser exists).
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["FAMILIES", "clustered", "near_degenerate", "nearly_parallel", "random_feasible", "redundant_equalities"]

F64 = torch.float64
Problems = tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]


def _rng(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _pd(B: int, n: int, g: torch.Generator) -> Tensor:
    L = torch.randn(B, n, n, generator=g, dtype=F64)
    return L @ L.mT + 0.1 * torch.eye(n, dtype=F64)


def _mv(M: Tensor, x: Tensor) -> Tensor:
    return (M @ x[..., None])[..., 0]


def _no_eq(B: int, n: int) -> tuple[Tensor, Tensor]:
    return torch.zeros(B, 0, n, dtype=F64), torch.zeros(B, 0, dtype=F64)


def random_feasible(B: int, n: int, m: int, seed: int = 0, q: int = 0) -> Problems:
    """Random rows with a known point ``z0`` strictly inside (slack in (0, 1)); ``A z0 = b``."""
    g = _rng(seed)
    Q, p = _pd(B, n, g), 2 * torch.randn(B, n, generator=g, dtype=F64)
    G = torch.randn(B, m, n, generator=g, dtype=F64)
    z0 = torch.randn(B, n, generator=g, dtype=F64)
    h = _mv(G, z0) + torch.rand(B, m, generator=g, dtype=F64)
    A = torch.randn(B, q, n, generator=g, dtype=F64)
    return Q, p, G, h, A, _mv(A, z0)


def clustered(B: int, n: int, m: int, seed: int = 0, spread: float = 1e-5) -> Problems:
    """Every row passes within ``spread`` (times its norm) of one point ``z0``, which satisfies
    them all: many rows are nearly active at once at the optimum."""
    g = _rng(seed)
    Q, p = _pd(B, n, g), 2 * torch.randn(B, n, generator=g, dtype=F64)
    G = torch.randn(B, m, n, generator=g, dtype=F64)
    z0 = torch.randn(B, n, generator=g, dtype=F64)
    h = _mv(G, z0) + spread * G.norm(dim=2) * torch.rand(B, m, generator=g, dtype=F64)
    return Q, p, G, h, *_no_eq(B, n)


def near_degenerate(B: int, n: int, m: int, seed: int = 0) -> Problems:
    """A constructed optimum ``z*`` at which about ``n`` rows are active, half of them with a
    zero multiplier (weakly active), a few more rows active at ``z*`` beyond ``n`` (a degenerate
    vertex) and the rest inactive; ``p`` makes ``z*`` optimal. Rows are perturbed by at most
    1e-9 of their scale after construction, so the degeneracy is near, not exact."""
    g = _rng(seed)
    Q = _pd(B, n, g)
    G = torch.randn(B, m, n, generator=g, dtype=F64)
    z = torch.randn(B, n, generator=g, dtype=F64)
    k = min(m, n + 2)  # rows through z*: past n, so the vertex is degenerate
    slack = torch.rand(B, m, generator=g, dtype=F64) + 0.1
    slack[:, :k] = 0.0
    h = _mv(G, z) + slack
    lam = torch.rand(B, m, generator=g, dtype=F64) + 0.1
    lam[:, k // 2:] = 0.0  # half of the rows through z* carry no multiplier
    lam[:, min(k // 2, n):] = 0.0  # at most n positive multipliers: a well-defined optimum
    p = -_mv(Q, z) - _mv(G.mT, lam)
    h = h + 1e-9 * torch.rand(B, m, generator=g, dtype=F64) * h.abs().clamp(min=1)
    return Q, p, G, h, *_no_eq(B, n)


def redundant_equalities(B: int, n: int, m: int, seed: int = 0, q: int = 2) -> Problems:
    """Random feasible rows and ``q`` equality rows ``a``, each repeated as ``2 a`` (with
    ``2 b``): the equality rows are linearly dependent but consistent."""
    Q, p, G, h, A, b = random_feasible(B, n, m, seed, q)
    return Q, p, G, h, torch.cat([A, 2 * A], 1), torch.cat([b, 2 * b], 1)


def nearly_parallel(B: int, n: int, m: int, seed: int = 0, gap: float = 1e-6) -> Problems:
    """Random feasible rows in pairs ``g`` and ``g + gap d`` (``|d| = |g|``, ``h`` shifted
    alike): every row has a neighbour ``gap`` away in direction."""
    g = _rng(seed)
    Q, p = _pd(B, n, g), 2 * torch.randn(B, n, generator=g, dtype=F64)
    half = (m + 1) // 2
    G0 = torch.randn(B, half, n, generator=g, dtype=F64)
    d = torch.randn(B, half, n, generator=g, dtype=F64)
    d = d * (G0.norm(dim=2, keepdim=True) / d.norm(dim=2, keepdim=True))
    G = torch.cat([G0, G0 + gap * d], 1)[:, :m]
    z0 = torch.randn(B, n, generator=g, dtype=F64)
    s0 = torch.rand(B, half, generator=g, dtype=F64)
    s = torch.cat([s0, s0 + gap * torch.rand(B, half, generator=g, dtype=F64)], 1)[:, :m]
    return Q, p, G, _mv(G, z0) + s, *_no_eq(B, n)


FAMILIES = {
    "random": random_feasible,
    "clustered": clustered,
    "near-degenerate": near_degenerate,
    "redundant equalities": redundant_equalities,
    "nearly parallel": nearly_parallel,
}
