"""Controllers built around a learned image policy's network: uncertainty propagation in place
of its QP (``NAME+up``, paper Sec. 4.2) and the oracle probe (``NAME+oracle``: the true
``d, mu, kappa`` in its QP). :func:`~attclf.evaluation.controllers.build_controller` builds them
from a spec."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from attclf.control.base import Observation
from attclf.dynamics import MU, D

__all__ = ["OracleController", "UncertaintyController", "oracle_heads"]


class UncertaintyController:
    """A learned image policy whose QP is replaced by uncertainty propagation (Sec. 4.2).

    Runs the policy's network for the head outputs (``LearnedPolicy.observe``, which advances
    the LSTM), then :class:`attclf.uncertainty.UncertaintyPropagation` instead of the single
    QP at the mean; for the image barrier policy :class:`attclf.evaluation.barrier_propagation.BarrierPropagation`,
    which samples its obstacle positions too and solves its barrier QP. :meth:`reseed` makes each
    episode's samples depend on its seed only.
    """

    def __init__(self, policy, num_samples: int) -> None:
        from attclf.uncertainty import UncertaintyConfig, UncertaintyPropagation

        cfg = policy.net.config
        self.policy = policy
        up = UncertaintyConfig(num_samples=num_samples)
        if policy.kind == "att_clf_cbf_image":
            from attclf.evaluation.barrier_propagation import BarrierPropagation

            self.prop: UncertaintyPropagation | BarrierPropagation = BarrierPropagation(policy.net.qp, up,
                                                                                       params=cfg.vehicle)
        else:
            self.prop = UncertaintyPropagation(up, clf=cfg.clf, params=cfg.vehicle)

    @property
    def last_heads(self):
        return self.policy.last_heads

    @property
    def reads(self) -> str:
        """The gate's access (:mod:`attclf.sim.observation`): the policy's own, ``"image"``."""
        return self.policy.reads

    def reset(self) -> None:
        self.policy.reset()
        self.prop.reset()

    def reseed(self, seed: int) -> None:
        self.prop.generator.manual_seed(int(seed))

    def act(self, obs: Observation) -> np.ndarray:
        heads = self.policy.observe(obs)
        if heads.v.device.type != "cpu":  # the sampling and its QPs run on the CPU
            heads = dataclasses.replace(heads, **{f.name: None if (t := getattr(heads, f.name)) is None else t.cpu()
                                                  for f in dataclasses.fields(heads)})
        with torch.inference_mode():
            u = self.prop.control(heads)
        return u.reshape(2).to(torch.float64).numpy()


def oracle_heads(heads, obs: Observation, n: int):
    """``heads`` (leading ``(n, 1)``) with the true ``d, mu, kappa`` of ``obs`` (one car or ``n``)
    in place of the estimates, and for the image barrier policy the true obstacle slots
    (:func:`attclf.policies.barrier.observation_slots`, the truths' sizes) in place of its
    obstacle estimates."""
    state = np.asarray(obs.state, dtype=np.float64).reshape(n, -1)
    truth = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64)).to(heads.d_mean).reshape(  # noqa: E731
        heads.d_mean.shape)
    out = dataclasses.replace(heads, d_mean=truth(state[:, D]), mu_mean=truth(state[:, MU]), kappa_mean=truth(obs.kappa))
    if heads.obstacle_logit is not None:  # the image barrier policy
        from attclf.policies.barrier import observation_slots

        slots, present = observation_slots(obs, n)
        out = dataclasses.replace(out, obstacles=torch.as_tensor(slots).to(heads.obstacles).reshape(heads.obstacles.shape),
                                  obstacle_present=torch.as_tensor(present, device=heads.obstacles.device).reshape(
                                      heads.obstacle_present.shape))
    return out


class OracleController:
    """The oracle probe of a CLF policy: its own attention ``k1, k2, c1`` and ``u_ref`` (from its
    network, which still sees the camera), with the true ``d, mu, kappa`` in place of its
    estimates in the QP. It asks whether the learned CLF stabilises when perception is perfect.
    For the image barrier policy the true obstacle slots replace its obstacle estimates too (its
    own gains stay): whether the barrier keeps the car clear when it sees the obstacles right.
    """

    def __init__(self, policy) -> None:
        self.policy = policy

    @property
    def reads(self) -> str:
        """The gate's access (:mod:`attclf.sim.observation`): the camera, the sensors and the true
        d, mu, kappa (``"oracle"``), with the true s and obstacles for the image barrier policy."""
        return "oracle-obstacles" if self.policy.kind == "att_clf_cbf_image" else "oracle"

    @property
    def last_heads(self):
        return self.policy.last_heads

    def reset(self) -> None:
        self.policy.reset()

    def act(self, obs: Observation) -> np.ndarray:
        heads = self.policy.observe(obs)
        with torch.inference_mode():
            u = self.policy.net.control(oracle_heads(heads, obs, 1))
        return u.reshape(2).to(device="cpu", dtype=torch.float64).numpy()
