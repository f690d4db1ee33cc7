"""Turn the environment's ``(obs, info)`` into an :class:`attclf.control.Observation`."""

from __future__ import annotations

import numpy as np

from attclf.control.base import Observation
from attclf.state import OBSERVED, PLANT, SENSORS


def to_observation(obs: dict, info: dict, measured: bool = False) -> Observation:
    """The controller's view of one step of :class:`~attclf.sim.env.LaneKeepingEnv`.

    Args:
        obs: the env observation (``image``, ``state``).
        info: the env info (ground truth).
        measured: take ``v, delta`` from the observation (with the env's sensor noise)
            instead of the ground truth; ``s, d, mu`` always come from the ground truth.

    Returns:
        an ``Observation`` with ``state = (s, d, mu, v, delta)`` float64, ``kappa``, the image,
        the road (``info["road"]``, present when the env was made with ``road_in_info=True``;
        else ``None``) and ``t``.
    """
    state = np.asarray(info["x"], dtype=np.float64).copy()
    if measured:
        state[PLANT.take(SENSORS)] = np.asarray(obs["state"], dtype=np.float64)[OBSERVED.take(SENSORS)]
    return Observation(state=state, kappa=float(info["kappa"]), image=obs.get("image"), road=info.get("road"),
                       t=float(info["t"]))


def to_observations(obs: dict, infos: dict, measured: bool = False) -> list[Observation]:
    """Per-car observations from :class:`~attclf.sim.vec_env.LaneKeepingVecEnv` outputs."""
    n = obs["state"].shape[0]
    roads = infos.get("road", [None] * n)
    return [to_observation({"image": obs["image"][i], "state": obs["state"][i]},
                           {"x": infos["x"][i], "kappa": infos["kappa"][i], "road": roads[i], "t": infos["t"][i]},
                           measured) for i in range(n)]
