"""Held-out frames for checking an exported policy: a closed-loop drive of the PyTorch policy.

The trained policy (:class:`attclf.policies.LearnedPolicy`, the controller the evaluation
runs) drives :class:`attclf.sim.LaneKeepingEnv` on roads drawn from ``seed``; every step's
network inputs (exactly what the policy was fed), the LSTM memory it started from and its
control are recorded, so the exported graph can be replayed over the same frames (one car,
memory carried) or fed any batch of them (each frame with its recorded memory) and compared
control by control.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from attclf.control.base import Observation
from attclf.policies import IMAGE_KINDS, LearnedPolicy, PolicyNet


@dataclass
class Frames:
    """``N`` recorded control steps of one policy.

    Attributes:
        inputs: per input name of the step module except the memory (``image (N, 3, H, W)``
            uint8 and ``sensors (N, 2)`` float32, or ``state (N, 5)`` float32).
        starts: ``(N,)`` bool, True at the first frame of an episode (memory reset to zeros).
        u: ``(N, 2)`` float64, the PyTorch policy's control at each frame [m/s^2, rad/s].
        observations: the :class:`Observation` of each frame (for timing the PyTorch policy).
        memory: ``h (N, L)`` and ``c (N, L)`` float32, the LSTM memory the policy started each
            frame from (zeros at a start); empty for a policy without memory.
    """

    inputs: dict[str, np.ndarray]
    starts: np.ndarray
    u: np.ndarray
    observations: list[Observation]
    memory: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.starts)


def drive(net: PolicyNet, steps: int, seed: int = 0, episode_steps: int = 100) -> Frames:
    """Drive ``steps`` control steps with ``net`` in the loop (episodes of at most
    ``episode_steps``, a new road after each, all drawn from ``seed``)."""
    from attclf.sim import EnvConfig, LaneKeepingEnv
    from attclf.sim.camera import CameraConfig
    from attclf.sim.observation import to_observation

    if steps < 1 or episode_steps < 1:
        raise ValueError(f"steps and episode_steps must be >= 1, got {steps} and {episode_steps}")
    uses_image = net.kind in IMAGE_KINDS
    base = EnvConfig()
    camera = dataclasses.replace(base.camera, height=net.config.backbone.height, width=net.config.backbone.width) \
        if uses_image else CameraConfig()
    env = LaneKeepingEnv(dataclasses.replace(base, camera=camera, vehicle=net.config.vehicle, render=uses_image,
                                             max_steps=episode_steps))
    policy = LearnedPolicy(net)
    names = ("image", "sensors") if uses_image else ("state",)
    cols: dict[str, list[np.ndarray]] = {n: [] for n in names}
    memory: dict[str, list[np.ndarray]] = {"h": [], "c": []} if uses_image else {}
    lstm = net.config.backbone.lstm_hidden
    starts, us, observations = [], [], []
    obs, info = env.reset(seed=seed)
    start = True
    policy.reset()
    for _ in range(steps):
        o = to_observation(obs, info)
        pin = policy.inputs(o)
        for name in names:
            cols[name].append(np.ascontiguousarray(getattr(pin, name)[0, 0].numpy()))
        if uses_image:
            state = policy.memory
            for k, name in enumerate(("h", "c")):
                memory[name].append(np.zeros(lstm, np.float32) if state is None else state[k][0, 0].cpu().numpy().copy())
        u = policy.act(o)
        starts.append(start)
        us.append(u)
        observations.append(o)
        obs, _, terminated, truncated, info = env.step(np.asarray(u, dtype=np.float32))
        start = terminated or truncated
        if start:
            obs, info = env.reset()
            policy.reset()
    return Frames({n: np.stack(v) for n, v in cols.items()}, np.array(starts), np.array(us), observations,
                  {n: np.stack(v) for n, v in memory.items()})
