"""``solve_qp`` and its variants: the path choice, the kernel path's autograd node, errors."""

from __future__ import annotations

from typing import Literal, NamedTuple

import numpy as np
import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from attclf.qp import _kernel, _tensor
from attclf.qp._diagnose import diagnose
from attclf.qp._errors import QPInputError
from attclf.qp._inputs import broadcast, check_candidate_count
from attclf.qp._tolerances import DEFAULT_TOLERANCES, QPTolerances

Path = Literal["auto", "kernel", "tensor"]
_PATHS = ("auto", "kernel", "tensor")


class QPSolution(NamedTuple):
    """Solution of a batch of QPs.

    Attributes:
        z: minimiser, ``(B, n)`` (``(n,)`` for unbatched inputs).
        lam: multipliers of ``G z <= h``, ``(B, m)``; zero off the active set.
        active: ``(B, m)`` bool, the active set S used for the solution and its gradient:
            linearly independent rows with ``G_S z = h_S``. A row that is active with zero
            multiplier is normally not in S.
    """

    z: Tensor
    lam: Tensor
    active: Tensor


def solve_qp(Q: Tensor, p: Tensor, G: Tensor, h: Tensor, *, path: Path = "auto",
             tolerances: QPTolerances = DEFAULT_TOLERANCES) -> Tensor:
    """Solve ``min 0.5 z'Qz + p'z  s.t.  G z <= h`` for a batch of small QPs.

    Args:
        Q: ``(B, n, n)`` or ``(n, n)``, positive definite (only its symmetric part is used).
        p: ``(B, n)`` or ``(n,)``.
        G: ``(B, m, n)`` or ``(m, n)``.
        h: ``(B, m)`` or ``(m,)``.
            Unbatched arguments broadcast against batched ones; all share dtype (float32 or
            float64) and device.
        path: ``"kernel"`` (the compiled CPU loop, numba), ``"tensor"`` (batched torch ops,
            any device) or ``"auto"``: the kernel for CPU tensors when numba is available, the
            tensor path otherwise. Both give the same answer and gradients.
        tolerances: see :class:`QPTolerances`.

    Returns:
        z, ``(B, n)``, or ``(n,)`` if every argument is unbatched; differentiable w.r.t. all
        four inputs.

    Raises:
        QPInputError: bad shapes, dtypes, non-finite values, Q not positive definite.
        InfeasibleQPError: some problems have no feasible point (``.indices`` names them).
        QPSolverError: numerical failure on a feasible problem.
        RuntimeError: called under ``torch.jit.trace``, ``torch.export`` or
            ``torch.onnx.export`` (use :func:`attclf.qp.tensor_solve` there).
    """
    return solve_qp_full(Q, p, G, h, path=path, tolerances=tolerances).z


def solve_qp_full(Q: Tensor, p: Tensor, G: Tensor, h: Tensor, *, path: Path = "auto",
                  tolerances: QPTolerances = DEFAULT_TOLERANCES) -> QPSolution:
    """Like :func:`solve_qp` but also returns the multipliers and the active set."""
    Q, p, G, h, batched = broadcast(Q, p, G, h)
    use_kernel = _use_kernel(path, G)
    _refuse_tracing(use_kernel, G)
    if use_kernel:
        needs_grad = torch.is_grad_enabled() and any(x.requires_grad for x in (Q, p, G, h))
        # Without gradients (a control step) no autograd node: the same numbers, less overhead.
        z, lam, active, status = (_KernelQP.apply if needs_grad else _KernelQP.forward)(Q, p, G, h, tolerances)[:4]
    else:
        z, lam, active, status = _tensor.solve(Q, p, G, h, tolerances)
    if bool(status.any()):
        diagnose(Q, p, G, h, status, tolerances)
    if not batched:
        return QPSolution(z[0], lam[0], active[0])
    return QPSolution(z, lam, active)


