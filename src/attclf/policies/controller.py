"""A trained policy network behind the :class:`attclf.control.Controller` interface."""

from __future__ import annotations

import time

import numpy as np
import torch

from attclf.control.base import Observation
from attclf.methods import IMAGE_KINDS
from attclf.policies.backbone import LSTMState
from attclf.policies.heads import HeadOutputs
from attclf.policies.policies import PolicyInputs, PolicyNet
from attclf.state import DATASET, OBSERVED, PLANT, SENSORS

_DATASET_OBSERVED = DATASET.take(OBSERVED)
_OBSERVED_SENSORS = OBSERVED.take(SENSORS)
_PLANT_SENSORS = PLANT.take(SENSORS)


class LearnedPolicy:
    """A trained :class:`PolicyNet` behind the :class:`attclf.control.Controller` interface.

    ``act(obs)`` feeds one frame: image policies read ``obs.image (H, W, 3) uint8`` and the
    sensors ``obs.state[3:5] = (v, delta)`` only; the state policy reads ``obs.state`` and
    ``obs.kappa``. The LSTM memory persists until :meth:`reset`. Runs the float32 network under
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

    def inputs(self, obs: Observation) -> PolicyInputs:
        """The one-frame :class:`PolicyInputs` ``(1, 1, ...)`` for ``obs`` on the policy's device."""
        inputs = self._cpu_inputs(obs)
        if self.device.type == "cpu":
            return inputs
        image, state = inputs.image, inputs.state
        return PolicyInputs(sensors=inputs.sensors.to(self.device),
                            image=None if image is None else image.to(self.device),
                            state=None if state is None else state.to(self.device))

    def _cpu_inputs(self, obs: Observation) -> PolicyInputs:
        """What :func:`policy_inputs` selects, built directly from the observation (CPU views of it)."""
        st = np.array(obs.state, dtype=np.float32)  # a copy: the tensors below are views of it
        if st.shape != (5,):
            raise ValueError(f"obs.state must have shape (5,), got {st.shape}")
        if self.kind not in IMAGE_KINDS:
            row = np.append(st, np.float32(obs.kappa))  # the DATASET layout
            state = torch.from_numpy(row[_DATASET_OBSERVED]).view(1, 1, len(OBSERVED))
            return PolicyInputs(sensors=state[..., _OBSERVED_SENSORS], state=state)
        sensors = torch.from_numpy(st[_PLANT_SENSORS]).view(1, 1, len(SENSORS))  # obs.state is the PLANT layout
        if obs.image is None:
            raise ValueError(f"policy {self.kind!r} needs obs.image, got None")
        bc = self.net.config.backbone
        if obs.image.dtype != np.uint8 or obs.image.shape != (bc.height, bc.width, 3):
            raise ValueError(f"obs.image must be uint8 ({bc.height}, {bc.width}, 3) for this policy, got "
                             f"{obs.image.dtype} {obs.image.shape}")
        # HWC -> CHW as a view: exactly the channels-last layout the CNN runs in.
        image = torch.from_numpy(obs.image).permute(2, 0, 1).view(1, 1, 3, bc.height, bc.width)
        return PolicyInputs(sensors=sensors, image=image)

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
