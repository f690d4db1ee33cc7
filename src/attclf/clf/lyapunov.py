"""Control Lyapunov functions with stability attention (att-CLFs), Sec. 4.1 and 5.2.

Two constructions:

* :func:`lane_keeping_clf` — the paper's lane-keeping att-CLF (Sec. 5.2) in closed form:
  ``V = (d + k1*xi1)^2 + c1*(mu + k2*xi2)^2`` with ``xi1 = d'`` and ``xi2 = mu'`` of eq. 12,
  and its Lie derivatives. This is the hot path of every CLF policy.
* :class:`StateFeedbackCLF` — the general state-feedback att-CLF of eq. 7 for any
  control-affine system ``xdot = f(x) + g(x) u``: pick outputs ``x_i`` and their relative
  degrees ``r_i``; the new states ``xi_{i,j}`` are the Lie derivatives ``L_f^j x_i`` and all
  Lie derivatives come from autograd.

Both return :class:`CLFTerms` ``(V, LfV, LgV)``; :func:`clf_constraint` turns them into the
QP row of eq. 9, ``LfV + LgV u + eps*V <= 0`` (with ``dz/dt = 0``: the observation is held
piece-wise constant between control steps, as in the paper).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from attclf.dynamics import TORCH_OPS, VehicleParams, slip_angle
from attclf.state import DELTA, MU, STATE_DIM, D, V


@dataclass
class CLFTerms:
    """A CLF value and its Lie derivatives at a batch of states.

    Attributes:
        V: ``(...)``, the CLF value.
        LfV: ``(...)``, ``dV/dx . f(x)``.
        LgV: ``(..., q)``, ``dV/dx . g(x)``.
    """

    V: Tensor
    LfV: Tensor
    LgV: Tensor

    def __iter__(self):
        return iter((self.V, self.LfV, self.LgV))


def clf_constraint(terms: CLFTerms, eps: Tensor | float) -> tuple[Tensor, Tensor]:
    """The CLF constraint of eq. 3 / eq. 9 as a QP row ``G u <= h``.

    Returns:
        ``G (..., q) = LgV`` and ``h (...) = -LfV - eps*V``.
    """
    return terms.LgV, -terms.LfV - eps * terms.V


def _check_attention(name: str, value: Tensor) -> None:
    if not torch.isfinite(value).all():
        raise ValueError(f"attention parameter {name} has non-finite entries")
    if (value <= 0).any():
        raise ValueError(f"attention parameter {name} must be positive (Sec. 4.1), got min {float(value.min()):.4g}")


def lane_keeping_clf(x: Tensor, kappa: Tensor | float, k1: Tensor | float, k2: Tensor | float,
                     c1: Tensor | float, params: VehicleParams = VehicleParams(),
                     check: bool = True) -> CLFTerms:
    """The lane-keeping att-CLF of Sec. 5.2 and its Lie derivatives, in closed form.

    ``V = (d + k1*xi1)^2 + c1*(mu + k2*xi2)^2`` with ``xi1 = v*sin(mu + beta)`` (= d') and
    ``xi2 = v/l_r*sin(beta) - kappa*v*cos(mu + beta)/(1 - d*kappa)`` (= mu'), kappa held
    constant over the control step. The control enters through ``v' = u_a`` and
    ``delta' = u_omega`` (eq. 12), so ``LgV = (dV/dv, dV/ddelta)``.

    Args:
        x: state ``(..., 5)`` = ``(s, d, mu, v, delta)``.
        kappa: curvature ``(...)`` [1/m].
        k1, k2: attention gains ``(...)`` [s], positive.
        c1: attention weight on the heading term ``(...)``, positive.
        params: vehicle geometry.
        check: validate attention parameters and the curvilinear singularity.

    Returns:
        :class:`CLFTerms` with ``V (...)``, ``LfV (...)``, ``LgV (..., 2)``.
    """
    if x.shape[-1:] != (STATE_DIM,):
        raise ValueError(f"state x must have shape (..., {STATE_DIM}), got {tuple(x.shape)}")
    as_t = lambda a: torch.as_tensor(a, dtype=x.dtype, device=x.device)  # noqa: E731
    kappa, k1, k2, c1 = as_t(kappa), as_t(k1), as_t(k2), as_t(c1)
    d, mu, v, delta = x[..., D], x[..., MU], x[..., V], x[..., DELTA]
    if check:
        for name, value in (("k1", k1), ("k2", k2), ("c1", c1)):
            _check_attention(name, value)
        denom_min = float((1 - d * kappa).min())
        if denom_min < params.singularity_margin:
            raise ValueError(f"1 - d*kappa = {denom_min:.4g} is below the singularity margin")

    V_, LfV, LgV_v, LgV_delta = lane_keeping_terms(d, mu, v, delta, kappa, k1, k2, c1, params)
    return CLFTerms(V_, LfV, torch.stack((LgV_v, LgV_delta), dim=-1))


def lane_keeping_terms(d, mu, v, delta, kappa, k1, k2, c1, params: VehicleParams = VehicleParams(), ops=TORCH_OPS):
    """:func:`lane_keeping_clf` component-wise over any math namespace ``ops``.

    The same closed form runs on torch tensors (``TORCH_OPS``, the differentiable path), NumPy
    arrays (``NUMPY_OPS``) and Python floats (``MATH_OPS``, a single control step, where each
    NumPy or torch call would cost more than the arithmetic). No checks: callers validate.

    Returns:
        ``(V, LfV, LgV_v, LgV_delta)``, each of the broadcast shape of the inputs.
    """
    a = params.l_r / params.wheelbase
    beta = slip_angle(delta, params, ops)
    tan_d = ops.tan(delta)
    dbeta = a / ops.cos(delta) ** 2 / (1 + (a * tan_d) ** 2)
    sin_mb, cos_mb = ops.sin(mu + beta), ops.cos(mu + beta)
    sin_b, cos_b = ops.sin(beta), ops.cos(beta)
    inv_D = 1 / (1 - d * kappa)

    xi1 = v * sin_mb
    xi2 = v / params.l_r * sin_b - kappa * v * cos_mb * inv_D

    # Partial derivatives of xi1 and xi2 w.r.t. (d, mu, v, delta); s does not enter.
    dxi1_dmu = v * cos_mb
    dxi1_dv = sin_mb
    dxi1_ddelta = v * cos_mb * dbeta
    dxi2_dd = -(kappa**2) * v * cos_mb * inv_D**2
    dxi2_dmu = kappa * v * sin_mb * inv_D
    dxi2_dv = sin_b / params.l_r - kappa * cos_mb * inv_D
    dxi2_ddelta = (v / params.l_r * cos_b + kappa * v * sin_mb * inv_D) * dbeta

    e1 = d + k1 * xi1
    e2 = mu + k2 * xi2
    V_ = e1**2 + c1 * e2**2
    # f moves d by xi1 and mu by xi2 (v and delta have zero drift), eq. 12.
    de1_f = xi1 + k1 * dxi1_dmu * xi2
    de2_f = xi2 + k2 * (dxi2_dd * xi1 + dxi2_dmu * xi2)
    LfV = 2 * e1 * de1_f + 2 * c1 * e2 * de2_f
    LgV_v = 2 * e1 * k1 * dxi1_dv + 2 * c1 * e2 * k2 * dxi2_dv
    LgV_delta = 2 * e1 * k1 * dxi1_ddelta + 2 * c1 * e2 * k2 * dxi2_ddelta
    return V_, LfV, LgV_v, LgV_delta


VectorField = Callable[[Tensor], Tensor]


class StateFeedbackCLF:
    """The state-feedback att-CLF of eq. 7 for any control-affine system.

    ``V(y, z) = sum_i c_i * (x_i + k_{i,1} xi_{i,1} + ... + k_{i,r_i-1} xi_{i,r_i-1})^2``
    where ``xi_{i,j} = L_f^j x_i`` (the j-th time derivative of output ``x_i``, which does not
    depend on ``u`` for ``j < r_i``). Theorem 2: any ``u`` with
    ``LfV + LgV u + eps*V <= 0`` drives the outputs to zero.

    Args:
        f: drift, ``x (..., n) -> (..., n)``, torch-differentiable.
        g: input matrix, ``x (..., n) -> (..., n, q)``.
        outputs: state indices ``i`` of the outputs to stabilize.
        relative_degrees: ``r_i >= 1`` for each output.
    """

    def __init__(self, f: VectorField, g: VectorField, outputs: Sequence[int],
                 relative_degrees: Sequence[int]) -> None:
        if len(outputs) != len(relative_degrees) or not outputs:
            raise ValueError(f"need one relative degree per output, got outputs={outputs}, "
                             f"relative_degrees={relative_degrees}")
        if any(r < 1 for r in relative_degrees):
            raise ValueError(f"relative degrees must be >= 1, got {relative_degrees}")
        self.f, self.g = f, g
        self.outputs = tuple(int(i) for i in outputs)
        self.relative_degrees = tuple(int(r) for r in relative_degrees)

    @property
    def num_gains(self) -> int:
        """Number of ``k_{i,j}``: ``n0 - m = sum_i (r_i - 1)``."""
        return sum(r - 1 for r in self.relative_degrees)

    def transformed_state(self, x: Tensor) -> list[list[Tensor]]:
        """``[[x_i, xi_{i,1}, ..., xi_{i,r_i-1}] for each output]``, each ``(...)``.

        Built with ``create_graph=True``, so further derivatives (the Lie derivatives of V)
        are available.
        """
        fx = self.f(x)
        chains = []
        for i, r in zip(self.outputs, self.relative_degrees):
            chain = [x[..., i]]
            for _ in range(r - 1):
                (grad,) = torch.autograd.grad(chain[-1].sum(), x, create_graph=True)
                chain.append((grad * fx).sum(-1))
            chains.append(chain)
        return chains

    def __call__(self, x: Tensor, c: Tensor, k: Tensor) -> CLFTerms:
        """Evaluate ``V``, ``LfV``, ``LgV`` at ``x``.

        Args:
            x: state ``(..., n)``.
            c: output weights ``c_i > 0``, ``(..., m)``.
            k: gains ``k_{i,j} > 0`` concatenated output by output, ``(..., num_gains)``.

        Returns:
            :class:`CLFTerms` with ``V (...)``, ``LfV (...)``, ``LgV (..., q)``; differentiable
            w.r.t. ``x``, ``c`` and ``k``.
        """
        m = len(self.outputs)
        if c.shape[-1:] != (m,):
            raise ValueError(f"c must have shape (..., {m}), got {tuple(c.shape)}")
        if k.shape[-1:] != (self.num_gains,):
            raise ValueError(f"k must have shape (..., {self.num_gains}), got {tuple(k.shape)}")
        _check_attention("c", c)
        if self.num_gains:
            _check_attention("k", k)
        with torch.enable_grad():
            x_ = x if x.requires_grad else x.detach().requires_grad_(True)
            chains = self.transformed_state(x_)
            V_ = torch.zeros(x.shape[:-1], dtype=x.dtype, device=x.device)
            offset = 0
            for i, chain in enumerate(chains):
                e = chain[0]
                for j, xi in enumerate(chain[1:]):
                    e = e + k[..., offset + j] * xi
                offset += len(chain) - 1
                V_ = V_ + c[..., i] * e**2
            (dV,) = torch.autograd.grad(V_.sum(), x_, create_graph=True)
            LfV = (dV * self.f(x_)).sum(-1)
            LgV = (dV.unsqueeze(-1) * self.g(x_)).sum(-2)
        return CLFTerms(V_, LfV, LgV)

    def lie_g_of_chain(self, x: Tensor) -> list[list[Tensor]]:
        """``L_g xi_{i,j}`` for ``j < r_i - 1``, each ``(..., q)``: these must vanish for the
        relative degrees to be right (a check for users defining new systems)."""
        with torch.enable_grad():
            x_ = x.detach().requires_grad_(True)
            gx = self.g(x_)
            out = []
            for chain in self.transformed_state(x_):
                row = []
                for xi in chain[:-1]:
                    (grad,) = torch.autograd.grad(xi.sum(), x_, create_graph=True)
                    row.append((grad.unsqueeze(-1) * gx).sum(-2))
                out.append(row)
        return out
