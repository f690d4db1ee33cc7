"""Lockstep evaluation: ``B`` episodes of the suite driven side by side.

Each control step of a lockstep chunk is one batched render (one
:class:`~attclf.sim.core.LaneKeepingCore` with ``B`` cars), one gate
(:func:`attclf.sim.observation.gate`), one batched controller step and one batched plant step.
Episode ``seed`` starts exactly as :func:`~attclf.evaluation.episode.run_episode` starts it
(same road, scene, pose and random stream), each episode keeps its own LSTM memory and
random generator, an episode that ends (a lane exit without intervention mode, a collision
with an obstacle) leaves the batch, and every record is built by :func:`~attclf.evaluation.episode.episode_record`, so the
metrics are those of the per-episode runner, which stays the reference.

Batched controllers (:func:`batched`):

* the classical CLF-QP: one batched QP (bit for bit the per-episode controls);
* a :class:`~attclf.policies.controller.LearnedPolicy`: one batched network step and one
  batched QP; the state policies (``att-clf-state``, ``att-clf-cbf-state``) run their
  (LSTM-free) networks per episode, because a batched float32 matmul rounds differently from a
  batch-1 one and the state comparisons of the suite are meant to be exact; their QP is batched
  (the barrier policies' with one row per obstacle slot);
* ``+oracle``: the batched policy with the true ``d, mu, kappa`` in its QP;
* ``+up``: the batched network, then uncertainty propagation per episode (each with the
  generator its episode seed gives, as in the per-episode runner);
* ``att-clf-state+perception``: the perception network batched (each episode its own LSTM
  memory), then the state policy on the estimates as ``att-clf-state`` runs (its MLP per
  episode, its QP batched).

Anything else (the NMPC expert, the CBF-CLF-QP, controllers given as plain objects) has no
batched form; the runner runs it per episode (:func:`~attclf.evaluation.episode.run_episode`).

``step_ms`` of a lockstep episode is the batched step's wall time divided by the episodes in
it: the cost per episode-step at that batch size, not the batch-1 latency the per-episode
runner measures.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence

import numpy as np
import torch

from attclf.control.base import Observation
from attclf.evaluation.episode import (
    ObstacleTrack,
    episode_options,
    episode_record,
    new_trajectory,
    record_step,
    scene_factors,
)
from attclf.evaluation.suite import SuiteConfig
from attclf.state import CONTROL_DIM, OBSERVED, PLANT, SENSORS, D, S

_PLANT_SENSORS = PLANT.take(SENSORS)
_OBSERVED_SENSORS = OBSERVED.take(SENSORS)


def episode_rng(seed: int) -> np.random.Generator:
    """The random stream ``LaneKeepingEnv.reset(seed=seed)`` hands its car (initial pose,
    process and sensor noise): a draw of gymnasium's seeded generator."""
    from gymnasium.utils import seeding

    gen, _ = seeding.np_random(int(seed))
    return np.random.default_rng(gen.integers(2**63))


# ----------------------------------------------------------------------- batched controllers

class BatchController:
    """``B`` episodes of one controller: :meth:`start` before a chunk, :meth:`act` per step.

    Attributes:
        reads: the gate's access (:data:`attclf.sim.observation.READS`).
    """

    reads = "full"

    def start(self, seeds: Sequence[int]) -> None:
        """Forget all episode state; the chunk's episodes have ``seeds``."""

    def act(self, obs: Observation, rows: np.ndarray) -> np.ndarray:
        """Controls ``(len(rows), 2)`` float64 for the gated batch ``obs`` (``state (n, 5)``,
        ``kappa (n,)``, ...) of the chunk's episodes ``rows (n,)``."""
        raise NotImplementedError

    def attention(self, j: int) -> tuple[float, float, float] | None:
        """``(k1, k2, c1)`` of row ``j`` of the last :meth:`act`, if the controller has attention."""
        return None

    def estimate(self, j: int) -> tuple[float, float] | None:
        """``(d_hat, mu_hat)`` of row ``j`` of the last :meth:`act`, if the controller estimates them."""
        return None


