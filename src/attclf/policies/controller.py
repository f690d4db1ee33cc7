"""A trained policy network behind the :class:`attclf.control.Controller` interface."""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np
import torch

from attclf.control.base import Observation
from attclf.methods import IMAGE_KINDS
from attclf.policies.backbone import LSTMState
from attclf.policies.heads import HeadOutputs
from attclf.policies.policies import PolicyInputs, PolicyNet, policy_inputs
from attclf.state import DATASET, PLANT

_PLANT_DATASET = DATASET.take(PLANT)


def observation_inputs(net: PolicyNet, obs: Observation, device: torch.device | None = None) -> PolicyInputs:
    """The :class:`PolicyInputs` ``(n, 1, ...)`` of one observation (``state (5,)``, ``image
    (H, W, 3)``: ``n = 1``) or of a batch (``state (n, 5)``, ``kappa (n,)``, ``image (n, H, W,
    3)``), on ``device`` (default the CPU).

    What the network sees is :func:`~attclf.policies.policies.policy_inputs`'s choice, the
    one training makes from dataset rows: the rows ``(s, d, mu, v, delta, kappa)`` are built
    from ``obs.state`` (the PLANT layout) and ``obs.kappa``, the frames turned HWC -> CHW as a
    view (the channels-last layout the CNN runs in), and for the barrier state policy the
    obstacle slots from ``obs.obstacles`` (:func:`attclf.policies.barrier.observation_slots`).
    """
    st = np.asarray(obs.state, dtype=np.float64)
    if st.shape[-1:] != (len(PLANT),) or st.ndim > 2:
        raise ValueError(f"obs.state must have shape (5,) or (n, 5), got {st.shape}")
    rows = st.reshape(-1, len(PLANT))
    n = rows.shape[0]
    state6 = np.empty((n, len(DATASET)))
    state6[:, _PLANT_DATASET] = rows
    state6[:, DATASET.index("kappa")] = np.asarray(obs.kappa, dtype=np.float64).reshape(-1)
    image = None
    if net.kind in IMAGE_KINDS:
        if obs.image is None:
            raise ValueError(f"policy {net.kind!r} needs obs.image, got None")
        bc = net.config.backbone
        frames = np.asarray(obs.image)
        want = (bc.height, bc.width, 3)
        if frames.dtype != np.uint8 or frames.shape[-3:] != want or frames.size != n * bc.height * bc.width * 3:
            raise ValueError(f"obs.image must be uint8 {want} per frame for this policy, got "
                             f"{frames.dtype} {frames.shape}")
        image = torch.from_numpy(frames.reshape(n, *want)).permute(0, 3, 1, 2).unsqueeze(1)
    obstacles = present = None
    if net.kind == "att_clf_cbf_state":  # the obstacle truths, as the datasets store them
        from attclf.policies.barrier import observation_slots

        slots, seen = observation_slots(obs, n)
        obstacles, present = torch.from_numpy(slots).unsqueeze(1), torch.from_numpy(seen).unsqueeze(1)
    inputs = policy_inputs(net.kind, torch.from_numpy(state6).view(n, 1, len(DATASET)), image, obstacles, present)
    if device is None or device.type == "cpu":
        return inputs
    moved: dict[str, Any] = {f.name: None if (t := getattr(inputs, f.name)) is None else t.to(device)
                             for f in dataclasses.fields(inputs)}
    return PolicyInputs(**moved)


class LearnedPolicy:
    """A trained :class:`PolicyNet` behind the :class:`attclf.control.Controller` interface.

    ``act(obs)`` feeds one frame through :func:`observation_inputs`: image policies read
    ``obs.image (H, W, 3) uint8`` and the sensors ``(v, delta)`` of ``obs.state`` only; the
    state policy reads ``obs.state`` and ``obs.kappa``. The LSTM memory persists until :meth:`reset`. Runs the float32 network under
    ``torch.inference_mode`` on ``device`` (the net is moved there, each frame's inputs are
    sent there); :meth:`act` returns a CPU float64 array whatever the device. Set
    ``torch.set_num_threads(1)`` for batch-1 speed on the CPU.

    Attributes:
        last_heads: the :class:`HeadOutputs` of the last step, leading shape ``(1, 1)``.
        last_step_ms: wall time of the last :meth:`act` [ms].
    """

    def __init__(self, net: PolicyNet, device: str | torch.device = "cpu") -> None:
        self.device = torch.device(device)
        self.net = net.to(self.device).eval()
        self.kind = net.kind
        self._hidden: LSTMState | None = None
        self.last_heads: HeadOutputs | None = None
        self.last_step_ms = float("nan")

    @property
    def memory(self) -> LSTMState | None:
        """The LSTM memory the next :meth:`act` starts from (``(h, c)``, each ``(1, 1, L)``;
        None at the start of an episode and for the state policy)."""
        return self._hidden

    def reset(self) -> None:
        self._hidden = None
        self.last_heads = None
        self.last_step_ms = float("nan")

    @property
    def reads(self) -> str:
        """What the evaluation's gate (:func:`attclf.sim.observation.gate`) lets this policy
        read: ``"image"`` for the image kinds, ``"state"`` for the state policy."""
        return "image" if self.kind in IMAGE_KINDS else "state"

    def inputs(self, obs: Observation) -> PolicyInputs:
        """The one-frame :class:`PolicyInputs` ``(1, 1, ...)`` for ``obs`` on the policy's device."""
        return observation_inputs(self.net, obs, self.device)

    def observe(self, obs: Observation) -> HeadOutputs:
        """Feed one frame, advance the LSTM memory and return the head outputs ``(1, 1)``."""
        with torch.inference_mode():
            heads, self._hidden = self.net.heads(self.inputs(obs), self._hidden)
        self.last_heads = heads
        return heads

    def act(self, obs: Observation) -> np.ndarray:
        t0 = time.perf_counter()
        with torch.inference_mode():
            heads, self._hidden = self.net.heads(self.inputs(obs), self._hidden)
        out = np.array(self.net.control_one(heads))  # the QP of one frame on floats
        self.last_heads = heads
        self.last_step_ms = (time.perf_counter() - t0) * 1e3
        return out
