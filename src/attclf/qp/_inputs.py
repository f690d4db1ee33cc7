"""Validation and broadcasting of the solver's inputs (shapes only: no host synchronisation)."""

from __future__ import annotations

import math
import warnings

import torch
from torch import Tensor

from attclf.qp._errors import QPInputError
from attclf.qp._tolerances import MAX_CANDIDATES


def broadcast(Q: Tensor, p: Tensor, G: Tensor | None, h: Tensor | None) -> tuple[Tensor, Tensor, Tensor, Tensor, bool]:
    """Validate shapes/dtypes and broadcast to ``(B, n, n), (B, n), (B, m, n), (B, m)``.

    Returns the four tensors and whether any input had a batch dimension.
    """
    args: dict[str, Tensor] = {}
    for name, x in (("Q", Q), ("p", p), ("G", G), ("h", h)):
        if not isinstance(x, Tensor):
            raise QPInputError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
        args[name] = x
        if x.dtype not in (torch.float32, torch.float64):
            raise QPInputError(f"{name} must be float32 or float64, got {x.dtype}")
    if len({x.dtype for x in args.values()}) > 1 or len({x.device for x in args.values()}) > 1:
        desc = ", ".join(f"{k}: {x.dtype} on {x.device}" for k, x in args.items())
        raise QPInputError(f"Q, p, G, h must share dtype and device, got {desc}")
    with warnings.catch_warnings():
        # The TorchScript-based ONNX exporter traces sizes as tensors; these checks are on the
        # example's shapes, which the exported graph has too.
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        shapes = {k: tuple(int(d) for d in x.shape) for k, x in args.items()}
    Q, p, G, h = _broadcast(args, shapes)
    return Q, p, G, h, any(len(s) == (3 if k in "QG" else 2) for k, s in shapes.items())


def _broadcast(args: dict[str, Tensor], dims: dict[str, tuple[int, ...]]) -> tuple[Tensor, ...]:
    Q, p, G, h = (dims[k] for k in "QpGh")
    if len(Q) not in (2, 3) or Q[-1] != Q[-2] or Q[-1] == 0:
        raise QPInputError(f"Q: expected shape (n, n) or (B, n, n) with n >= 1, got {Q}")
    n = Q[-1]
    src = f"n={n} from Q {Q}"
    if len(p) not in (1, 2) or p[-1] != n:
        raise QPInputError(f"p: expected shape ({n},) or (B, {n}) ({src}), got {p}")
    if len(G) not in (2, 3) or G[-1] != n or G[-2] == 0:
        raise QPInputError(f"G: expected shape (m, {n}) or (B, m, {n}) with m >= 1 ({src}), got {G}")
    m = G[-2]
    if len(h) not in (1, 2) or h[-1] != m:
        raise QPInputError(f"h: expected shape ({m},) or (B, {m}) (m={m} from G {G}), got {h}")
    sizes = {s[0] for k, s in dims.items() if len(s) == (3 if k in "QG" else 2)}
    if len(sizes - {1}) > 1:
        desc = ", ".join(f"{k} {s}" for k, s in dims.items())
        raise QPInputError(f"batch sizes do not broadcast: {desc}")
    B = max(sizes, default=1)
    # expand only where needed: every expand is one more autograd node in the backward pass
    shapes = {"Q": (B, n, n), "p": (B, n), "G": (B, m, n), "h": (B, m)}
    return tuple(x if dims[k] == shapes[k] else x.expand(shapes[k]) for k, x in args.items())


def candidate_count(m: int, n: int) -> int:
    """Number of candidate active sets: subsets of at most ``min(m, n)`` of ``m`` rows."""
    return sum(math.comb(m, k) for k in range(min(m, n) + 1))


def check_candidate_count(m: int, n: int) -> None:
    count = candidate_count(m, n)
    if count > MAX_CANDIDATES:
        raise QPInputError(
            f"m={m} rows and n={n} variables give {count} candidate active sets "
            f"(limit {MAX_CANDIDATES}); this solver is for small QPs, use an iterative one"
        )


def _no_rows(x: Tensor | None, dims: int) -> bool:
    """No constraint rows in ``x`` (``dims`` = 2 for a matrix, 1 for a right side): None, or an
    empty tensor whose row axis is empty (qpth passes ``torch.Tensor()``; a batch of zero
    problems, ``(0, m, n)``, still has m rows)."""
    if x is None:
        return True
    if not isinstance(x, Tensor) or x.numel():
        return False
    return x.ndim < dims or x.shape[x.ndim - dims] == 0


def prepare(Q: Tensor, p: Tensor, G: Tensor | None, h: Tensor | None, A: Tensor | None,
            b: Tensor | None) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, bool, int]:
    """:func:`broadcast` with equality rows ``A z = b`` and empty ``G``/``h`` (qpth's signature).

    Returns ``Q (B,n,n), p (B,n), G (B,m,n), h (B,m), A (B,q,n), b (B,q)``, whether any input
    was batched, and the number of inequality rows given (when 0, ``G, h`` are one zero row
    ``0 z <= 1``, which no solution depends on).
    """
    if not isinstance(Q, Tensor) or Q.ndim not in (2, 3):
        broadcast(Q, p, G, h)  # raises the error for this Q
        raise AssertionError(f"broadcast accepted Q of shape {getattr(Q, 'shape', None)}")
    n = int(Q.shape[-1])
    m_given = 0 if _no_rows(G, 2) and _no_rows(h, 1) else None
    if m_given == 0:
        G, h = Q.new_zeros(1, n), Q.new_ones(1)
    Q, p, G, h, batched = broadcast(Q, p, G, h)
    B = G.shape[0]
    if _no_rows(A, 2) and _no_rows(b, 1):
        A, b = G.new_zeros(B, 0, n), G.new_zeros(B, 0)
    else:
        for name, x in (("A", A), ("b", b)):
            if not isinstance(x, Tensor):
                raise QPInputError(f"{name} must be a torch.Tensor (or None with the other), got {type(x).__name__}")
            if x.dtype != Q.dtype or x.device != Q.device:
                raise QPInputError(f"{name} must share dtype and device with Q ({Q.dtype} on {Q.device}), "
                                   f"got {x.dtype} on {x.device}")
        assert isinstance(A, Tensor) and isinstance(b, Tensor)  # (checked just above)
        if A.ndim not in (2, 3) or A.shape[-1] != n:
            raise QPInputError(f"A: expected shape (q, {n}) or (B, q, {n}) (n={n} from Q), got {tuple(A.shape)}")
        q = int(A.shape[-2])
        if b.ndim not in (1, 2) or b.shape[-1] != q:
            raise QPInputError(f"b: expected shape ({q},) or (B, {q}) (q={q} from A {tuple(A.shape)}), got {tuple(b.shape)}")
        sizes = {B} | {int(x.shape[0]) for x, k in ((A, 3), (b, 2)) if x.ndim == k}
        if len(sizes - {1}) > 1:
            raise QPInputError(f"batch sizes do not broadcast: Q, p, G, h give {B}, A {tuple(A.shape)}, b {tuple(b.shape)}")
        batched = batched or A.ndim == 3 or b.ndim == 2
        B2 = max(sizes)
        if B2 != B:
            Q, p, G, h = (x.expand(B2, *x.shape[1:]) for x in (Q, p, G, h))
        A, b = A.expand(B2, q, n), b.expand(B2, q)
    return Q, p, G, h, A, b, batched, (int(G.shape[1]) if m_given is None else 0)
