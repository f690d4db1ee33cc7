"""The policy as training sees it: what the QP of an image CLF policy is fed while it learns.

Deployment runs ``PolicyNet.forward`` (the QP on the network's own estimates). Training may
feed the QP differently, through :class:`Trainee`, without changing the policy:

* ``detach_estimates``: the QP reads the estimates of ``d, mu, kappa`` detached, so only the
  state losses (NLL / L2) train the estimate heads and they stay calibrated; the QP's
  gradient trains the attention, ``u_ref`` and the shared features through those.
* ``privilege`` ``a`` in [0, 1] (the privileged curriculum): the QP reads
  ``a * true + (1 - a) * estimate`` of ``d, mu, kappa``; ``a = 1`` is the oracle state.

Both only concern the image CLF policies (E2E-CLF, E2E-CLF + learned u_ref, att-CLF image);
V-E2E has no QP and att-CLF (state) reads the true state already. The loss always sees the heads' own estimates.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor, nn

from attclf.methods import ORACLE_NAMES, policy_kind
from attclf.policies.policies import PolicyInputs, PolicyNet, PolicyOutput

# Columns of the dataset's state (s, d, mu, v, delta, kappa) the QP's estimates stand for.
_TRUE = {"d_mean": 1, "mu_mean": 2, "kappa_mean": 5}
# The CLF policies whose QP reads their own estimates: those the oracle probe applies to.
QP_FED_KINDS = tuple(policy_kind(n) for n in ORACLE_NAMES)


def privilege(epoch: int, epochs: int) -> float:
    """The curriculum's weight of the true state at ``epoch`` (0-based): 1 at epoch 0, falling
    linearly to 0 at ``epochs`` and after (0 throughout when ``epochs`` is 0)."""
    return max(0.0, 1.0 - epoch / epochs) if epochs else 0.0


class Trainee(nn.Module):
    """``forward(inputs, state (B, T, 6)) -> PolicyOutput`` of ``net`` with its QP fed as
    configured (module docstring). Holds ``net``'s parameters, nothing of its own.

    Attributes:
        net: the policy.
        detach_estimates: the QP reads detached estimates.
        privilege: the true state's weight in what the QP reads, set per epoch by the loop.
    """

    def __init__(self, net: PolicyNet, detach_estimates: bool = False) -> None:
        super().__init__()
        self.net = net
        self.detach_estimates = detach_estimates
        self.privilege = 0.0

    def forward(self, inputs: PolicyInputs, state: Tensor) -> PolicyOutput:
        net = self.net
        if net.kind not in QP_FED_KINDS or not (self.detach_estimates or self.privilege > 0):
            return net(inputs)
        heads, hidden = net.heads(inputs)
        fed = {}
        for name, col in _TRUE.items():
            est = getattr(heads, name)
            if self.detach_estimates:
                est = est.detach()
            if self.privilege > 0:
                est = torch.lerp(est, state[..., col].to(est.dtype), self.privilege)
            fed[name] = est
        return PolicyOutput(net.control(dataclasses.replace(heads, **fed)), heads, hidden)
