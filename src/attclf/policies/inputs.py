"""What each learned policy sees: :class:`PolicyInputs` and the one choice :func:`policy_inputs`.

Image policies see the camera and the car's own sensors ``(v, delta)``; the state policies see
the true ``(d, mu, v, delta, kappa)``; the barrier state policy also sees the obstacle slots
(their truths relative to the car, ``docs/dataset_schema.md``). No image policy ever sees the
true state or the obstacle truths: its obstacle heads must find them in its frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from attclf.state import DATASET, OBSERVED, SENSORS

__all__ = ["STATE_KINDS", "PolicyInputs", "policy_inputs"]

#: The kinds that read the true state (and, the barrier one, the obstacle truths).
STATE_KINDS: tuple[str, ...] = ("att_clf_state", "att_clf_cbf_state")

_DATASET_SENSORS = DATASET.take(SENSORS)
_DATASET_OBSERVED = DATASET.take(OBSERVED)


@dataclass
class PolicyInputs:
    """What a policy network is fed, leading dimensions ``(B, T)``.

    Attributes:
        image: ``(B, T, 3, H, W)`` uint8, image policies only.
        sensors: ``(B, T, 2)`` = ``(v, delta)`` [m/s, rad], the car's own sensors.
        state: ``(B, T, 5)`` = ``(d, mu, v, delta, kappa)``, the state policies only.
        obstacles: ``(B, T, K, 4)`` = ``(s_o - s, d_o - d, half_length, half_width)`` [m], the
            obstacle slots, the barrier state policy only.
        obstacle_present: ``(B, T, K)`` bool, which slots hold an obstacle (with ``obstacles``).
    """

    sensors: Tensor
    image: Tensor | None = None
    state: Tensor | None = None
    obstacles: Tensor | None = None
    obstacle_present: Tensor | None = None


def policy_inputs(kind: str, state6: Tensor, image: Tensor | None, obstacles: Tensor | None = None,
                  obstacle_present: Tensor | None = None) -> PolicyInputs:
    """Select what policy ``kind`` may see from the full state, the camera and the obstacle slots.

    Args:
        state6: ``(B, T, 6)`` = ``(s, d, mu, v, delta, kappa)`` (dataset order).
        image: ``(B, T, 3, H, W)`` uint8 or ``None``.
        obstacles: ``(B, T, K, 4)`` obstacle slots relative to the car, or ``None``.
        obstacle_present: ``(B, T, K)`` bool, or ``None``.
    """
    sensors = state6[..., _DATASET_SENSORS].to(torch.float32)
    if kind in STATE_KINDS:
        state = state6[..., _DATASET_OBSERVED].to(torch.float32)
        if kind == "att_clf_state":
            return PolicyInputs(sensors=sensors, state=state)
        if obstacles is None or obstacle_present is None:
            raise ValueError(f"policy {kind!r} needs the obstacle slots of an obstacle dataset "
                             f"(attclf generate --obstacles true), got none")
        return PolicyInputs(sensors=sensors, state=state, obstacles=obstacles.to(torch.float32),
                            obstacle_present=obstacle_present.to(torch.bool))
    if image is None:
        raise ValueError(f"policy {kind!r} needs camera images, got none")
    return PolicyInputs(sensors=sensors, image=image)