class _BatchedCLF(BatchController):
    """The classical CLF-QP (:class:`attclf.control.clf_qp.CLFQPController`) on a batch."""

    def __init__(self, controller) -> None:
        self.ctrl = controller

    def act(self, obs: Observation, rows: np.ndarray) -> np.ndarray:
        dtype = self.ctrl.dtype
        x = torch.from_numpy(np.asarray(obs.state, dtype=np.float64)).to(dtype)
        u = self.ctrl.control(x, torch.from_numpy(np.asarray(obs.kappa, dtype=np.float64)).to(dtype))
        return u.to(torch.float64).numpy().reshape(len(rows), CONTROL_DIM)


def _rows(heads, index) -> object:
    """The head outputs ``(n, 1)`` of the rows ``index`` (an int keeps the row axis)."""
    pick = slice(index, index + 1) if isinstance(index, int) else index
    return dataclasses.replace(heads, **{f.name: None if (t := getattr(heads, f.name)) is None else t[pick]
                                         for f in dataclasses.fields(heads)})


def _cat(parts: list) -> object:
    """Head outputs ``(1, 1)`` per row stacked into ``(n, 1)``."""
    first = parts[0]
    return dataclasses.replace(first, **{f.name: None if getattr(first, f.name) is None
                                         else torch.cat([getattr(p, f.name) for p in parts])
                                         for f in dataclasses.fields(first)})


class _BatchedPolicy(BatchController):
    """A :class:`~attclf.policies.controller.LearnedPolicy` on a batch, optionally as its
    ``+oracle`` probe or with uncertainty propagation (``prop``, one generator per episode)."""

    def __init__(self, policy, reads: str, oracle: bool = False, prop=None) -> None:
        from attclf.policies.inputs import STATE_KINDS

        self.policy, self.net, self.device = policy, policy.net, policy.device
        self.per_row = self.net.kind in STATE_KINDS
        self.reads, self.oracle, self.prop = reads, oracle, prop
        self.hidden: tuple[torch.Tensor, torch.Tensor] | None = None
        self.generators: list[torch.Generator] = []
        self.heads = None
        self.size = 0

    def start(self, seeds: Sequence[int]) -> None:
        self.hidden, self.heads, self.size = None, None, len(seeds)
        if self.prop is not None:
            # As UncertaintyController.reseed: each episode's samples depend on its seed only.
            self.generators = [torch.Generator().manual_seed(int(s)) for s in seeds]

    def act(self, obs: Observation, rows: np.ndarray) -> np.ndarray:
        from attclf.policies.controller import observation_inputs

        with torch.inference_mode():
            inputs = observation_inputs(self.net, obs, self.device)
            heads = self._heads(inputs, rows)
            self.heads = heads
            if self.prop is not None:
                u = self._propagate(heads, rows)
            else:
                if self.oracle:
                    from attclf.evaluation.wrappers import oracle_heads

                    heads = oracle_heads(heads, obs, len(rows))
                u = self.net.control(heads)
        return u.reshape(len(rows), CONTROL_DIM).to(device="cpu", dtype=torch.float64).numpy()

    def _heads(self, inputs, rows: np.ndarray):
        n = len(rows)
        if self.per_row:  # no memory; batch-1 matmuls (see the module docstring)
            one = lambda t, j: None if t is None else t[j:j + 1]  # noqa: E731
            return _cat([self.net.heads(dataclasses.replace(inputs, **{f.name: one(getattr(inputs, f.name), j)
                                                                       for f in dataclasses.fields(inputs)}))[0]
                         for j in range(n)])
        if n == self.size:
            heads, self.hidden = self.net.heads(inputs, self.hidden)
            return heads
        # Some episodes have ended: the others advance their own memory, row by row.
        idx = torch.as_tensor(rows, device=self.device)
        hidden = None if self.hidden is None else (self.hidden[0][:, idx], self.hidden[1][:, idx])
        heads, new = self.net.heads(inputs, hidden)
        if self.hidden is None:
            self.hidden = (new[0].new_zeros((new[0].shape[0], self.size, new[0].shape[2])),
                           new[1].new_zeros((new[1].shape[0], self.size, new[1].shape[2])))
        h, c = self.hidden[0].clone(), self.hidden[1].clone()
        h[:, idx], c[:, idx] = new
        self.hidden = (h, c)
        return heads

    def _propagate(self, heads, rows: np.ndarray) -> torch.Tensor:
        if heads.v.device.type != "cpu":  # the sampling and its QPs run on the CPU
            heads = dataclasses.replace(heads, **{f.name: None if (t := getattr(heads, f.name)) is None else t.cpu()
                                                  for f in dataclasses.fields(heads)})
        us = []
        for j, row in enumerate(rows):
            self.prop.generator = self.generators[int(row)]
            us.append(self.prop.control(_rows(heads, j)).reshape(1, CONTROL_DIM))
        return torch.cat(us).to(torch.float64)

    def attention(self, j: int) -> tuple[float, float, float] | None:
        h = self.heads
        if h is None or h.k1 is None:
            return None
        return float(h.k1[j].reshape(-1)[0]), float(h.k2[j].reshape(-1)[0]), float(h.c1[j].reshape(-1)[0])

    def estimate(self, j: int) -> tuple[float, float] | None:
        h = self.heads
        if h is None or h.d_logvar is None:
            return None
        return float(h.d_mean[j].reshape(-1)[0]), float(h.mu_mean[j].reshape(-1)[0])


