"""Tests for attclf.policies.att_clf_qp: the no-gradient path (floats / NumPy, kernel QP) equals the
differentiable torch path, and checks the same things."""

import importlib

import pytest
import torch

from attclf.policies.att_clf_qp import att_clf_qp

module = importlib.import_module("attclf.policies.att_clf_qp")  # the package re-exports the function

F64 = torch.float64


def frames(n: int, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    u = lambda lo, hi: lo + (hi - lo) * torch.rand(n, generator=g, dtype=F64)  # noqa: E731
    return dict(d=u(-1.5, 1.5), mu=u(-0.3, 0.3), v=u(4, 12), delta=u(-0.4, 0.4), kappa=u(-0.1, 0.1),
                k1=u(0.1, 3), k2=u(0.1, 3), c1=u(0.1, 3), u_ref=torch.stack((u(-7, 7), u(-1, 1)), -1))


@pytest.mark.parametrize("n", [1, 7, 64, 300])
def test_no_grad_path_equals_the_differentiable_path(n, monkeypatch):
    calls = []
    inner = module._solve_without_grad
    monkeypatch.setattr(module, "_solve_without_grad", lambda *a: calls.append(1) or inner(*a))
    args = frames(n, seed=n)
    with torch.no_grad():
        u_fast, slack_fast = att_clf_qp(**args)
    assert len(calls) == 1
    grad_args = {k: v.clone().requires_grad_() for k, v in args.items()}
    u_ref, slack_ref = att_clf_qp(**grad_args)
    assert u_fast.shape == (n, 2) and slack_fast.shape == (n,)
    # Same closed form and QP, different op order (torch vs NumPy/floats): round-off only. On
    # frames with a huge slack (~500) and both bounds active that round-off can move the
    # choice between two active sets that agree within the solver's tie tolerance (1e-10
    # times the problem's scale), which moves u by a few 1e-9 and the slack by ~1e-9 relative.
    torch.testing.assert_close(u_fast, u_ref.detach(), rtol=1e-9, atol=1e-8)
    torch.testing.assert_close(slack_fast, slack_ref.detach(), rtol=1e-8, atol=1e-8)


def test_no_grad_path_float32_output_and_leading_shape():
    args = {k: v.reshape(2, 3, *v.shape[1:]).float() for k, v in frames(6, seed=3).items()}
    with torch.no_grad():
        u, slack = att_clf_qp(**args)
    assert u.dtype == torch.float32 and u.shape == (2, 3, 2) and slack.shape == (2, 3)


@pytest.mark.parametrize("n", [1, 5])
def test_no_grad_path_checks_singularity_attention_and_nan(n):
    with torch.no_grad():
        bad = frames(n)
        bad["d"][-1], bad["kappa"][-1] = 10.0, 0.1
        with pytest.raises(ValueError, match="singularity"):
            att_clf_qp(**bad)
        bad = frames(n)
        bad["k2"][-1] = -1.0
        with pytest.raises(ValueError, match="k2"):
            att_clf_qp(**bad)
        bad = frames(n)
        bad["u_ref"][-1, 0] = float("nan")
        with pytest.raises(ValueError, match="non-finite"):
            att_clf_qp(**bad)
