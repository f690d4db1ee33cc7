"""Intervals, p-values and verdicts on constructed data where the answer is known, and the
coverage of the intervals by simulation on a seed-plus-episode model.

``pytest -s tests/report/test_stats.py`` prints the coverage table of the simulations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from attclf.report.stats import (
    LEVEL,
    Arm,
    Interval,
    arms,
    combine,
    difference_interval,
    episode_values,
    holm,
    mean_interval,
    paired_matrices,
    ratio_interval,
    verdict,
)

N_BOOT = 300  # per interval in the simulations (the report uses 4000)


def _model(rng: np.random.Generator, trials: int, S: int, E: int, seed_sd: float, episode_sd: float,
           noise_sd: float, mu: float = 0.3) -> np.ndarray:
    """``(trials, S, E)``: mu + seed effect + episode difficulty (shared by the seeds) + noise."""
    return (mu + rng.normal(0, seed_sd, (trials, S, 1)) + rng.normal(0, episode_sd, (trials, 1, E))
            + rng.normal(0, noise_sd, (trials, S, E)))


def _nested_percentile(X: np.ndarray, rng: np.random.Generator) -> tuple[float, float]:
    """Both levels at once: seeds drawn, then episodes within each drawn seed; percentile interval.
    The scheme the report does not use (module docstring of attclf.report.stats)."""
    S, E = X.shape
    seeds = rng.integers(0, S, (N_BOOT, S))
    eps = rng.integers(0, E, (N_BOOT, S, E))
    stats = X[seeds[:, :, None], eps].mean(axis=(1, 2))
    lo, hi = np.quantile(stats, [(1 - LEVEL) / 2, (1 + LEVEL) / 2])
    return float(lo), float(hi)


COVERAGE_CASES = {  # (S, E, seed sd, episode difficulty sd, noise sd)
    "3 seeds dominate": (3, 100, 0.05, 0.0, 0.1),
    "episode noise dominates": (3, 100, 0.0, 0.0, 0.3),
    "seeds + shared episode difficulty": (3, 100, 0.03, 0.1, 0.1),
    "5 seeds dominate": (5, 100, 0.05, 0.0, 0.1),
}


def test_mean_interval_covers_the_truth_on_a_seed_plus_episode_model():
    trials, mu = 300, 0.3
    rng = np.random.default_rng(7)
    lines = [f"{'model (seeds x episodes)':44s} nominal  covered  mean width [m]"]
    for name, (S, E, seed_sd, ep_sd, noise_sd) in COVERAGE_CASES.items():
        covered, width = 0, 0.0
        for t, X in enumerate(_model(rng, trials, S, E, seed_sd, ep_sd, noise_sd, mu)):
            ci = mean_interval(Arm(X, tuple(range(S))), n_boot=N_BOOT, seed=t)
            assert ci.lo <= ci.mean <= ci.hi and (ci.seeds, ci.episodes) == (S, E)
            covered += ci.lo <= mu <= ci.hi
            width += (ci.hi - ci.lo) / trials
        lines.append(f"{name + f' ({S} x {E})':44s} {LEVEL:.2f}     {covered / trials:.3f}    {width:.4f}")
        # binomial sd of a coverage over 300 trials: ~1.3 %
        assert 0.90 <= covered / trials <= 0.98, (name, covered / trials)
    # Why the two levels are not drawn together: with 3 seeds dominating, that percentile
    # interval is far too short.
    S, E, seed_sd, ep_sd, noise_sd = COVERAGE_CASES["3 seeds dominate"]
    naive = sum(lo <= mu <= hi for lo, hi in (_nested_percentile(X, rng) for X in _model(
        rng, 200, S, E, seed_sd, ep_sd, noise_sd, mu)))
    lines.append(f"{'3 seeds dominate, both levels at once':44s} {LEVEL:.2f}     {naive / 200:.3f}")
    print("\n" + "\n".join(lines))
    assert naive / 200 < 0.85


def test_difference_and_ratio_intervals_cover_the_truth():
    """Two methods with separate trainings (seeds drawn per method) on the same episodes."""
    trials, S, E = 200, 3, 100
    rng = np.random.default_rng(8)
    episodes = rng.normal(0, 0.1, (trials, 1, E))  # difficulty shared by both methods
    A = 0.2 + rng.normal(0, 0.03, (trials, S, 1)) + episodes + rng.normal(0, 0.1, (trials, S, E))
    B = 0.4 + rng.normal(0, 0.03, (trials, S, 1)) + episodes + rng.normal(0, 0.1, (trials, S, E))
    A, B = np.abs(A), np.abs(B)  # deviations are positive; the means stay at 0.2, 0.4 to < 1e-3
    diff = ratio = 0
    for t in range(trials):
        a, b = Arm(A[t], (0, 1, 2), checkpoint="a"), Arm(B[t], (0, 1, 2), checkpoint="b")
        d = difference_interval(a, b, n_boot=N_BOOT, seed=t)
        r = ratio_interval(a, b, n_boot=N_BOOT, seed=t)
        assert not d.paired_seeds and r.lo < r.mean < r.hi and r.mean == pytest.approx(A[t].mean() / B[t].mean())
        diff += d.lo <= -0.2 <= d.hi
        ratio += r.lo <= 0.5 <= r.hi
    print(f"\ndifference coverage {diff / trials:.3f}, ratio coverage {ratio / trials:.3f} (nominal {LEVEL})")
    assert 0.90 <= diff / trials <= 0.98 and 0.90 <= ratio / trials <= 0.98


def test_a_variant_on_its_base_checkpoint_is_paired_on_seeds():
    """Seeds dominate; the variant (UP) gains 0.02 m on every network: paired on seeds the gain
    is resolved, drawn per method it drowns in the seed spread."""
    rng = np.random.default_rng(9)
    S, E = 3, 100
    base = 0.3 + rng.normal(0, 0.08, (S, 1)) + rng.normal(0, 0.1, (1, E)) + rng.normal(0, 0.05, (S, E))
    up = base - 0.02 + rng.normal(0, 0.01, (S, E))
    paired = difference_interval(Arm(up, (0, 1, 2), checkpoint="att-clf-image"),
                                 Arm(base, (0, 1, 2), checkpoint="att-clf-image"))
    unpaired = difference_interval(Arm(up, (0, 1, 2), checkpoint="att-clf-image+up"),
                                   Arm(base, (0, 1, 2), checkpoint="att-clf-image"))
    assert paired.paired_seeds and not unpaired.paired_seeds
    assert paired.mean == pytest.approx(unpaired.mean) == pytest.approx(up.mean() - base.mean())
    width = lambda iv: iv.hi - iv.lo  # noqa: E731
    print(f"\npaired width {width(paired):.4f}, unpaired {width(unpaired):.4f}, "
          f"ratio {width(unpaired) / width(paired):.1f}")
    assert width(unpaired) > 10 * width(paired)
    assert verdict(paired) == "holds" and verdict(unpaired) == "inconclusive"


def test_a_seed_block_pairs_different_networks_on_seeds():
    """Two image policies of separate checkpoints that start from the same perception stage per
    seed: the stage's quality (a seed effect both share) dominates. Blocked on seeds the shared
    effect cancels and the interval still covers the truth at the nominal level; drawn per method
    it carries the shared effect twice."""
    trials, S, E = 200, 5, 50
    rng = np.random.default_rng(11)
    stage = rng.normal(0, 0.08, (trials, S, 1))  # the perception stage of seed k, shared
    episodes = rng.normal(0, 0.1, (trials, 1, E))
    A = 0.25 + stage + rng.normal(0, 0.01, (trials, S, 1)) + episodes + rng.normal(0, 0.05, (trials, S, E))
    B = 0.30 + stage + rng.normal(0, 0.01, (trials, S, 1)) + episodes + rng.normal(0, 0.05, (trials, S, E))
    seeds = tuple(range(S))
    covered, widths = {"blocked": 0, "per method": 0}, {"blocked": 0.0, "per method": 0.0}
    for t in range(trials):
        for how, block in (("blocked", "perception stage"), ("per method", "")):
            d = difference_interval(Arm(A[t], seeds, checkpoint="a", block=block),
                                    Arm(B[t], seeds, checkpoint="b", block=block), n_boot=N_BOOT, seed=t)
            assert d.paired_seeds == bool(block) and d.block == block and d.seeds == S
            assert d.mean == pytest.approx(A[t].mean() - B[t].mean())
            covered[how] += d.lo <= -0.05 <= d.hi
            widths[how] += (d.hi - d.lo) / trials
    print(f"\nblocked: coverage {covered['blocked'] / trials:.3f}, width {widths['blocked']:.4f}; seeds per method: "
          f"coverage {covered['per method'] / trials:.3f}, width {widths['per method']:.4f} (nominal {LEVEL})")
    assert 0.90 <= covered["blocked"] / trials <= 0.98
    assert widths["blocked"] < 0.5 * widths["per method"]


def test_a_block_changes_nothing_where_it_pairs_nothing_new():
    """A block on one arm only, or on a variant and its base (already one checkpoint group),
    gives the interval without it."""
    rng = np.random.default_rng(12)
    X, Y = (0.3 + rng.normal(0, 0.05, (3, 1)) + rng.normal(0, 0.05, (3, 20)) for _ in range(2))
    for a, b, a_blocked, b_blocked in (
            (Arm(X, (0, 1, 2), checkpoint="m"), Arm(Y, (0, 1, 2), checkpoint="n"),
             Arm(X, (0, 1, 2), checkpoint="m", block="p"), Arm(Y, (0, 1, 2), checkpoint="n")),
            (Arm(X, (0, 1, 2), checkpoint="m"), Arm(Y, (0, 1, 2), checkpoint="m"),
             Arm(X, (0, 1, 2), checkpoint="m", block="p"), Arm(Y, (0, 1, 2), checkpoint="m", block="p"))):
        assert difference_interval(a_blocked, b_blocked) == difference_interval(a, b)
        assert ratio_interval(a_blocked, b_blocked) == ratio_interval(a, b)


def test_results_json_blocks_come_from_block_of():
    """``arms(..., block_of)`` puts the methods in their blocks; a block is cut to the seed
    indices all its members ran, and links across checkpoints transitively."""
    def ctrl(values: np.ndarray) -> dict:
        return {"episodes": [{"seed": 1000 + i, "mean_abs_d": float(v)} for i, v in enumerate(values)]}

    rng = np.random.default_rng(13)
    ctrls = {}
    for k, stage in enumerate((0.0, 0.2, 0.4)):
        for name, mu in (("v-e2e", 0.5), ("att-clf-image", 0.3), ("att-clf-image+up", 0.28), ("nmpc", 0.01)):
            if (name, k) not in (("att-clf-image", 2), ("att-clf-image+up", 2), ("nmpc", 1), ("nmpc", 2)):
                ctrls[name if k == 0 else f"{name}@{k}"] = ctrl(mu + stage + rng.normal(0, 0.01, 10))
    names = ("att-clf-image+up", "v-e2e", "att-clf-image", "nmpc")
    blocks = {"v-e2e": "perception stage", "att-clf-image": "perception stage", "att-clf-image+up": "perception stage"}
    up, v, image, nmpc = arms(ctrls, names, "mean_abs_d", block_of=lambda n: blocks.get(n, ""))
    assert up.block == v.block == image.block == "perception stage" and nmpc.block == ""
    assert up.checkpoint == image.checkpoint != v.checkpoint and v.seeds == (0, 1, 2)
    d = difference_interval(up, v)  # linked through the block, on the two seeds both ran
    assert d.paired_seeds and d.block == "perception stage" and d.seeds == 2
    assert d.mean == pytest.approx(up.X.mean() - v.X[:2].mean())
    assert difference_interval(up, image).block == ""  # one checkpoint: paired without the block
    assert all(a.block == "" for a in arms(ctrls, names, "mean_abs_d"))


def test_results_json_names_decide_the_pairing():
    """``+up`` / ``+oracle`` pair with their base (registry names); other methods do not; a
    recorded checkpoint hash that differs overrides the names."""
    rng = np.random.default_rng(10)

    def ctrl(values: np.ndarray, sha: str | None = None) -> dict:
        return {"checkpoint_sha256": sha, "episodes": [{"seed": 1000 + i, "mean_abs_d": float(v)}
                                                       for i, v in enumerate(values)]}

    ctrls = {}
    for k in range(3):
        base = 0.3 + 0.1 * k + rng.normal(0, 0.01, 20)
        for name, shift in (("att-clf-image", 0.0), ("att-clf-image+up", -0.01), ("att-clf-image+oracle", -0.1),
                            ("e2e-clf", 0.05)):
            ctrls[name if k == 0 else f"{name}@{k}"] = ctrl(base + shift, f"sha-{name.split('+')[0]}-{k}")
    ctrls["nmpc"] = ctrl(0.01 + rng.normal(0, 0.001, 20))
    up, base, oracle, e2e, nmpc = arms(ctrls, ("att-clf-image+up", "att-clf-image", "att-clf-image+oracle",
                                               "e2e-clf", "nmpc"), "mean_abs_d")
    assert up.checkpoint == base.checkpoint == oracle.checkpoint == "att-clf-image" and up.seeds == (0, 1, 2)
    assert e2e.checkpoint == "e2e-clf" and nmpc.checkpoint == "" and not nmpc.trained and nmpc.seeds == (0,)
    assert difference_interval(up, base).paired_seeds and difference_interval(oracle, base).paired_seeds
    assert not difference_interval(e2e, base).paired_seeds and not difference_interval(nmpc, base).paired_seeds
    ctrls["att-clf-image+up@2"]["checkpoint_sha256"] = "another-network"
    up, base = arms(ctrls, ("att-clf-image+up", "att-clf-image"), "mean_abs_d")
    assert up.checkpoint != base.checkpoint and not difference_interval(up, base).paired_seeds


def test_paired_arms_use_the_seeds_both_ran():
    X = np.array([[0.3] * 5, [0.4] * 5, [0.5] * 5]) + np.linspace(0, 0.01, 5)
    d = difference_interval(Arm(X[:1] - 0.1, (0,), checkpoint="m"), Arm(X, (0, 1, 2), checkpoint="m"))
    assert d.seeds == 1 and d.mean == pytest.approx(-0.1)  # seed 0 against seed 0, not against all three


def test_pairing_on_episodes_separates_what_two_point_estimates_cannot():
    """Hard and easy episodes dominate the spread; the paired difference still sees a 0.05 m gain."""
    rng = np.random.default_rng(2)
    episode = rng.uniform(0.1, 1.0, size=30)
    A = Arm((episode - 0.05 + rng.normal(0, 0.01, 30))[None], trained=False)
    B = Arm((episode + rng.normal(0, 0.01, 30))[None], trained=False)
    a, b = mean_interval(A), mean_interval(B)
    assert a.hi > b.lo  # the two intervals overlap ...
    d = difference_interval(A, B)
    assert d.hi < 0 and verdict(d) == "holds"  # ... the paired one does not
    assert d.mean == pytest.approx(A.X.mean() - B.X.mean())
    assert verdict(difference_interval(B, A)) == "does not hold"
    assert d.p_value() < 1 - LEVEL < difference_interval(A, B, level=0.99999999).p_value(-0.05 + d.hi - d.mean)


def test_seed_spread_widens_the_interval_and_can_make_it_inconclusive():
    rng = np.random.default_rng(3)
    episodes = rng.uniform(0.1, 0.5, size=50)
    B = Arm(episodes[None], trained=False)
    one = Arm((episodes - 0.03)[None], checkpoint="m")
    three = Arm(np.stack([episodes - 0.03 + s for s in (-0.2, 0.0, 0.2)]), (0, 1, 2), checkpoint="m")
    tight, wide = difference_interval(one, B), difference_interval(three, B)
    assert tight.mean == pytest.approx(wide.mean) and wide.seeds == 3 and tight.seeds == 1
    assert verdict(tight) == "holds" and verdict(wide) == "inconclusive"
    assert (wide.hi - wide.lo) > 5 * (tight.hi - tight.lo)


def test_ratio_interval_and_the_scaled_difference_decide_alike():
    B = Arm(np.full((1, 20), 0.4) + np.linspace(-0.01, 0.01, 20), trained=False)
    A = Arm(0.5 * B.X + np.linspace(0, 0.004, 20), trained=False)
    r = ratio_interval(A, B)
    assert r.log and r.lo < 0.505 < r.hi and r.mean == pytest.approx(A.X.mean() / B.X.mean())
    assert verdict(r, 0.57) == "holds" and verdict(r, 0.4) == "does not hold"
    assert verdict(difference_interval(A, B, scale=0.57)) == "holds"
    assert verdict(difference_interval(A, B, scale=0.4)) == "does not hold"
    assert r.p_value(0.57) < 0.05 and r.p_value(r.mean) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="positive"):
        ratio_interval(A, Arm(np.zeros((1, 20)), trained=False))


def test_holm_adjustment():
    assert holm([0.01, 0.04, 0.03, 0.5]) == pytest.approx([0.04, 0.09, 0.09, 0.5])
    assert holm([]) == [] and holm([0.9]) == [0.9] and holm([0.6, 0.7]) == [1.0, 1.0]


def test_three_way_verdict_and_combination():
    assert verdict(Interval(-0.2, -0.3, -0.1, 1, 10)) == "holds"
    assert verdict(Interval(0.2, 0.1, 0.3, 1, 10)) == "does not hold"
    assert verdict(Interval(0.0, -0.1, 0.1, 1, 10)) == "inconclusive"
    assert verdict(Interval(-0.1, -0.2, 0.0, 1, 10)) == "inconclusive"  # touching 0 is not below it
    assert combine(["holds", "holds"]) == "holds"
    assert combine(["holds", "inconclusive"]) == "inconclusive"
    assert combine(["inconclusive", "does not hold"]) == "does not hold"
    assert math.isclose(Interval(-0.2, -0.4, 0.0, 1, 10, se=0.1, df=math.inf).p_value(), 2 * 0.02275, rel_tol=1e-3)


def test_results_json_episodes_are_paired_by_seed():
    ctrls = {"a": {"episodes": [{"seed": 1, "mean_abs_d": 0.1}, {"seed": 2, "mean_abs_d": 0.2},
                                {"seed": 3, "mean_abs_d": float("nan")}]},
             "a@1": {"episodes": [{"seed": 2, "mean_abs_d": 0.4}, {"seed": 1, "mean_abs_d": 0.3}]},
             "b": {"episodes": [{"seed": 2, "mean_abs_d": 0.5}, {"seed": 4, "mean_abs_d": 0.6},
                                {"seed": 1, "mean_abs_d": 0.7, "smoothness": {"steering_tv": 2.0}}]}}
    a, b = episode_values(ctrls, "a", "mean_abs_d"), episode_values(ctrls, "b", "mean_abs_d")
    assert a == [{1: 0.1, 2: 0.2}, {2: 0.4, 1: 0.3}]
    A, B = paired_matrices(a, b)
    assert A.tolist() == [[0.1, 0.2], [0.3, 0.4]] and B.tolist() == [[0.7, 0.5]]
    assert episode_values(ctrls, "b", "smoothness.steering_tv") == [{1: 2.0}]
    arm_a, arm_b = arms(ctrls, ("a", "b"), "mean_abs_d")
    assert arm_a.X.tolist() == A.tolist() and arm_a.seeds == (0, 1) and arm_b.seeds == (0,)
    with pytest.raises(ValueError, match="no per-episode interventions for a, b"):
        arms(ctrls, ("a", "b"), "interventions")
    with pytest.raises(ValueError, match="non-empty"):
        mean_interval(Arm(np.zeros((1, 0))))