class _BatchedPerceptionState(BatchController):
    """A :class:`~attclf.policies.modular.PerceptionStatePolicy` on a batch: its perception
    network as a batched image policy's, then the state policy's batched form on the estimates."""

    reads = "image"

    def __init__(self, controller) -> None:
        self.perception = _BatchedPolicy(controller.perception, "image")
        self.policy = _BatchedPolicy(controller.policy, "state")

    def start(self, seeds: Sequence[int]) -> None:
        self.perception.start(seeds)
        self.policy.start(seeds)

    def act(self, obs: Observation, rows: np.ndarray) -> np.ndarray:
        from attclf.policies.modular import estimated_observation, perception_inputs

        p = self.perception
        with torch.inference_mode():
            heads = p._heads(perception_inputs(p.net, obs, p.device), rows)
        p.heads = heads  # what estimate(j) reads
        return self.policy.act(estimated_observation(obs, heads), rows)

    def attention(self, j: int) -> tuple[float, float, float] | None:
        return self.policy.attention(j)

    def estimate(self, j: int) -> tuple[float, float] | None:
        return self.perception.estimate(j)


def batched(controller) -> BatchController | None:
    """The batched form of ``controller`` (see the module docstring), or ``None``: run it per
    episode."""
    from attclf.control.clf_qp import CLFQPController
    from attclf.evaluation.wrappers import OracleController, UncertaintyController
    from attclf.policies.controller import LearnedPolicy
    from attclf.policies.modular import PerceptionStatePolicy
    from attclf.sim.observation import access_of

    reads = access_of(controller)
    kind = type(controller)
    if kind is CLFQPController:
        return _BatchedCLF(controller)
    if kind is LearnedPolicy:
        return _BatchedPolicy(controller, reads)
    if kind is OracleController and type(controller.policy) is LearnedPolicy:
        return _BatchedPolicy(controller.policy, reads, oracle=True)
    if kind is UncertaintyController and type(controller.policy) is LearnedPolicy:
        return _BatchedPolicy(controller.policy, reads, prop=controller.prop)
    if kind is PerceptionStatePolicy:
        return _BatchedPerceptionState(controller)
    return None


# ----------------------------------------------------------------------- the chunk

