"""``solve_qp`` and its variants: the path choice, the kernel path's autograd node, errors."""

from __future__ import annotations

from typing import Literal, NamedTuple

import numpy as np
import torch
from torch import Tensor
from torch._C._functorch import is_batchedtensor, is_functorch_wrapped_tensor, is_gradtrackingtensor
from torch.autograd.function import once_differentiable

from attclf.qp import _kernel, _tensor
from attclf.qp._diagnose import diagnose
from attclf.qp._errors import QPInputError
from attclf.qp._inputs import candidate_count, prepare
from attclf.qp._ipm import ipm_forward, ipm_solve
from attclf.qp._tolerances import DEFAULT_TOLERANCES, MAX_CANDIDATES, QPTolerances

SOLVED, NOT_FINITE, NOT_ACCURATE = _kernel.SOLVED, _kernel.NOT_FINITE, _kernel.NOT_ACCURATE

Path = Literal["auto", "kernel", "tensor", "ipm"]
_PATHS = ("auto", "kernel", "tensor", "ipm")
OnFailure = Literal["raise", "report"]


class QPSolution(NamedTuple):
    """Solution of a batch of QPs.

    Attributes:
        z: minimiser, ``(B, n)`` (``(n,)`` for unbatched inputs); NaN where not ``ok``.
        lam: multipliers of ``G z <= h``, ``(B, m)``; zero off the active set.
        active: ``(B, m)`` bool, the active set S used for the solution and its gradient:
            linearly independent rows with ``G_S z = h_S``. A row that is active with zero
            multiplier is normally not in S.
        nu: multipliers of ``A z = b``, ``(B, q)``.
        ok: ``(B,)`` bool, solved to tolerance (all True unless ``on_failure="report"``).
        residual: ``(B,)`` float64, the largest relative KKT residual of the solution
            (:func:`attclf.qp._checks.kkt_residual`; inf where no solution was found).
    """

    z: Tensor
    lam: Tensor
    active: Tensor
    nu: Tensor | None = None
    ok: Tensor | None = None
    residual: Tensor | None = None


def solve_qp(Q: Tensor, p: Tensor, G: Tensor | None, h: Tensor | None, A: Tensor | None = None,
             b: Tensor | None = None, *, path: Path = "auto",
             tolerances: QPTolerances = DEFAULT_TOLERANCES) -> Tensor:
    """Solve ``min 0.5 z'Qz + p'z  s.t.  G z <= h, A z = b`` for a batch of small QPs.

    Args:
        Q: ``(B, n, n)`` or ``(n, n)``, positive definite (only its symmetric part is used).
        p: ``(B, n)`` or ``(n,)``.
        G: ``(B, m, n)`` or ``(m, n)``; None or empty (with h) for no inequalities.
        h: ``(B, m)`` or ``(m,)``.
        A: ``(B, q, n)`` or ``(q, n)``, optional equality rows (None or empty for none).
        b: ``(B, q)`` or ``(q,)``.
            Unbatched arguments broadcast against batched ones; all share dtype (float32 or
            float64) and device. The positional order is qpth's ``QPFunction()(Q, p, G, h, A, b)``.
        path: ``"kernel"`` (the compiled CPU enumeration, numba), ``"tensor"`` (the
            enumeration as batched torch ops, any device), ``"ipm"`` (batched interior-point
            method with a polish, for problems past the enumeration's limit of
            ``MAX_CANDIDATES`` candidate active sets) or ``"auto"``: the kernel for CPU tensors
            when numba is available, else the tensor path, and the interior-point method past
            the limit. All give the same answer (to tolerance) and gradients.
        tolerances: see :class:`QPTolerances`.

    Returns:
        z, ``(B, n)``, or ``(n,)`` if every argument is unbatched; differentiable w.r.t. all
        inputs.

    Raises:
        QPInputError: bad shapes, dtypes, non-finite values, Q not positive definite.
        InfeasibleQPError: some problems have no feasible point (``.indices`` names them).
        QPSolverError: a feasible problem not solved to tolerance (names the batch indices and
            the relative KKT residual).
        RuntimeError: called under ``torch.jit.trace``, ``torch.export``, ``torch.onnx.export``
            or ``torch.func.vmap`` (use :func:`attclf.qp.tensor_solve` there).
    """
    return solve_qp_full(Q, p, G, h, A, b, path=path, tolerances=tolerances).z


