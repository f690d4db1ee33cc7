"""attclf.evaluation.lockstep against the per-episode runner (the reference): state controllers
bit for bit, image policies to 1e-5 in u and within the metrics' intervals; episodes that end
early; chunks on the process pool; the flags. Obstacle roads: test_lockstep_obstacles.py."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from attclf.control.base import Observation
from attclf.evaluation import (
    EvaluateConfig,
    EvaluationError,
    SuiteConfig,
    evaluate,
    parse_controllers,
    runner,
)
from attclf.evaluation.entries import controller_entries
from attclf.evaluation.lockstep import batched, run_lockstep
from attclf.policies import PolicyConfig, build_policy
from attclf.policies.checkpoint import save_checkpoint

from .conftest import IMAGE, SMALL, both, records, strip


@pytest.mark.parametrize("scenario", ["normal", "imperfect"])
def test_state_controllers_give_the_per_episode_results_exactly(checkpoints, scenario):
    specs = parse_controllers(["clf", "att-clf-state"], [f"att-clf-state={checkpoints['att_clf_state']}"])
    suite = SuiteConfig(episodes=3, steps=20, scenario=scenario)
    ref, lock = both(specs, suite, record=3, batch=2)  # chunks of 2 and 1
    assert strip(lock) == strip(ref)
    assert all(records(lock, n)["trajectories"] and records(lock, n)["interventions_per_episode"] >= 0
               for n in ("clf", "att-clf-state"))


def replay(controller, suite, end=None):
    """The per-episode runner's controls ``(E, T, 2)`` and the lockstep controls on the very
    frames and states those episodes saw, ``(E, T, 2)`` (NaN where an episode had ended).

    Closed-loop, the float32 network rounds differently at batch B than at batch 1 (about
    1e-7 in u), the car's pose moves by as much, and sooner or later a rendered pixel falls on
    the other side of a quantisation step; replaying the same frames compares the batched step
    itself (per-episode LSTM memory, the gate, rows that leave the batch). ``end``: per episode,
    the step after which lockstep drops it from the batch.
    """
    from attclf.evaluation.episode import make_env, run_episode
    from attclf.sim.observation import gate, to_observation

    env = make_env(suite, render=True)
    seen: list[list] = []
    ref = []
    for seed in suite.seeds:
        steps: list = []
        rec = run_episode(controller, env, seed, record=True,
                          on_step=lambda k, obs, info, u, c, steps=steps: steps.append(to_observation(obs, info)))
        seen.append(steps)
        ref.append(np.stack([rec["trajectory"]["u_a"], rec["trajectory"]["u_omega"]], axis=-1))
    batch = batched(controller)
    E, T = len(seen), suite.steps
    end = [T] * E if end is None else end
    batch.start(suite.seeds)
    out = np.full((E, T, 2), np.nan)
    for k in range(T):
        rows = np.array([i for i in range(E) if k < end[i]])
        obs = [seen[i][k] for i in rows]
        stacked = Observation(state=np.stack([o.state for o in obs]), kappa=np.array([o.kappa for o in obs]),
                              image=np.stack([o.image for o in obs]), road=[o.road for o in obs],
                              t=np.array([o.t for o in obs]))
        out[rows, k] = batch.act(gate(stacked, batch.reads), rows)
    return np.stack(ref), out


@pytest.mark.parametrize("kind", list(IMAGE))
def test_image_policies_step_as_the_per_episode_runner_on_its_frames(small, kind):
    from attclf.policies.checkpoint import load_controller

    ref, lock = replay(load_controller(small[kind], kind), SuiteConfig(episodes=2, steps=50), end=[50, 30])
    np.testing.assert_allclose(lock[0], ref[0], rtol=0, atol=1e-5, err_msg=kind)
    np.testing.assert_allclose(lock[1, :30], ref[1, :30], rtol=0, atol=1e-5, err_msg=kind)
    assert np.isnan(lock[1, 30:]).all()


def test_image_policy_metrics_of_a_20_episode_suite_agree_within_their_intervals(small):
    from attclf.report.stats import Arm, mean_interval

    # V-E2E (controls from the network) and att-CLF (image) (through the QP); each kind's steps
    # are compared on the same frames above.
    names = ("v-e2e", "att-clf-image")
    specs = parse_controllers(list(names), [f"{n}={small[k]}" for k, n in IMAGE.items() if n in names])
    ref, lock = both(specs, SuiteConfig(episodes=20, steps=8), batch=8)
    for name in names:
        r, lk = records(ref, name), records(lock, name)
        assert [e["seed"] for e in lk["episodes"]] == SuiteConfig(episodes=20).seeds
        for key in ("mean_abs_d", "max_abs_d", "interventions"):
            a, b = (np.asarray([[e[key] for e in x["episodes"]]], dtype=float) for x in (r, lk))
            ia, ib = mean_interval(Arm(a, trained=False)), mean_interval(Arm(b, trained=False))
            assert ia.lo <= ib.mean <= ia.hi and ib.lo <= ia.mean <= ib.hi, (name, key)
        assert lk["mean_deviation_m"] == pytest.approx(r["mean_deviation_m"], abs=1e-4), name


@pytest.mark.parametrize("variant", ["+oracle", "+up4"])
def test_oracle_and_uncertainty_variants_step_as_the_per_episode_runner(checkpoints, variant):
    (spec,) = parse_controllers([f"att-clf-image{variant}"], [f"att-clf-image={checkpoints['att_clf_image']}"])
    ref, lock = replay(spec(), SuiteConfig(episodes=2, steps=10))
    np.testing.assert_allclose(lock, ref, rtol=0, atol=1e-5, err_msg=variant)


def test_the_image_barrier_policys_uncertainty_variant_steps_as_the_per_episode_runner(tmp_path):
    # Its propagation samples the obstacle slots too (every slot present: the presence head starts
    # at logit 3), each episode from its own generator, as per episode.
    from attclf.policies.barrier import SLOTS

    torch.manual_seed(1)
    net = build_policy(PolicyConfig(kind="att_clf_cbf_image", backbone=SMALL))
    with torch.no_grad():
        net.mlp.set_output_bias("obstacle_p", [3.0] * SLOTS)
    save_checkpoint(tmp_path / "seeing.pt", net)
    (spec,) = parse_controllers(["att-clf-cbf-image+up4"], [f"att-clf-cbf-image={tmp_path / 'seeing.pt'}"])
    controller = spec()
    ref, lock = replay(controller, SuiteConfig(episodes=2, steps=10), end=[10, 6])
    assert controller.last_heads.obstacle_present.all() and controller.prop.last_obstacle_samples.std(1).min() > 0
    np.testing.assert_allclose(lock[0], ref[0], rtol=0, atol=1e-5)
    np.testing.assert_allclose(lock[1, :6], ref[1, :6], rtol=0, atol=1e-5)


def test_the_modular_row_steps_as_the_per_episode_runner(checkpoints, perception):
    # The perception network batched (an episode leaving the batch at step 6), the state policy
    # per episode on the estimates: on the same frames, the per-episode controls.
    (spec,) = parse_controllers(["att-clf-state+perception"], [f"att-clf-state={checkpoints['att_clf_state']}"],
                                perception=str(perception))
    ref, lock = replay(spec(), SuiteConfig(episodes=2, steps=10), end=[10, 6])
    np.testing.assert_allclose(lock[0], ref[0], rtol=0, atol=1e-5)
    np.testing.assert_allclose(lock[1, :6], ref[1, :6], rtol=0, atol=1e-5)
    assert np.isnan(lock[1, 6:]).all()
    # a short suite through both runners: image episodes, estimates and attention recorded
    ref, lock = both([spec], SuiteConfig(episodes=2, steps=6), record=2)
    for res in (ref, lock):
        row = records(res, "att-clf-state+perception")
        assert row["observation"] == "image" and row["spec"]["perception_sha256"]
        tr = row["trajectories"][0]
        assert None not in tr["d_hat"] and None not in tr["k1"] and tr["d_hat"][0] != tr["d"][0]
    for tr, tl in zip(*(records(r, "att-clf-state+perception")["trajectories"] for r in (ref, lock))):
        np.testing.assert_allclose(tl["u_omega"][:3], tr["u_omega"][:3], atol=1e-5)


def test_image_policies_in_closed_loop_through_the_runner(small):
    specs = parse_controllers(["v-e2e", "att-clf-image+oracle"], [f"v-e2e={small['v_e2e']}",
                                                                 f"att-clf-image={small['att_clf_image']}"])
    ref, lock = both(specs, SuiteConfig(episodes=2, steps=6), record=2)
    for name in ("v-e2e", "att-clf-image+oracle"):
        for tr, tl in zip(records(ref, name)["trajectories"], records(lock, name)["trajectories"]):
            assert tr["seed"] == tl["seed"] and tr["d"][0] == tl["d"][0]
            np.testing.assert_allclose(tl["u_omega"][:3], tr["u_omega"][:3], atol=1e-5)
            assert (tl["k1"] is None) == (tr["k1"] is None)


class _Veer:
    """A batched controller that steers hard left in the episodes of odd rank: they leave the lane."""

    reads = "state"

    def start(self, seeds):
        self.odd = np.arange(len(seeds)) % 2 == 1

    def act(self, obs, rows):
        u = np.zeros((len(rows), 2))
        u[self.odd[rows], 1] = 1.0
        return u

    def attention(self, j):
        return None

    def estimate(self, j):
        return None


def test_episodes_end_independently_without_padding():
    import dataclasses

    from attclf.evaluation.episode import run_episode

    suite = SuiteConfig(episodes=4, steps=60)
    open_road = dataclasses.replace(suite.env_config(render=False), intervention=False)

    class Suite(SuiteConfig):  # the suite's episodes, ended at the first lane exit
        def env_config(self, render):
            return dataclasses.replace(open_road, render=render)

    ended = Suite(episodes=4, steps=60)
    recs = run_lockstep(_Veer(), ended, ended.seeds, render=False, record=[True] * 4)
    steps = [len(r["abs_d"]) for r in recs]
    assert len(set(steps)) > 1 and max(steps) <= 60  # each ended on its own
    from attclf.sim import LaneKeepingEnv

    class One:
        def __init__(self, left):
            self.left = left

        def reset(self):
            pass

        def act(self, obs):
            return np.array([0.0, 1.0 if self.left else 0.0])

    env = LaneKeepingEnv(ended.env_config(render=False), road_in_info=True)
    for i, (seed, rec) in enumerate(zip(ended.seeds, recs)):
        one = run_episode(One(i % 2 == 1), env, seed, record=True)
        assert {k: v for k, v in one.items() if k != "step_ms"} == {k: v for k, v in rec.items() if k != "step_ms"}


def test_lockstep_chunks_cover_the_missing_episodes(checkpoints):
    specs = parse_controllers(["clf", "att-clf-state"], [f"att-clf-state={checkpoints['att_clf_state']}"])
    suite = SuiteConfig(episodes=5, steps=6)
    plan = lambda **kw: runner._plan(controller_entries(specs, suite), suite, EvaluateConfig(**kw), done)[0]  # noqa: E731
    done: dict = {}
    # At least one chunk per worker, chunk-major (an interrupted run has some of every controller).
    assert plan(workers=2, batch=32) == [(0, (0, 1, 2)), (1, (0, 1, 2)), (0, (3, 4)), (1, (3, 4))]
    assert plan(workers=1, batch=2) == [(0, (0, 1)), (1, (0, 1)), (0, (2, 3)), (1, (2, 3)), (0, (4,)), (1, (4,))]
    assert plan(workers=1, runner="episode") == [(si, (ei,)) for ei in range(5) for si in range(2)]
    done = {(0, 1): {}, (0, 3): {}, (1, 0): {}}  # finished episodes (the sidecar's) are not run again
    assert plan(workers=1, batch=32) == [(0, (0, 2, 4)), (1, (1, 2, 3, 4))]


def test_controllers_without_a_batched_form_run_per_episode(monkeypatch):
    from attclf.control.clf_qp import CLFQPController

    class Plain:  # a user's controller: no batched form
        def __init__(self):
            self.inner = CLFQPController()

        def reset(self):
            self.inner.reset()

        def act(self, obs):
            return self.inner.act(obs)

    assert batched(Plain()) is None and batched(CLFQPController()) is not None
    suite = SuiteConfig(episodes=3, steps=5)
    tasks, _ = runner._plan(controller_entries({"p": Plain()}, suite), suite, EvaluateConfig(workers=1), {})
    assert tasks == [(0, (0,)), (0, (1,)), (0, (2,))]
    ran = []
    episode = runner.run_episode
    monkeypatch.setattr(runner, "run_episode", lambda c, e, seed, **kw: ran.append(seed) or episode(c, e, seed, **kw))
    plain = evaluate({"p": Plain()}, suite, EvaluateConfig(output="", workers=1, progress=False))
    assert ran == suite.seeds
    clf = evaluate(parse_controllers(["clf"]), suite, EvaluateConfig(output="", workers=1, progress=False))
    assert strip(plain)["p"]["episodes"] == strip(clf)["clf"]["episodes"]


def test_runner_and_batch_are_validated():
    with pytest.raises(EvaluationError, match="runner must be one of"):
        EvaluateConfig(runner="vectorised")
    with pytest.raises(EvaluationError, match="batch must be an int >= 1"):
        EvaluateConfig(batch=0)
    assert EvaluateConfig().runner == "lockstep"


def test_both_runners_hand_controllers_only_what_they_may_read():
    from attclf.evaluation.episode import make_env, run_episode

    suite = SuiteConfig(episodes=2, steps=3)
    seen: list = []

    class Looker(_Veer):  # a batched controller that reads as an image policy
        reads = "image"

        def act(self, obs, rows):
            seen.append(obs)
            return np.zeros((len(rows), 2))

    class One:
        reads = "image"

        def reset(self):
            pass

        def act(self, obs):
            seen.append(obs)
            return np.zeros(2)

    run_lockstep(Looker(), suite, suite.seeds, render=True)
    run_episode(One(), make_env(suite, render=True), suite.seed)
    assert len(seen) == 3 + 3
    for obs in seen:
        state = np.asarray(obs.state).reshape(-1, 5)
        assert np.isnan(state[:, :3]).all() and np.isfinite(state[:, 3:]).all()  # s, d, mu hidden; v, delta seen
        assert np.isnan(obs.kappa).all() and obs.road is None and obs.image is not None


def test_reproduce_evaluates_in_lockstep_unless_told_otherwise(tmp_path, monkeypatch):
    import importlib

    import attclf.evaluation
    from attclf.experiments.config import ReproduceConfig

    rep = importlib.import_module("attclf.experiments.reproduce")
    seen = []
    monkeypatch.setattr(attclf.evaluation, "evaluate", lambda specs, suite, c: seen.append(c.runner) or {})
    monkeypatch.setattr(attclf.evaluation, "format_table", lambda results: "")
    for cfg in (ReproduceConfig(preset="tiny"), ReproduceConfig(preset="tiny", eval_runner="episode")):
        rep.stage_evaluate(cfg, "normal", ("clf",), tmp_path / "results.json")
    assert seen == ["lockstep", "episode"]
    with pytest.raises(ValueError, match="eval_runner must be lockstep or episode"):
        ReproduceConfig(eval_runner="batch")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_lockstep_on_cuda_matches_the_cpu(checkpoints, perception):
    specs = parse_controllers(["att-clf-image", "att-clf-image+oracle", "att-clf-image+up4", "att-clf-state",
                               "att-clf-state+perception"],
                              [f"att-clf-image={checkpoints['att_clf_image']}",
                               f"att-clf-state={checkpoints['att_clf_state']}"], perception=str(perception))
    suite = SuiteConfig(episodes=3, steps=6)
    cpu, gpu = (evaluate(specs, suite, EvaluateConfig(output="", workers=1, progress=False, record_episodes=3,
                                                      device=d, batch=2)) for d in ("cpu", "cuda"))
    assert gpu["suite"]["device"] == "cuda"
    for name in cpu["controllers"]:
        for tc, tg in zip(cpu["controllers"][name]["trajectories"], gpu["controllers"][name]["trajectories"]):
            np.testing.assert_allclose(tg["u_omega"], tc["u_omega"], atol=1e-4, err_msg=name)
