"""Tests for attclf.qp.tensor_solve: per-problem status, gradients, and tracing by
torch.export and both ONNX exporters (checked in onnxruntime on inputs the trace never saw)."""

from __future__ import annotations

import io
import warnings

import numpy as np
import pytest
import torch

from attclf.qp import solve_qp, solve_qp_full, tensor_solve

F64 = torch.float64


def problems(seed: int, B: int = 6, n: int = 3, m: int = 5):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(B, n, n, generator=g, dtype=F64)
    Q = A @ A.mT + 0.1 * torch.eye(n, dtype=F64)
    p = 2 * torch.randn(B, n, generator=g, dtype=F64)
    G = torch.randn(B, m, n, generator=g, dtype=F64)
    h = (G @ torch.randn(B, n, 1, generator=g, dtype=F64))[..., 0] + torch.rand(B, m, generator=g, dtype=F64)
    return Q, p, G, h


class Solver(torch.nn.Module):
    def forward(self, Q, p, G, h):
        return tensor_solve(Q, p, G, h)


def test_tensor_solve_equals_both_paths_and_flags_failures():
    Q, p, G, h = problems(0)
    z, ok = tensor_solve(Q, p, G, h)
    assert ok.dtype == torch.bool and ok.all()
    assert torch.equal(z, solve_qp(Q, p, G, h, path="tensor"))
    torch.testing.assert_close(z, solve_qp(Q, p, G, h, path="kernel"), rtol=0, atol=1e-12)
    # one infeasible problem (z0 <= -1 and -z0 <= -1), one with NaN, one with Q not PD
    G[1, 0], h[1, 0], G[1, 1], h[1, 1] = torch.tensor([1.0, 0, 0]), -1.0, torch.tensor([-1.0, 0, 0]), -1.0
    p[2, 0] = float("nan")
    Q[4] = -Q[4]
    z2, ok2 = tensor_solve(Q, p, G, h)
    assert ok2.tolist() == [True, False, False, True, False, True]
    assert z2[~ok2].isnan().all()
    assert torch.equal(z2[ok2], z[ok2])
    z1, ok1 = tensor_solve(Q[0], p[0], G[0], h[0])
    assert z1.shape == (3,) and ok1.shape == () and bool(ok1)


def test_tensor_solve_gradcheck():
    args = [x[:2].clone().requires_grad_() for x in problems(1)]
    assert torch.autograd.gradcheck(lambda *a: tensor_solve(*a)[0], args, atol=1e-6, rtol=1e-5)
    z, _ = tensor_solve(*args)
    ref = [x.detach().clone().requires_grad_() for x in args]
    solve_qp_full(*ref, path="kernel").z.sum().backward()
    z.sum().backward()
    for a, b in zip(args, ref):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-9, atol=1e-10)


def _session(model: bytes):
    import onnxruntime as ort

    return ort.InferenceSession(model, providers=["CPUExecutionProvider"])


def _check_onnx(model: bytes, seed: int) -> None:
    session = _session(model)
    new = problems(seed)
    z, ok = session.run(None, {i.name: x.numpy() for i, x in zip(session.get_inputs(), new)})
    ref, ref_ok = tensor_solve(*new)
    assert ok.all() and np.array_equal(ok, ref_ok.numpy())
    np.testing.assert_allclose(z, ref.numpy(), rtol=0, atol=1e-12)


def test_torch_export_and_dynamo_onnx_follow_new_inputs():
    from attclf.qp import _tensor

    _tensor._tree.cache_clear()  # the first call of a size may come from inside the tracer
    program = torch.export.export(Solver(), problems(2))
    new = problems(3)
    z, ok = program.module()(*new)
    ref, ref_ok = tensor_solve(*new)
    assert torch.equal(ok, ref_ok) and ok.all()
    torch.testing.assert_close(z, ref, rtol=0, atol=1e-12)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        onnx_program = torch.onnx.export(program, dynamo=True, verbose=False, optimize=False)
    _check_onnx(onnx_program.model_proto.SerializeToString(), 4)


def test_torchscript_onnx_export_follows_new_inputs():
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(Solver(), problems(2), buffer, dynamo=False, opset_version=17)
    _check_onnx(buffer.getvalue(), 4)


@pytest.mark.parametrize("path", ["auto", "kernel", "tensor"])
def test_solve_qp_refuses_to_be_traced(path):
    class Regular(torch.nn.Module):
        def forward(self, Q, p, G, h):
            return solve_qp(Q, p, G, h, path=path)

    args = problems(5)
    with pytest.raises(RuntimeError, match="use attclf.qp.tensor_solve"):
        torch.export.export(Regular(), args)
    with pytest.raises(RuntimeError, match="cannot be traced by torch.jit.trace"):
        torch.jit.trace(Regular(), args)


def test_chunked_batches_equal_the_whole_batch(monkeypatch):
    from attclf.qp import _tensor
    from attclf.qp._problems import random_feasible

    args = [x.requires_grad_() for x in random_feasible(30, 3, 5, seed=21)[:4]]
    w = torch.randn(30, 3, dtype=torch.float64)
    whole = solve_qp_full(*args, path="tensor")
    grads_whole = torch.autograd.grad((whole.z * w).sum(), args)
    monkeypatch.setattr(_tensor, "CHUNK", 7)  # 5 chunks, the last one short
    chunked = solve_qp_full(*args, path="tensor")
    grads_chunked = torch.autograd.grad((chunked.z * w).sum(), args)
    assert torch.equal(whole.active, chunked.active) and chunked.ok.all()
    # the same arithmetic; only the vector loops' tails differ (round-off)
    for a, b in zip((whole.z, whole.lam, *grads_whole), (chunked.z, chunked.lam, *grads_chunked)):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