def solve_qp_full(Q: Tensor, p: Tensor, G: Tensor | None, h: Tensor | None, A: Tensor | None = None,
                  b: Tensor | None = None, *, path: Path = "auto", tolerances: QPTolerances = DEFAULT_TOLERANCES,
                  on_failure: OnFailure = "raise") -> QPSolution:
    """Like :func:`solve_qp` but returns a :class:`QPSolution` (multipliers, active set, status).

    ``on_failure="report"`` raises nothing for a problem that was not solved: its ``ok`` is
    False, its ``z`` NaN and its ``residual`` says how far it was (inf: no candidate at all).
    """
    if on_failure not in ("raise", "report"):
        raise QPInputError(f"on_failure must be 'raise' or 'report', got {on_failure!r}")
    Q, p, G, h, A, b, batched, m_given = prepare(Q, p, G, h, A, b)
    _B, m, n = G.shape
    q = A.shape[1]
    method = _method(path, G.device, candidate_count(m + 2 * q, n))
    _refuse_tracing(method, (Q, p, G, h, A, b))
    if method == "ipm":
        z, lam, nu, active, status, residual = _solve_ipm(Q, p, G, h, A, b, tolerances)
    else:
        # equality rows as two opposite inequalities: the enumeration handles parallel rows
        Ga, ha = (torch.cat([G, A, -A], 1), torch.cat([h, b, -b], 1)) if q else (G, h)
        if method == "kernel":
            needs_grad = torch.is_grad_enabled() and any(x.requires_grad or is_gradtrackingtensor(x) for x in (Q, p, Ga, ha))
            # Without gradients (a control step) no autograd node: the same numbers, less overhead.
            out = (_KernelQP.apply if needs_grad else _KernelQP.forward)(Q, p, Ga, ha, tolerances)[:5]
        else:
            out = _tensor.solve(Q, p, Ga, ha, tolerances)
        z, lam_a, active_a, status, residual = out
        lam, nu, active = lam_a[:, :m], lam_a[:, m:m + q] - lam_a[:, m + q:], active_a[:, :m]
        if bool((status == NOT_ACCURATE).any()):
            z, lam, nu, active, status, residual = _retry_with_ipm(
                (Q, p, G, h, A, b), (z, lam, nu, active, status, residual), tolerances)
    ok = status == SOLVED
    if not bool(ok.all()):
        if on_failure == "raise":
            diagnose(Q, p, G, h, status, residual, tolerances, A, b, rows=m_given > 0)
        z = torch.where(ok[:, None], z, torch.nan)
    if m_given == 0:  # the stand-in row
        lam, active = lam[:, :0], active[:, :0]
    if not batched:
        z, lam, active, nu, ok, residual = (x[0] for x in (z, lam, active, nu, ok, residual))
    return QPSolution(z, lam, active, nu, ok, residual)


def solve_qp_arrays(Q: np.ndarray, p: np.ndarray, G: np.ndarray, h: np.ndarray, *,
                    tolerances: QPTolerances = DEFAULT_TOLERANCES) -> np.ndarray:
    """:func:`solve_qp` for NumPy arrays, without gradients: the control-step entry point.

    Takes batched float arrays ``Q (B, n, n)``, ``p (B, n)``, ``G (B, m, n)``, ``h (B, m)``
    and returns ``z (B, n)`` float64. The kernel solves them; a failure (or bad shapes) goes
    through :func:`solve_qp`, so the answers, the checks and the errors are its own.
    """
    Q, p, G, h = (np.ascontiguousarray(x, dtype=np.float64) for x in (Q, p, G, h))
    B, m, n = G.shape if G.ndim == 3 else (0, 0, 0)
    if _kernel.AVAILABLE and B and m and n and (Q.shape, p.shape, h.shape) == ((B, n, n), (B, n), (B, m)) \
            and candidate_count(m, n) <= MAX_CANDIDATES:
        found = _kernel.forward(Q, p, G, h, tolerances.kernel_args())
        if not found[7].any():
            return found[4]
    with torch.no_grad():  # copies: inputs may be read-only views
        return solve_qp(*(torch.from_numpy(np.array(x)) for x in (Q, p, G, h)), tolerances=tolerances).numpy()


