"""attclf.evaluation.controllers: controllers as objects, the control-period check, the oracle probe, paired episodes."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from attclf.control.clf_qp import CLFQPConfig, CLFQPController
from attclf.evaluation import (
    EvaluateConfig,
    EvaluationError,
    SuiteConfig,
    evaluate,
    make_env,
    parse_controllers,
    runner,
)
from attclf.evaluation.episode import episode_options
from attclf.evaluation.wrappers import OracleController

TIMING = ("inference_ms_median", "inference_ms_p95")
QUIET = EvaluateConfig(output="", workers=1, progress=False, record_episodes=1)


def no_work(*args, **kwargs):
    raise AssertionError("an episode ran although the input was bad")


def metrics(result: dict, name: str) -> dict:
    return {k: v for k, v in result["controllers"][name].items() if k not in (*TIMING, "spec")}


def test_a_controller_object_gives_the_same_episodes_as_its_name():
    suite = SuiteConfig(episodes=2, steps=8)
    by_name = evaluate(parse_controllers(["clf"]), suite, QUIET)
    by_object = evaluate({"mine": CLFQPController(CLFQPConfig()),
                          "factory": functools.partial(CLFQPController, CLFQPConfig())}, suite, QUIET)
    assert metrics(by_object, "mine") == metrics(by_name, "clf") == metrics(by_object, "factory")
    assert by_object["controllers"]["mine"]["spec"]["type"] == "attclf.control.clf_qp.CLFQPController"
    assert by_object["controllers"]["factory"]["spec"]["type"] == "attclf.control.clf_qp.CLFQPController"


def test_paired_episodes_same_seeds_and_starts_for_every_controller(checkpoints):
    specs = parse_controllers(["clf", "att-clf-state"], [f"att-clf-state={checkpoints['att_clf_state']}"])
    r = evaluate(specs, SuiteConfig(episodes=2, steps=4), EvaluateConfig(output="", workers=1, progress=False,
                                                                          record_episodes=2))
    a, b = (r["controllers"][n] for n in ("clf", "att-clf-state"))
    assert [e["seed"] for e in a["episodes"]] == [e["seed"] for e in b["episodes"]] == [1_000_000, 1_000_001]
    for ta, tb in zip(a["trajectories"], b["trajectories"]):
        assert (ta["d"][0], ta["mu"][0], ta["v"][0]) == (tb["d"][0], tb["mu"][0], tb["v"][0])
    assert a["trajectories"][0]["d"][0] != a["trajectories"][1]["d"][0]  # and the episodes differ


def test_nmpc_dt_must_match_the_suite(monkeypatch):
    from attclf.control.nmpc import NMPCConfig, NMPCController

    monkeypatch.setattr(runner, "run_episode", no_work)
    suite = SuiteConfig(episodes=1, steps=3)
    with pytest.raises(EvaluationError, match="runs at dt 0.05 s, the suite steps at dt 0.1 s"):
        evaluate({"nmpc": NMPCController(NMPCConfig(N=5, dt=0.05))}, suite, QUIET)
    with pytest.raises(EvaluationError, match="runs at dt 0.05 s"):
        evaluate(parse_controllers(["nmpc"], dt=0.05), suite, QUIET)
    # A factory's controller is checked where it is built, before its first episode.
    with pytest.raises(EvaluationError, match="runs at dt 0.05 s"):
        evaluate({"nmpc": functools.partial(NMPCController, NMPCConfig(N=5, dt=0.05))}, suite, QUIET)


def test_cli_builds_the_nmpc_for_the_suites_dt(tmp_path):
    from attclf.commands import evaluate as cli
    from attclf.evaluation import read_results

    out = tmp_path / "r.json"
    assert cli.main(["--controller", "nmpc", "--dt", "0.05", "--episodes", "1", "--steps", "3", "--workers", "1",
                     "--progress", "false", "--output", str(out)]) == 0
    r = read_results(out)
    assert r["suite"]["dt"] == 0.05 and r["controllers"]["nmpc"]["spec"]["dt"] == 0.05


def test_unpicklable_instance_with_workers_fails_before_any_work(monkeypatch):
    class Local(CLFQPController):  # a class local to a function cannot be pickled
        pass

    monkeypatch.setattr(runner, "run_episode", no_work)
    with pytest.raises(EvaluationError, match="cannot be sent to worker processes"):
        evaluate({"local": Local(CLFQPConfig())}, SuiteConfig(episodes=2, steps=3),
                 EvaluateConfig(output="", workers=2, progress=False))
    with pytest.raises(EvaluationError, match="expected a Controller"):
        evaluate({"x": 3}, SuiteConfig(episodes=1, steps=3), QUIET)


def test_oracle_probe_feeds_the_true_state_to_the_policys_qp(checkpoints):
    # E2E-CLF has fixed gains and the classical speed reference: with the true d, mu, kappa its
    # QP is the classical CLF-QP's, so the oracle probe must drive as the CLF-QP does.
    oracle, own, clf = (s() for s in parse_controllers(["e2e-clf+oracle", "e2e-clf", "clf"],
                                                       [f"e2e-clf={checkpoints['e2e_clf']}"]))
    assert isinstance(oracle, OracleController)
    from attclf.sim import to_observation

    env = make_env(SuiteConfig(episodes=1, steps=6), render=True)
    obs, info = env.reset(seed=1_000_000, options=episode_options(1_000_000))
    for c in (oracle, own, clf):
        c.reset()
    gap = 0.0
    for _ in range(6):
        o = to_observation(obs, info, False)
        u_oracle, u_own, u_clf = oracle.act(o), own.act(o), clf.act(o)
        np.testing.assert_allclose(u_oracle, u_clf, atol=1e-5)
        gap = max(gap, float(np.abs(u_own - u_clf).max()))
        obs, _, _, _, info = env.step(u_clf)
    assert gap > 0.1  # its own (untrained) estimates drive differently
    with pytest.raises(EvaluationError, match="oracle probe"):
        parse_controllers(["clf+oracle"])
    with pytest.raises(EvaluationError, match="oracle probe"):
        parse_controllers(["v-e2e+oracle"], ["/x.pt"])


def test_the_image_barrier_policys_uncertainty_variant_is_built_and_is_the_policy_at_one_sample(tmp_path):
    # One sample is the QP at the means: the plain policy's control, frame by frame, on a road with
    # obstacles; more samples go through the barrier propagation (obstacle slots sampled too).
    import torch

    from attclf.evaluation.barrier_propagation import BarrierPropagation
    from attclf.evaluation.wrappers import UncertaintyController
    from attclf.policies import BackboneConfig, PolicyConfig, build_policy
    from attclf.policies.checkpoint import save_checkpoint
    from attclf.sim import to_observation

    torch.manual_seed(0)
    path = tmp_path / "cbf_image.pt"
    save_checkpoint(path, build_policy(PolicyConfig(kind="att_clf_cbf_image", backbone=BackboneConfig(
        channels=(8, 8, 8, 8, 8), groups=4, lstm_hidden=16))))
    plain, one, four = (s() for s in parse_controllers(
        ["att-clf-cbf-image", "att-clf-cbf-image+up1", "att-clf-cbf-image+up4"], [f"att-clf-cbf-image={path}"]))
    assert isinstance(four, UncertaintyController) and isinstance(four.prop, BarrierPropagation)
    suite = SuiteConfig(episodes=1, steps=4, scenario="obstacles")
    env = make_env(suite, render=True)
    obs, info = env.reset(seed=suite.seeds[0], options=episode_options(suite.seeds[0]))
    for c in (plain, one, four):
        c.reset()
    for _ in range(4):
        o = to_observation(obs, info, False)
        u_plain, u_one, u_four = plain.act(o), one.act(o), four.act(o)
        np.testing.assert_allclose(u_one, u_plain, rtol=0, atol=1e-6)
        assert np.isfinite(u_four).all() and four.prop.last.control_samples.shape == (1, 4, 2)
        obs, _, _, _, info = env.step(u_plain)
    with pytest.raises(EvaluationError, match="uncertainty propagation needs"):
        parse_controllers(["att-clf-cbf-state+up"], ["/x.pt"])


def test_the_modular_row_is_parsed_checked_and_built(checkpoints, perception, tmp_path, monkeypatch):
    from attclf.evaluation.controllers import check_specs
    from attclf.policies.controller import LearnedPolicy
    from attclf.policies.modular import PerceptionStatePolicy

    state = f"att-clf-state={checkpoints['att_clf_state']}"
    base, modular = parse_controllers(["att-clf-state", "att-clf-state+perception"], [state],
                                      perception=str(perception))
    assert base.perception is None and modular.perception == str(perception)
    assert modular.checkpoint == base.checkpoint and modular.kind == "att_clf_state"  # the base's network
    assert (base.observation, modular.observation) == ("state", "image")
    assert "perception" not in base.describe()  # the resume keys of the other rows stay as they were
    assert modular.describe()["perception_sha256"] and modular.describe()["checkpoint_sha256"]
    built = modular()
    assert isinstance(built, PerceptionStatePolicy) and isinstance(base(), LearnedPolicy)
    check_specs([base, modular], (64, 160))
    with pytest.raises(EvaluationError, match="expects .* images, the suite's camera gives 32x80"):
        check_specs([modular], (32, 80))

    with pytest.raises(EvaluationError, match=r"needs the perception stage's checkpoint \(--perception PATH"):
        parse_controllers(["att-clf-state+perception"], [state])
    with pytest.raises(EvaluationError, match="no NAME\\+perception controller is asked for"):
        parse_controllers(["att-clf-state"], [state], perception=str(perception))
    with pytest.raises(EvaluationError, match="only att-clf-state runs on one, not 'e2e-clf'"):
        parse_controllers(["e2e-clf+perception"], [f"e2e-clf={checkpoints['e2e_clf']}"], perception=str(perception))
    (tmp_path / "perception.pt").write_bytes(b"junk")
    (bad,) = parse_controllers(["att-clf-state+perception"], [state], perception=str(tmp_path / "perception.pt"))
    monkeypatch.setattr(runner, "run_episode", no_work)
    with pytest.raises(EvaluationError, match="'att-clf-state\\+perception': .* is not a readable perception"):
        evaluate([bad], SuiteConfig(episodes=1, steps=3), QUIET)
