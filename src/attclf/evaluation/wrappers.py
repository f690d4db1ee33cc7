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

__all__ = ["OracleController", "UncertaintyController"]


class UncertaintyController:
    """A learned image policy whose QP is replaced by uncertainty propagation (Sec. 4.2).

    Runs the policy's network for the head outputs (``LearnedPolicy.observe``, which advances
    the LSTM), then :class:`attclf.uncertainty.UncertaintyPropagation` instead of the single
    QP at the mean. :meth:`reseed` makes each episode's samples depend on its seed only.
    """

    def __init__(self, policy, num_samples: int) -> None:
        from attclf.uncertainty import UncertaintyConfig, UncertaintyPropagation

        cfg = policy.net.config
        self.policy = policy
        self.prop = UncertaintyPropagation(UncertaintyConfig(num_samples=num_samples), clf=cfg.clf, params=cfg.vehicle)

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


class OracleController:
    """The oracle probe of a CLF policy: its own attention ``k1, k2, c1`` and ``u_ref`` (from its
    network, which still sees the camera), with the true ``d, mu, kappa`` in place of its
    estimates in the QP. It asks whether the learned CLF stabilises when perception is perfect.
    """

    #: The gate's access (:mod:`attclf.sim.observation`): the camera, the sensors and the true d, mu, kappa.
    reads = "oracle"

    def __init__(self, policy) -> None:
        self.policy = policy

    @property
    def last_heads(self):
        return self.policy.last_heads

    def reset(self) -> None:
        self.policy.reset()

    def act(self, obs: Observation) -> np.ndarray:
        heads = self.policy.observe(obs)
        truth = heads.d_mean.new_tensor
        true = dataclasses.replace(heads, d_mean=truth(float(obs.state[D])).reshape(heads.d_mean.shape),
                                   mu_mean=truth(float(obs.state[MU])).reshape(heads.mu_mean.shape),
                                   kappa_mean=truth(float(obs.kappa)).reshape(heads.kappa_mean.shape))
        with torch.inference_mode():
            u = self.policy.net.control(true)
        return u.reshape(2).to(device="cpu", dtype=torch.float64).numpy()