# --------------------------------------------------------------------------- interior point


def _solve_ipm(Q, p, G, h, A, b, tol: QPTolerances) -> tuple[Tensor, ...]:
    """The interior-point path: ``z, lam, nu, active, status, residual`` (inputs' dtype)."""
    f64 = torch.float64
    args = [x.to(f64) for x in (Q, p, G, h, A, b)]
    args[0] = 0.5 * (args[0] + args[0].mT)
    # one sum per problem: a non-finite entry makes it non-finite
    finite = sum(x.flatten(1).sum(1) for x in args).isfinite()  # type: ignore[union-attr]
    if not bool(finite.all()):
        args = [torch.where(finite.view(-1, *[1] * (x.ndim - 1)), x, 0.0) for x in args]
    needs_grad = torch.is_grad_enabled() and any(x.requires_grad or is_gradtrackingtensor(x) for x in args)
    # without gradients no autograd node (as on the kernel path): the same numbers, less overhead
    Q64, p64, G64, h64, A64, b64 = args
    z, lam, nu, active, _, residual = (ipm_solve if needs_grad else ipm_forward)(Q64, p64, G64, h64, A64, b64, tol)
    status = torch.where(~finite, NOT_FINITE, torch.where(residual <= tol.residual, SOLVED, NOT_ACCURATE)).to(torch.int8)
    residual = torch.where(finite, residual, torch.inf)
    dtype = Q.dtype
    return z.to(dtype), lam.to(dtype), nu.to(dtype), active, status, residual


def _retry_with_ipm(data: tuple[Tensor, ...], found: tuple[Tensor, ...], tol: QPTolerances) -> tuple[Tensor, ...]:
    """The problems whose enumeration result failed the absolute check (badly scaled data,
    where ``Q^{-1}`` loses the small terms) solved again by the interior-point path, which
    works on the data themselves; its results replace those that then pass."""
    status = found[4]
    idx = torch.nonzero(status == NOT_ACCURATE).flatten()
    Qs, ps, Gs, hs, As, bs = (x.index_select(0, idx) for x in data)
    again = _solve_ipm(Qs, ps, Gs, hs, As, bs, tol)
    better = torch.zeros_like(status, dtype=torch.bool).index_fill(0, idx[again[4] == SOLVED], True)
    out = []
    for old, new in zip(found, again):
        full = torch.zeros_like(old).index_copy(0, idx, new.to(old.dtype))
        out.append(torch.where(better.view(-1, *[1] * (old.ndim - 1)), full, old))
    return tuple(out)


# --------------------------------------------------------------------------- paths


def _method(path: str, device: torch.device, candidates: int) -> str:
    """The path that runs: "kernel", "tensor" or "ipm"."""
    if path not in _PATHS:
        raise QPInputError(f"path must be one of {', '.join(map(repr, _PATHS))}, got {path!r}")
    on_cpu = device.type == "cpu"
    if path == "kernel" and not (on_cpu and _kernel.AVAILABLE):
        why = f"the inputs are on {device}" if _kernel.AVAILABLE else "numba is not installed"
        raise QPInputError(f"path='kernel' runs the compiled CPU loop, but {why}; use path='tensor'")
    if path == "auto":
        if candidates > MAX_CANDIDATES:
            return "ipm"
        return "kernel" if on_cpu and _kernel.AVAILABLE else "tensor"
    if path in ("kernel", "tensor") and candidates > MAX_CANDIDATES:
        raise QPInputError(
            f"path={path!r} enumerates {candidates} candidate active sets (limit {MAX_CANDIDATES}); "
            "use path='ipm' or 'auto'")
    return path


