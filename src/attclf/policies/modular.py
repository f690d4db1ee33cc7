"""The modular pipeline: a perception stage's camera estimates of ``d, mu, kappa`` fed to the
att-CLF (state) policy and its QP (controller name ``att-clf-state+perception``).

The perception stage (:mod:`attclf.training.perception`) is an ``att_clf_image`` network trained
only through its estimate path (CNN -> LSTM -> Gaussian heads of ``d, mu, kappa``); the state
policy (:class:`~attclf.policies.policies.AttCLFState`) was trained on the true state. Chained,
they are the classical perception -> state-feedback design, the reference for what better
perception alone buys the state policy:

    image_t --CNN+LSTM--> (d_hat, mu_hat, kappa_hat)_t   (the Gaussian means; memory from t-1)
    x_hat_t = (d_hat, mu_hat, v, delta, kappa_hat)          (v, delta: the car's own sensors)
    u_t = att-CLF QP(x_hat_t; k1, k2, c1, u_ref = MLP(x_hat_t))    (eqs. 7-9 on the estimate)

The controller reads what an image policy reads (the camera frame and ``v, delta``; its
``reads`` is ``"image"``): the true ``d, mu, kappa`` and the road never reach it. The LSTM
memory runs one frame per step and starts from zero at each episode (:meth:`reset`), as an
image policy's does.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import torch

from attclf.control.base import Observation
from attclf.policies.checkpoint import (
    CheckpointError,
    config_from_dict,
    load_state,
    read_torch_file,
)
from attclf.policies.controller import LearnedPolicy, observation_inputs
from attclf.policies.heads import HeadOutputs
from attclf.policies.policies import PolicyConfig, PolicyInputs, PolicyNet, build_policy
from attclf.state import MU, PLANT, D, S

__all__ = ["PerceptionStatePolicy", "estimated_observation", "load_perception_net", "perception_inputs"]


def load_perception_net(path: str | Path, device: str | torch.device = "cpu") -> PolicyNet:
    """The estimator of a perception stage's ``perception.pt`` (``{"model", "config",
    "record"}``, :func:`attclf.training.perception.train_perception`), eval mode, on
    ``device``: ``att_clf_image`` of the stored ``config["policy"]``. A file that is not one
    is a :class:`~attclf.policies.checkpoint.CheckpointError` naming what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no perception checkpoint at {path}")
    saved = read_torch_file(path, "perception checkpoint")
    if not (isinstance(saved, dict) and isinstance(saved.get("model"), dict)
            and isinstance(saved.get("config"), dict) and "policy" in saved["config"]):
        raise CheckpointError(f"{path} is not a perception checkpoint (perception.pt of attclf's perception "
                              f"stage: a dict with 'model' and 'config.policy')")
    config = config_from_dict(PolicyConfig, saved["config"]["policy"], "perception config.policy")
    net = build_policy(dataclasses.replace(config, kind="att_clf_image"))
    model = saved["model"]
    bad = [k for k, t in model.items() if not isinstance(t, torch.Tensor)
           or (t.is_floating_point() and not bool(torch.isfinite(t).all()))]
    if bad:
        raise CheckpointError(f"{path}: non-finite or non-tensor weights in {bad[:5]}")
    load_state(net, model, str(path))
    return net.to(device).eval()


def perception_inputs(net: PolicyNet, obs: Observation, device: torch.device | None = None) -> PolicyInputs:
    """What the perception stage sees of ``obs`` (one frame or a batch, as
    :func:`~attclf.policies.controller.observation_inputs`): the camera frames, the sensors
    zeroed, as in its training (:func:`attclf.training.perception.estimates`; its estimate
    heads do not read the sensors, ``HeadConfig.sensors_to_estimates=False``)."""
    inputs = observation_inputs(net, obs, device)
    return dataclasses.replace(inputs, sensors=torch.zeros_like(inputs.sensors))


