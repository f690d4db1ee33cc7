"""Tests for attclf.clf.builder: the QP's layout against the rows written out in NumPy."""

import numpy as np
import pytest
import torch

from attclf.clf import CLFTerms, clf_qp_problem
from attclf.clf.builder import cbf_clf_qp_problem, clf_qp_arrays, relaxed_cbf_clf_qp_arrays
from attclf.dynamics import VehicleParams


def expected(V, LfV, LgV, u_ref, eps, H, w, P):
    B = V.shape[0]
    Q = np.zeros((B, 3, 3))
    Q[:, 0, 0], Q[:, 1, 1], Q[:, 2, 2] = H[:, 0], H[:, 1], w
    p = np.zeros((B, 3))
    p[:, :2] = -H * u_ref
    G = np.zeros((B, 5, 3))
    G[:, 0, :2], G[:, 0, 2] = LgV, -1.0
    G[:, 1:, :2] = ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0))
    h = np.empty((B, 5))
    h[:, 0] = -LfV - eps * V
    h[:, 1:] = (P.u_a_max, P.u_a_max, P.u_omega_max, P.u_omega_max)
    return Q, p, G, h


@pytest.mark.parametrize("per_problem", [False, True])
def test_matrices_equal_the_rows_written_out(per_problem):
    g = torch.Generator().manual_seed(0)
    B, f64 = 6, torch.float64
    V, LfV = torch.rand(B, generator=g, dtype=f64), torch.randn(B, generator=g, dtype=f64)
    LgV, u_ref = torch.randn(B, 2, generator=g, dtype=f64), torch.randn(B, 2, generator=g, dtype=f64)
    P = VehicleParams(u_a_max=5.0, u_omega_max=0.8)
    if per_problem:
        eps, H, w = 1 + torch.rand(B, dtype=f64, generator=g), 1 + torch.rand(B, 2, dtype=f64, generator=g), 50 + torch.rand(B, dtype=f64, generator=g)
        ref = expected(V.numpy(), LfV.numpy(), LgV.numpy(), u_ref.numpy(), eps.numpy(), H.numpy(), w.numpy(), P)
    else:
        eps, H, w = 1.5, (2.0, 3.0), 50.0
        ref = expected(V.numpy(), LfV.numpy(), LgV.numpy(), u_ref.numpy(), eps, np.array([[2.0, 3.0]]), w, P)
    ours = clf_qp_problem(CLFTerms(V, LfV, LgV), u_ref, eps, P, H, w)
    for a, b in zip(ours, ref):
        assert a.shape == b.shape
        np.testing.assert_array_equal(a.numpy(), b)


def test_bad_shapes_are_named():
    V = torch.zeros(3, dtype=torch.float64)
    with pytest.raises(ValueError, match="u_ref"):
        clf_qp_problem(CLFTerms(V, V, torch.zeros(3, 2, dtype=torch.float64)), torch.zeros(2, 2), 1.0)


def test_arrays_of_one_frame_equal_the_tensor_matrices():
    P, H, w, eps = VehicleParams(u_a_max=5.0, u_omega_max=0.8), (2.0, 3.0), 50.0, 1.5
    V, LfV, LgV, u_ref = 0.7, -1.3, (0.4, -2.1), (0.25, -0.6)
    f64 = torch.float64
    t = lambda *a: torch.tensor([a], dtype=f64)  # noqa: E731
    ref = clf_qp_problem(CLFTerms(t(V)[0], t(LfV)[0], t(*LgV)), t(*u_ref), eps, P, H, w)
    ours = clf_qp_arrays(V, LfV, LgV, u_ref, eps, P, H, w)
    for a, b in zip(ours, ref):
        assert a.dtype == np.float64 and a.flags.c_contiguous
        np.testing.assert_array_equal(a, b.numpy())


@pytest.mark.parametrize("K", [0, 1, 3])
def test_arrays_with_barrier_rows_equal_the_tensor_matrices(K):
    """The hard barrier rows appended to the one-frame arrays, and their relaxation by the shared
    slack, entry for entry against cbf_clf_qp_problem."""
    g = torch.Generator().manual_seed(K)
    f64 = torch.float64
    P, H, w, eps = VehicleParams(u_a_max=5.0, u_omega_max=0.8), (2.0, 3.0), 50.0, 1.5
    V, LfV = float(torch.rand(1, generator=g, dtype=f64)), float(torch.randn(1, generator=g, dtype=f64))
    LgV, u_ref = torch.randn(2, generator=g, dtype=f64).tolist(), torch.randn(2, generator=g, dtype=f64).tolist()
    G_cbf, h_cbf = torch.randn(1, K, 2, generator=g, dtype=f64), torch.randn(1, K, generator=g, dtype=f64)
    rows = [(*G_cbf[0, k].tolist(), float(h_cbf[0, k])) for k in range(K)]
    t = lambda *a: torch.tensor([a], dtype=f64)  # noqa: E731
    clf = clf_qp_problem(CLFTerms(t(V)[0], t(LfV)[0], t(*LgV)), t(*u_ref), eps, P, H, w)
    hard = clf_qp_arrays(V, LfV, tuple(LgV), tuple(u_ref), eps, P, H, w, rows)
    relaxed = relaxed_cbf_clf_qp_arrays(hard)
    for ours, ref in ((hard, cbf_clf_qp_problem(clf, G_cbf, h_cbf)),
                      (relaxed, cbf_clf_qp_problem(clf, G_cbf, h_cbf, cbf_slack=True))):
        for a, b in zip(ours, ref):
            assert a.dtype == np.float64 and a.flags.c_contiguous
            np.testing.assert_array_equal(a, b.numpy())
    assert relaxed[2].shape == (1, 5 + K + 1, 4)
    with pytest.raises(ValueError, match=r"G \(1, 5\+K, 3\)"):
        relaxed_cbf_clf_qp_arrays(relaxed)