def _tracer(x: Tensor) -> str | None:
    """The tracer or exporter running now, if any."""
    from torch._subclasses.fake_tensor import is_fake

    if torch.jit.is_tracing():
        return "torch.jit.trace"
    if torch.onnx.is_in_onnx_export():
        return "torch.onnx.export"
    if torch.compiler.is_exporting() or is_fake(x):
        return "torch.export"
    if torch.compiler.is_compiling():
        return "torch.compile"
    return None


def _refuse_tracing(method: str, inputs: tuple[Tensor, ...]) -> None:
    """The kernel runs NumPy code a tracer cannot see (it would bake in this example's
    answer), and ``solve_qp`` raises from a host-side check; a traced graph has neither, and
    neither has a function under ``torch.func.vmap`` (which also cannot raise per problem)."""
    tracer = "torch.func.vmap" if any(is_batchedtensor(x) for x in inputs) else _tracer(inputs[2])
    if tracer is None or (tracer == "torch.compile" and method != "kernel"):
        return
    what = "the kernel path (compiled NumPy code, invisible to a tracer)" if method == "kernel" else \
        "a host-side check of every problem"
    raise RuntimeError(f"attclf.qp.solve_qp runs {what} and cannot be traced by {tracer}; "
                       "use attclf.qp.tensor_solve(Q, p, G, h) -> (z, ok) there (or pass the batch as the "
                       "leading dimension instead of vmapping)")


def _array(x: Tensor) -> np.ndarray:
    """``x`` as a C-contiguous float64 array (the kernel's one compiled signature)."""
    return np.ascontiguousarray(x.detach().numpy(), dtype=np.float64)


_NP_DTYPE = {torch.float32: np.float32, torch.float64: np.float64}


class _KernelQP(torch.autograd.Function):
    """Batch-first ``(Q, p, G, h, tol) -> (z, lam, active, status, residual, *saved)`` on the kernel;
    ``saved`` are the kernel's own arrays, which its backward pass reads."""

    @staticmethod
    def forward(Q: Tensor, p: Tensor, G: Tensor, h: Tensor, tol: QPTolerances):
        found = _kernel.forward(_array(Q), _array(p), _array(G), _array(h), tol.kernel_args())
        z, lam, best, status, residual = found[4:]
        m, n = lam.shape[1], z.shape[1]
        active = _kernel.node_tables(m, min(m, n))[4][best]
        dtype = _NP_DTYPE[Q.dtype]
        # copies for the caller: the backward pass keeps the kernel's arrays
        return (torch.from_numpy(z.astype(dtype)), torch.from_numpy(lam.astype(dtype)), torch.from_numpy(active),
                torch.from_numpy(status), torch.from_numpy(residual), *(torch.from_numpy(a) for a in found[:7]))

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        ctx.save_for_backward(*output[5:])  # the kernel's own arrays: nothing else changes them
        ctx.mark_non_differentiable(*output[2:])

    @staticmethod
    @once_differentiable
    def backward(ctx, gz: Tensor, glam: Tensor, *_unused: Tensor):
        saved = ctx.saved_tensors
        if is_functorch_wrapped_tensor(saved[0]):
            # under torch.func the backward must be tensor ops: the tensor path's, on the
            # kernel's factors (batch last there)
            Qinv, Y, Mn, s, z, lam, best = saved
            m, n = lam.shape[1], z.shape[1]
            tree = _tensor._tree(m, min(m, n), z.device)
            grads = _tensor.backward(Qinv.permute(1, 2, 0), Y.permute(1, 2, 0), Mn.permute(1, 2, 0), s.T, z.T, lam.T,
                                     best, tree, gz, glam)
            return (*grads, None)
        Qinv, Y, Mn, s, z, lam, best = (t.numpy() for t in saved)
        arrays = _kernel.backward(Qinv, Y, Mn, s, z, lam, best, _array(gz), _array(glam))
        return (*(torch.from_numpy(g).to(gz.dtype) for g in arrays), None)