def run_lockstep(controller: BatchController, suite: SuiteConfig, seeds: Sequence[int], render: bool,
                 record: Sequence[bool] | None = None, warmup: bool = False, renderer=None) -> list[dict]:
    """Episodes ``seeds`` of ``suite`` side by side; their records in ``seeds`` order.

    Args:
        controller: a :class:`BatchController` (:func:`batched`).
        render: render the camera (image controllers); off, frames are zeros.
        record: per episode, also return its trajectory (default: none).
        warmup: one untimed batched step before the chunk (first-call allocations are not
            inference time).
        renderer: a :class:`attclf.sim.render.Renderer` for the suite's camera to reuse.

    Returns:
        one record per episode, the layout of :func:`~attclf.evaluation.episode.run_episode`.
    """
    from attclf.sim.core import LaneKeepingCore
    from attclf.sim.inputs import check_actions
    from attclf.sim.observation import gate

    seeds = [int(s) for s in seeds]
    n = len(seeds)
    record = [False] * n if record is None else list(record)
    if n < 1 or len(record) != n:
        raise ValueError(f"run_lockstep needs at least one seed and one record flag per seed, got {n}, {len(record)}")
    cfg = suite.env_config(render=render)
    measured = any(cfg.sensor_noise)  # with sensor noise, controllers see the noisy v, delta
    core = LaneKeepingCore(n, cfg, renderer=renderer)
    for i, s in enumerate(seeds):
        core.reset_car(i, episode_rng(s), episode_options(s))

    def observe(rows: np.ndarray) -> Observation:
        # What to_observation gives each car, for the rows at once (before the gate).
        kappa = core.kappa()
        x = core.x.copy()
        if measured:
            x[:, _PLANT_SENSORS] = core.states(kappa)[:, _OBSERVED_SENSORS].astype(np.float64)
        images = core.images()
        pick = slice(None) if rows.size == n else rows  # (no copy of the frames while every episode runs)
        obstacles = None if cfg.obstacles is None else [core.obstacles[i].truths.copy() for i in rows]
        return Observation(state=x[pick], kappa=kappa[pick], image=images[pick],  # type: ignore[arg-type]
                           road=[core.roads[i] for i in rows], t=core.steps[pick] * cfg.dt,  # type: ignore[arg-type]
                           obstacles=obstacles)  # type: ignore[arg-type]

    if warmup:
        controller.start(seeds)
        every = np.arange(n)
        controller.act(gate(observe(every), controller.reads), every)
    controller.start(seeds)
    T = cfg.max_steps
    u_all, ms = np.zeros((n, T, CONTROL_DIM)), np.zeros((n, T))
    d_after, intervened = np.zeros((n, T)), np.zeros((n, T), dtype=bool)
    length = np.full(n, T)
    trajs = [new_trajectory() if r else None for r in record]
    tracks = [ObstacleTrack.start(T, None if cfg.obstacles is None else core.obstacles[i].truths) for i in range(n)]
    active = np.ones(n, dtype=bool)
    for k in range(T):
        rows = np.flatnonzero(active)
        if rows.size == 0:
            break
        o = observe(rows)
        view = gate(o, controller.reads)
        t0 = time.perf_counter()
        u = np.asarray(controller.act(view, rows), dtype=np.float64)
        ms[rows, k] = (time.perf_counter() - t0) * 1e3 / rows.size
        if u.shape != (rows.size, CONTROL_DIM):
            raise ValueError(f"a batched controller returned controls of shape {u.shape} for {rows.size} episodes")
        step = np.zeros((n, CONTROL_DIM))
        try:
            step[rows] = check_actions(u, rows.size, cfg.action_high)
        except ValueError:  # name the episode, as the per-episode runner does
            for j, i in enumerate(rows):
                try:
                    check_actions(u[j][None], 1, cfg.action_high)
                except ValueError as exc:
                    raise ValueError(f"episode seed {seeds[i]}, step {k}: {exc}") from exc
            raise
        for j, i in enumerate(rows):
            if trajs[i] is not None:
                record_step(trajs[i], float(o.t[j]), o.state[j], float(o.kappa[j]),  # type: ignore[index]
                            controller.attention(j), controller.estimate(j))
        u_all[rows, k] = u  # as the per-episode runner records them: before the box check's rounding
        _, terminated, jumped = core.step(step, active=active)
        d_after[rows, k] = core.x[rows, D]
        intervened[rows, k] = jumped[rows]
        for i in rows:
            track = tracks[i]
            if track is not None:
                track.step(k, float(core.x[i, S]), float(core.clearance[i]), int(core.collisions[i]))
        for i in np.flatnonzero(terminated):  # a lane exit without intervention mode, or a collision
            active[i], length[i] = False, k + 1
    return [episode_record(s, cfg, u_all[i, :length[i]], ms[i, :length[i]], d_after[i, :length[i]],
                           intervened[i, :length[i]], int(core.interventions[i]), scene_factors(core.scenes[i]),
                           trajs[i], tracks[i])
            for i, s in enumerate(seeds)]