def estimated_observation(obs: Observation, heads: HeadOutputs) -> Observation:
    """``obs`` with the perception's means in place of the true state: ``state (5,)`` or ``(n, 5)``
    = ``(0, d_hat, mu_hat, v, delta)`` (``s`` does not enter the state policy), ``kappa`` =
    ``kappa_hat`` (a float for one observation, ``(n,)`` for a batch), the sensors ``v, delta``
    of ``obs``; no image, no road. ``heads``: the perception's outputs, ``n`` elements."""
    if heads.d_mean is None or heads.mu_mean is None or heads.kappa_mean is None:
        raise ValueError("the perception network has no Gaussian state heads (d_mean, mu_mean, kappa_mean)")
    # one stack and one host copy for the three estimates
    est = torch.stack((heads.d_mean, heads.mu_mean, heads.kappa_mean)).reshape(3, -1)
    d, mu, kappa = est.to(device="cpu", dtype=torch.float64).numpy()
    state = np.array(obs.state, dtype=np.float64)
    rows = state.reshape(-1, len(PLANT))
    if rows.shape[0] != d.shape[0]:
        raise ValueError(f"{rows.shape[0]} observations but {d.shape[0]} perception estimates")
    rows[:, S], rows[:, D], rows[:, MU] = 0.0, d, mu
    return Observation(state=state, kappa=float(kappa[0]) if state.ndim == 1 else kappa, t=obs.t)


class PerceptionStatePolicy:
    """``att-clf-state+perception``: the perception stage's estimates into the state policy.

    Args:
        perception: the perception stage's network (:func:`load_perception_net`), a policy with
            Gaussian heads of ``d, mu, kappa``.
        policy: the att-CLF (state) network.
        device: where both run; :meth:`act` returns a CPU float64 array whatever the device.

    Attributes:
        perception: the perception network in a :class:`LearnedPolicy` (its ``net`` and
            ``device``; the LSTM memory is this controller's, :attr:`memory`).
        policy: the state policy, a :class:`LearnedPolicy` of kind ``att_clf_state``.
        last_heads: the state policy's :class:`HeadOutputs` of the last step ``(1, 1)`` (its
            attention, ``u_ref``; ``d_mean, mu_mean, kappa_mean`` the estimates) with the
            perception's log-variances.
        last_step_ms: wall time of the last :meth:`act` [ms].
    """

    #: The gate's access (:mod:`attclf.sim.observation`): the camera and ``v, delta`` only.
    reads = "image"
    #: What the evaluation renders for it: the camera.
    observation = "image"

    def __init__(self, perception: PolicyNet, policy: PolicyNet, device: str | torch.device = "cpu") -> None:
        if policy.kind != "att_clf_state":
            raise ValueError(f"the state policy must be of kind 'att_clf_state', got {policy.kind!r}")
        if "d" not in getattr(getattr(perception, "mlp", None), "names", ()):
            raise ValueError(f"the perception network ({perception.kind!r}) has no Gaussian state heads")
        self.perception = LearnedPolicy(perception, device)
        self.policy = LearnedPolicy(policy, device)
        self.device = self.policy.device
        self._hidden: tuple[torch.Tensor, torch.Tensor] | None = None
        self.last_heads: HeadOutputs | None = None
        self.last_step_ms = float("nan")

    @property
    def memory(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The perception's LSTM memory the next :meth:`act` starts from (``(h, c)``, each
        ``(1, 1, L)``; None at the start of an episode)."""
        return self._hidden

    def reset(self) -> None:
        self._hidden = None
        self.policy.reset()
        self.last_heads = None
        self.last_step_ms = float("nan")

    def perceive(self, obs: Observation) -> HeadOutputs:
        """Feed one frame to the perception network, advance its memory, return its heads ``(1, 1)``."""
        with torch.inference_mode():
            heads, self._hidden = self.perception.net.heads(
                perception_inputs(self.perception.net, obs, self.device), self._hidden)
        return heads

    def act(self, obs: Observation) -> np.ndarray:
        t0 = time.perf_counter()
        seen = self.perceive(obs)
        u = self.policy.act(estimated_observation(obs, seen))
        state = self.policy.last_heads
        if state is not None:
            self.last_heads = dataclasses.replace(state, d_logvar=seen.d_logvar, mu_logvar=seen.mu_logvar,
                                                  kappa_logvar=seen.kappa_logvar)
        self.last_step_ms = (time.perf_counter() - t0) * 1e3
        return u
