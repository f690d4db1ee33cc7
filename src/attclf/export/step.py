"""One control step of a trained policy as a graph-friendly module, the thing that is exported.

:class:`PolicyStep` wraps a :class:`attclf.policies.PolicyNet` and runs exactly its
arithmetic for one frame, with every piece of state explicit:

==================  ===================================================  ======================
kind                inputs                                               outputs
==================  ===================================================  ======================
``v_e2e``           image ``(B, 3, H, W)`` uint8, sensors ``(B, 2)``,    u, h_out, c_out
``e2e_clf``         h ``(1, B, L)``, c ``(1, B, L)`` float32
``e2e_clf_uref``
``att_clf_image``
``att_clf_state``   state ``(B, 5)`` = ``(d, mu, v, delta, kappa)``       u
==================  ===================================================  ======================

``B`` is the batch (cars, or frames, stepped at once; any size, the exported graphs keep it
dynamic: :attr:`PolicyStep.batch_axes`). ``sensors = (v, delta)`` [m/s, rad] are the car's
own sensors; ``u (B, 2) = (u_a, u_omega)`` [m/s^2, rad/s] float32; ``h, c`` are the LSTM
memory, batch on axis 1 as ``nn.LSTM`` keeps it (``L = lstm_hidden``; zeros at the first frame
of an episode give exactly the policy's fresh start). The network is the policy's own modules
(``net.heads``); the CLF-QP (Sec. 5.2, eq. 3 with eq. 9) is built from the heads with the
constants of the policy's own QP layer (``net.qp``, :class:`attclf.clf.AttCLFQP`) by the one
builder (:func:`attclf.clf.clf_qp_problem`) and solved in pure tensor ops (the tensor path of
:mod:`attclf.qp`, the solve of :func:`attclf.qp.tensor_solve`), so the graph holds the whole
controller. Where the QP is not solved to tolerance, or the state is at the curvilinear
singularity (``1 - d kappa`` below the margin), ``u`` is NaN: a deployment sees a failure,
never a silently wrong control.
"""

from __future__ import annotations

from typing import ClassVar

import torch
from torch import Tensor, nn

from attclf.clf import CLFTerms, clf_qp_problem, lane_keeping_terms
from attclf.export._ops import EXPORT_OPS
from attclf.policies import IMAGE_KINDS, HeadOutputs, PolicyInputs, PolicyNet
from attclf.qp import _tensor
from attclf.qp._tolerances import DEFAULT_TOLERANCES

# Largest batch the exported graphs are declared for: a bound lets torch.export decide branches
# on the size statically (B >= 1 is never an empty batch; at most 65 536 problems the tensor
# path solves in one piece), and it is far above any fleet or replay batch.
MAX_BATCH = 1 << 16


class PolicyStep(nn.Module):
    """Base of the two step modules; build one with :func:`policy_step`."""

    input_names: tuple[str, ...] = ()
    output_names: tuple[str, ...] = ()
    # the batch axis of every input and output, by name
    batch_axes: ClassVar[dict[str, int]] = {}

    def __init__(self, net: PolicyNet) -> None:
        super().__init__()
        self.net = net.eval()
        self.kind = net.kind

    def example_inputs(self, batch: int = 1, generator: torch.Generator | None = None) -> tuple[Tensor, ...]:
        """Random inputs of the right shapes and dtypes (a plausible state, not a real frame)."""
        raise NotImplementedError

    def dynamic_shapes(self) -> dict[str, dict[int, torch.export.Dim]]:
        """``torch.export``'s ``dynamic_shapes``: one dimension ``B`` (1 to :data:`MAX_BATCH`)
        on the batch axis of every input."""
        B = torch.export.Dim("B", min=1, max=MAX_BATCH)
        return {name: {self.batch_axes[name]: B} for name in self.input_names}

    def control(self, heads: HeadOutputs) -> Tensor:
        """``u (B, 1, 2)`` from the heads: the direct output (V-E2E) or the CLF-QP's."""
        if self.kind == "v_e2e":
            return _present(heads, "u_direct")[0]
        layer = self.net.qp  # the policy's own att-CLF QP layer: its constants, bounds and dtype
        cfg, dt = layer.config, layer.dtype
        *state, u_ref = _present(heads, "d_mean", "mu_mean", "v", "delta", "kappa_mean", "k1", "k2", "c1", "u_ref")
        lead, out_dtype = state[0].shape, state[0].dtype
        d, mu, v, delta, kappa, k1, k2, c1 = (t.reshape(-1).to(dt) for t in state)
        V, LfV, LgV_v, LgV_delta = lane_keeping_terms(d, mu, v, delta, kappa, k1, k2, c1, cfg.vehicle, EXPORT_OPS)
        terms = CLFTerms(V, LfV, torch.stack((LgV_v, LgV_delta), dim=-1))
        Q, p, G, h = clf_qp_problem(terms, u_ref.reshape(-1, 2).to(dt), cfg.clf.eps, cfg.vehicle,
                                    (cfg.clf.H_a, cfg.clf.H_omega), cfg.clf.slack_weight)
        # The tensor path's batch-first solve on the builder's (B, ...) matrices, which is what
        # tensor_solve runs after its broadcast; that broadcast reads the sizes as ints, which
        # would fix the exported batch to the example's.
        z, _, _, status, _ = _tensor.solve(Q, p, G, h, DEFAULT_TOLERANCES)
        ok = (status == _tensor.SOLVED) & (1 - d * kappa >= cfg.vehicle.singularity_margin)
        u = torch.where(ok.unsqueeze(-1), z[:, :2], torch.full_like(z[:, :2], float("nan")))
        return u.to(out_dtype).reshape(*lead, 2)


