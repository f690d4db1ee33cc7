"""Tests for attclf.control.clf_qp: the QP's layout in torch and NumPy."""

import numpy as np
import torch

from attclf.clf import CLFTerms
from attclf.control.clf_qp import clf_qp_arrays, clf_qp_matrices
from attclf.dynamics import VehicleParams


def test_numpy_matrices_equal_torch_matrices():
    g = torch.Generator().manual_seed(0)
    B = 6
    V, LfV = torch.rand(B, generator=g, dtype=torch.float64), torch.randn(B, generator=g, dtype=torch.float64)
    LgV, u_ref = torch.randn(B, 2, generator=g, dtype=torch.float64), torch.randn(B, 2, generator=g, dtype=torch.float64)
    params = VehicleParams(u_a_max=5.0, u_omega_max=0.8)
    ref = clf_qp_matrices(CLFTerms(V, LfV, LgV), u_ref, 1.5, params, (2.0, 3.0), 50.0)
    ours = clf_qp_arrays(V.numpy(), LfV.numpy(), LgV.numpy(), u_ref.numpy(), 1.5, params, (2.0, 3.0), 50.0)
    for a, b in zip(ours, ref):
        assert a.shape == tuple(b.shape)
        np.testing.assert_array_equal(a, b.numpy())


def test_list_matrices_equal_torch_matrices():
    from attclf.control.clf_qp import clf_qp_lists

    params = VehicleParams(u_a_max=5.0, u_omega_max=0.8)
    V, LfV, LgV, u_ref = torch.tensor([0.7]), torch.tensor([-2.0]), torch.tensor([[0.3, -1.2]]), torch.tensor([[1.5, 0.1]])
    ref = clf_qp_matrices(CLFTerms(*(x.double() for x in (V, LfV, LgV))), u_ref.double(), 1.5, params, (2.0, 3.0), 50.0)
    ours = clf_qp_lists(float(V), float(LfV), LgV[0].tolist(), u_ref[0].tolist(), 1.5, params, (2.0, 3.0), 50.0)
    for a, b in zip(ours, ref):
        np.testing.assert_array_equal(np.array(a), b[0].numpy())