def solve_qp_arrays(Q: np.ndarray, p: np.ndarray, G: np.ndarray, h: np.ndarray, *,
                    tolerances: QPTolerances = DEFAULT_TOLERANCES) -> np.ndarray:
    """:func:`solve_qp` for NumPy arrays, without gradients: the control-step entry point.

    Takes batched float arrays ``Q (B, n, n)``, ``p (B, n)``, ``G (B, m, n)``, ``h (B, m)``
    and returns ``z (B, n)`` float64. The kernel solves them; a failure (or bad shapes) goes
    through :func:`solve_qp`, so the answers, the checks and the errors are its own.
    """
    Q, p, G, h = (np.ascontiguousarray(x, dtype=np.float64) for x in (Q, p, G, h))
    B, m, n = G.shape if G.ndim == 3 else (0, 0, 0)
    if _kernel.AVAILABLE and B and m and n and (Q.shape, p.shape, h.shape) == ((B, n, n), (B, n), (B, m)):
        check_candidate_count(m, n)
        *_, z, _, _, status = _kernel.forward(Q, p, G, h, tolerances.kernel_args())
        if not status.any():
            return z
    with torch.no_grad():  # copies: inputs may be read-only views
        return solve_qp(*(torch.from_numpy(np.array(x)) for x in (Q, p, G, h)), tolerances=tolerances).numpy()


# --------------------------------------------------------------------------- paths


def _use_kernel(path: str, G: Tensor) -> bool:
    if path not in _PATHS:
        raise QPInputError(f"path must be one of {', '.join(map(repr, _PATHS))}, got {path!r}")
    on_cpu = G.device.type == "cpu"
    if path == "kernel" and not (on_cpu and _kernel.AVAILABLE):
        why = f"the inputs are on {G.device}" if _kernel.AVAILABLE else "numba is not installed"
        raise QPInputError(f"path='kernel' runs the compiled CPU loop, but {why}; use path='tensor'")
    return path == "kernel" or (path == "auto" and on_cpu and _kernel.AVAILABLE)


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


def _refuse_tracing(use_kernel: bool, G: Tensor) -> None:
    """The kernel runs NumPy code a tracer cannot see (it would bake in this example's
    answer), and ``solve_qp`` raises from a host-side check; a traced graph has neither."""
    tracer = _tracer(G)
    if tracer is None or (tracer == "torch.compile" and not use_kernel):
        return
    what = "the kernel path (compiled NumPy code, invisible to a tracer)" if use_kernel else \
        "a host-side check of every problem"
    raise RuntimeError(f"attclf.qp.solve_qp runs {what} and cannot be traced by {tracer}; "
                       "use attclf.qp.tensor_solve(Q, p, G, h) -> (z, ok) there")


def _array(x: Tensor) -> np.ndarray:
    """``x`` as a C-contiguous float64 array (the kernel's one compiled signature)."""
    return np.ascontiguousarray(x.detach().numpy(), dtype=np.float64)


_NP_DTYPE = {torch.float32: np.float32, torch.float64: np.float64}


class _KernelQP(torch.autograd.Function):
    """Batch-first ``(Q, p, G, h, tol) -> (z, lam, active, status, *saved)`` on the kernel;
    ``saved`` are the kernel's own arrays, which its backward pass reads."""

    @staticmethod
    def forward(Q: Tensor, p: Tensor, G: Tensor, h: Tensor, tol: QPTolerances):  # type: ignore[override]
        found = _kernel.forward(_array(Q), _array(p), _array(G), _array(h), tol.kernel_args())
        z, lam, best, status = found[4], found[5], found[6], found[7]
        m, n = lam.shape[1], z.shape[1]
        active = _kernel.node_tables(m, min(m, n))[4][best]
        dtype = _NP_DTYPE[Q.dtype]
        # copies for the caller: the backward pass keeps the kernel's arrays
        return (torch.from_numpy(z.astype(dtype)), torch.from_numpy(lam.astype(dtype)), torch.from_numpy(active),
                torch.from_numpy(status), *(torch.from_numpy(a) for a in found[:7]))

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:  # type: ignore[override]
        ctx.kernel = output[4:]  # arrays of our own: nothing else holds or changes them
        ctx.mark_non_differentiable(*output[2:])

    @staticmethod
    @once_differentiable
    def backward(ctx, gz: Tensor, glam: Tensor, *_unused: Tensor):  # type: ignore[override]
        grads = _kernel.backward(*(t.numpy() for t in ctx.kernel), _array(gz), _array(glam))
        return (*(torch.from_numpy(g).to(gz.dtype) for g in grads), None)