class ImagePolicyStep(PolicyStep):
    """``(image, sensors, h, c) -> (u, h_out, c_out)`` for V-E2E, E2E-CLF and att-CLF (image)."""

    input_names = ("image", "sensors", "h", "c")
    output_names = ("u", "h_out", "c_out")
    batch_axes: ClassVar[dict[str, int]] = {"image": 0, "sensors": 0, "h": 1, "c": 1, "u": 0, "h_out": 1, "c_out": 1}

    def example_inputs(self, batch: int = 1, generator: torch.Generator | None = None) -> tuple[Tensor, ...]:
        if batch < 1:
            raise ValueError(f"batch must be >= 1, got {batch}")
        g, bc = generator, self.net.config.backbone
        image = torch.randint(0, 256, (batch, 3, bc.height, bc.width), dtype=torch.uint8, generator=g)
        sensors = torch.stack((8 + 4 * torch.rand(batch, generator=g), 0.1 * torch.randn(batch, generator=g)), -1)
        h = 0.1 * torch.randn(1, batch, bc.lstm_hidden, generator=g)
        c = 0.1 * torch.randn(1, batch, bc.lstm_hidden, generator=g)
        return image, sensors, h, c

    def forward(self, image: Tensor, sensors: Tensor, h: Tensor, c: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        inputs = PolicyInputs(sensors=sensors.unsqueeze(1), image=image.unsqueeze(1))
        heads, memory = self.net.heads(inputs, (h, c))
        if memory is None:
            raise AssertionError(f"policy {self.kind!r} returned no LSTM state")
        return self.control(heads).squeeze(1), memory[0], memory[1]


class StatePolicyStep(PolicyStep):
    """``state -> u`` for att-CLF (state), which has no memory."""

    input_names = ("state",)
    output_names = ("u",)
    batch_axes: ClassVar[dict[str, int]] = {"state": 0, "u": 0}

    def example_inputs(self, batch: int = 1, generator: torch.Generator | None = None) -> tuple[Tensor, ...]:
        if batch < 1:
            raise ValueError(f"batch must be >= 1, got {batch}")
        g = generator
        scale = torch.tensor([0.5, 0.1, 4.0, 0.1, 0.02])
        return (torch.randn(batch, 5, generator=g) * scale + torch.tensor([0.0, 0.0, 10.0, 0.0, 0.0]),)

    def forward(self, state: Tensor) -> Tensor:
        s = state.unsqueeze(1)
        heads, _ = self.net.heads(PolicyInputs(sensors=s[..., 2:4], state=s))
        return self.control(heads).squeeze(1)


def _present(heads: HeadOutputs, *names: str) -> list[Tensor]:
    """The named head outputs; a clear error if the policy did not produce one."""
    values = [getattr(heads, n) for n in names]
    missing = [n for n, v in zip(names, values) if v is None]
    if missing:
        raise ValueError(f"the exported control needs head outputs {missing}, which are None")
    return values


def policy_step(net: PolicyNet) -> PolicyStep:
    """The step module of ``net``'s kind."""
    return ImagePolicyStep(net) if net.kind in IMAGE_KINDS else StatePolicyStep(net)
