"""The one controller interface shared by the NMPC expert, the CLF-QP and learned policies.

Closed-loop evaluation only ever calls :meth:`Controller.reset` and :meth:`Controller.act`;
controllers never know about evaluation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from attclf.road import Road


@dataclass
class Observation:
    """What a controller may see at one control step.

    Attributes:
        state: ground-truth state ``x = (s, d, mu, v, delta)``, shape ``(5,)`` [m, m, rad, m/s, rad].
        kappa: road curvature at ``s`` [1/m].
        image: front-camera frame ``(H, W, 3)`` uint8, or ``None`` when no camera runs.
        road: the road, for controllers with privileged preview (the NMPC expert); learned
            policies must not use it.
        t: time since the episode start [s].
        obstacles: obstacle truths ``(K, 4)`` = ``(s_o, d_o, half_length, half_width)`` [m] in
            the curvilinear frame, for controllers with a barrier on the true state; ``None``
            where the world has none.
    """

    state: np.ndarray
    kappa: float
    image: np.ndarray | None = None
    road: Road | None = None
    t: float = 0.0
    obstacles: np.ndarray | None = None


@runtime_checkable
class Controller(Protocol):
    """``reset()`` at the start of an episode, then ``act(obs)`` once per control step."""

    def reset(self) -> None:
        """Forget all episode state (warm starts, LSTM memory, previous controls)."""

    def act(self, obs: Observation) -> np.ndarray:
        """Return the control ``u = (u_a, u_omega)``, shape ``(2,)`` float64 [m/s^2, rad/s]."""
