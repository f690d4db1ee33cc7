"""Turn the environment's ``(obs, info)`` into an :class:`attclf.control.Observation`, and the
one gate that decides which of its fields a controller may read.

The gate (:func:`gate`, table :data:`READS`) is applied by both evaluation runners
(:mod:`attclf.evaluation.episode`, :mod:`attclf.evaluation.lockstep`) between the observation
and the controller; a controller declares what it reads with a ``reads`` attribute
(:func:`access_of`):

============  =====================================================================
``reads``     what reaches the controller (every other field is NaN or ``None``)
============  =====================================================================
``"image"``   the camera frame and the car's own sensors ``(v, delta)``; the image policies
``"oracle"``  ``"image"`` plus the true ``d, mu, kappa``; the ``+oracle`` probe of a CLF policy
``"oracle-    ``"oracle"`` plus the true ``s`` and the obstacle truths; the ``+oracle`` probe of
obstacles"``  the image barrier policy (``att-clf-cbf-image``: its obstacle estimates replaced too)
``"state"``   the true state ``(s, d, mu, v, delta)``, ``kappa`` and the obstacle truths; the
              state policy
``"full"``    everything, the road too; controllers that declare nothing (the NMPC expert's
              preview needs the road; the classical CLF-QP and CBF-CLF-QP read the true state
              and obstacles)
============  =====================================================================

``t`` (time since the episode start) is always readable. The obstacle truths
(:attr:`Observation.obstacles`) are privileged state like ``d`` and ``mu``: an image policy
must find obstacles in its frame. Privileged ground truth that no
:class:`Observation` carries (the scene, the world pose) never reaches a controller.
"""

from __future__ import annotations

from typing import Any, Literal, get_args

import numpy as np

from attclf.control.base import Observation
from attclf.state import OBSERVED, PLANT, SENSORS

Access = Literal["image", "oracle", "oracle-obstacles", "state", "full"]
ACCESS: tuple[str, ...] = get_args(Access)

#: The fields of an :class:`Observation` (state fields by their PLANT names) each access may read.
READS: dict[str, frozenset[str]] = {
    "image": frozenset({"image", *SENSORS.names}),
    "oracle": frozenset({"image", *SENSORS.names, "d", "mu", "kappa"}),
    "oracle-obstacles": frozenset({"image", *SENSORS.names, "s", "d", "mu", "kappa", "obstacles"}),
    "state": frozenset({*PLANT.names, "kappa", "obstacles"}),
    "full": frozenset({"image", *PLANT.names, "kappa", "road", "obstacles"}),
}


def access_of(controller: object) -> str:
    """What ``controller`` may read: its ``reads`` attribute, ``"full"`` when it declares none."""
    reads = getattr(controller, "reads", None)
    if reads is None:
        return "full"
    if reads not in READS:
        raise ValueError(f"{type(controller).__name__}.reads must be one of {ACCESS}, got {reads!r}")
    return str(reads)


def gate(obs: Observation, access: str) -> Observation:
    """``obs`` with every field ``access`` may not read hidden: state entries and ``kappa`` set
    to NaN, ``image``, ``road`` and ``obstacles`` to ``None``.

    Works on one observation (``state (5,)``, ``kappa`` a float) and on a batch of them
    (``state (n, 5)``, ``kappa (n,)``, ``image (n, H, W, 3)``, ``road`` and ``obstacles``
    lists); the arrays
    of the result are copies wherever a field was hidden.
    """
    if access not in READS:
        raise ValueError(f"access must be one of {ACCESS}, got {access!r}")
    reads = READS[access]
    if access == "full":
        return obs
    hidden = [i for i, name in enumerate(PLANT.names) if name not in reads]
    state = np.array(obs.state, dtype=np.float64)
    state[..., hidden] = np.nan
    kappa: Any = obs.kappa if "kappa" in reads else np.full_like(np.asarray(obs.kappa, dtype=np.float64), np.nan)
    if np.ndim(kappa) == 0:
        kappa = float(kappa)
    return Observation(state=state, kappa=kappa, image=obs.image if "image" in reads else None,
                       road=obs.road if "road" in reads else None, t=obs.t,
                       obstacles=obs.obstacles if "obstacles" in reads else None)


def to_observation(obs: dict, info: dict, measured: bool = False) -> Observation:
    """The full view (before the :func:`gate`) of one step of :class:`~attclf.sim.env.LaneKeepingEnv`.

    Args:
        obs: the env observation (``image``, ``state``).
        info: the env info (ground truth).
        measured: take ``v, delta`` from the observation (with the env's sensor noise)
            instead of the ground truth; ``s, d, mu`` always come from the ground truth.

    Returns:
        an ``Observation`` with ``state = (s, d, mu, v, delta)`` float64, ``kappa``, the image,
        the road (``info["road"]``, present when the env was made with ``road_in_info=True``;
        else ``None``), ``t`` and the obstacle truths ``info["obstacle_truths"]`` (``None``
        without obstacles).
    """
    state = np.asarray(info["x"], dtype=np.float64).copy()
    if measured:
        state[PLANT.take(SENSORS)] = np.asarray(obs["state"], dtype=np.float64)[OBSERVED.take(SENSORS)]
    return Observation(state=state, kappa=float(info["kappa"]), image=obs.get("image"), road=info.get("road"),
                       t=float(info["t"]), obstacles=info.get("obstacle_truths"))


def to_observations(obs: dict, infos: dict, measured: bool = False) -> list[Observation]:
    """Per-car observations from :class:`~attclf.sim.vec_env.LaneKeepingVecEnv` outputs."""
    n = obs["state"].shape[0]
    roads = infos.get("road", [None] * n)
    obstacles = infos.get("obstacle_truths", [None] * n)
    return [to_observation({"image": obs["image"][i], "state": obs["state"][i]},
                           {"x": infos["x"][i], "kappa": infos["kappa"][i], "road": roads[i], "t": infos["t"][i],
                            "obstacle_truths": obstacles[i]}, measured) for i in range(n)]
