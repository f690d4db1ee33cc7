"""The obstacle table and claims on crafted results, and the report of a run of the obstacle suite
alone (its files, no lane-keeping ones, `attclf report` on it)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from attclf.commands.report import main
from attclf.report import load_run, write_report
from attclf.report.obstacles import LANE_KEEPING_TOLERANCE, obstacle_claims, obstacle_table

EPISODES = 12
SEED0 = 1_000_000


def _controller(collide: float, away: float, obs: str = "state", rng_seed: int = 0, ms: float = 0.5) -> dict:
    """Per-episode rows: a collision in the first ``collide`` share of the episodes, ``|d|`` away
    around ``away`` (with a shared per-episode difficulty, so paired differences are tight)."""
    rng = np.random.default_rng(rng_seed)
    hard = 1 + 0.3 * np.sin(np.arange(EPISODES))  # the same episodes are hard for everyone
    eps = []
    for i in range(EPISODES):
        hit = int(i < round(collide * EPISODES))
        eps.append({"seed": SEED0 + i, "mean_abs_d": 0.1, "interventions": i % 2, "steps": 300,
                    "collisions": hit, "min_clearance": 0.0 if hit else 0.3 + 0.01 * i,
                    "mean_abs_d_away": float(away * hard[i] * (1 + 0.02 * rng.standard_normal())),
                    "obstacles_passed": 2 - hit * 2})
    return {"observation": obs, "inference_ms_median": ms, "collisions_per_episode": collide, "episodes": eps}


def _results(learned_seeds: int = 3, learned: bool = True) -> dict:
    ctrls = {"nmpc": _controller(0.0, 0.03), "clf": _controller(0.9, 0.12), "cbf-clf": _controller(0.0, 0.075)}
    if learned:
        for k in range(learned_seeds):
            suffix = f"@{k}" if k else ""
            ctrls[f"v-e2e{suffix}"] = _controller(0.5 + 0.02 * k, 0.2, "image", 10 + k, 2.0)
            ctrls[f"att-clf-cbf-image{suffix}"] = _controller(0.1 + 0.02 * k, 0.06, "image", 20 + k, 4.0)
    return {"suite": {"name": "heldout-v1", "episodes": EPISODES, "seed": SEED0, "steps": 300,
                      "scenario": "obstacles", "obstacles": {"count": 2}}, "controllers": ctrls}


def _reference() -> dict:
    ref = _controller(0.0, 0.05)
    ref["episodes"] = [{k: ep[k] for k in ("seed", "mean_abs_d_away")} | {"steps_away": 100} for ep in ref["episodes"]]
    return {"suite": {"reference": True}, "controllers": {"clf": ref}}


def _verdicts(rows) -> dict[str, str]:
    return {r.claim: r.verdict for r in rows}


def test_table_rows_intervals_and_reference():
    table = obstacle_table(_results(), _reference())
    assert table is not None and table.key == "obstacles"
    labels = [r[0] for r in table.rows]
    assert labels[:3] == ["NMPC", "CLF", "CBF-CLF-QP"]
    assert "CLF without obstacles (reference)" in labels
    assert not any("@" in lab or "seed 1" in lab for lab in labels)  # seeds pooled into one row
    col = table.headers.index
    clf = table.rows[labels.index("CLF")]
    mean, lo, hi = (float(x) for x in clf[col("Collisions / ep.")].replace("[", "").replace("]", "")
                    .replace(",", "").split())
    assert lo <= mean <= hi and mean == pytest.approx(round(0.9 * EPISODES) / EPISODES, abs=0.01)
    assert clf[col("Min. clearance [m]")] == "0.000"
    assert clf[col("Passed (of the obstacles)")].startswith(f"{(EPISODES - round(0.9 * EPISODES)) / EPISODES:.2f}")
    assert table.rows[labels.index("CBF-CLF-QP")][col("Seeds × ep.")] == f"1 × {EPISODES}"
    learned = table.rows[next(i for i, lab in enumerate(labels) if lab.startswith("att-clf-cbf-image")
                              or lab.startswith("att-CLF + CBF (image)"))]
    assert learned[col("Seeds × ep.")] == f"3 × {EPISODES}"
    ref = table.rows[labels.index("CLF without obstacles (reference)")]
    assert ref[col("Mean |d| away [m]")].startswith("0.05") and ref[col("Collisions / ep.")] == "—"
    assert "|" in table.to_markdown() and "Obstacles" in table.to_text()


def test_no_obstacle_results_no_table():
    assert obstacle_table(None) is None
    assert obstacle_table({"controllers": {}}) is None


def test_claims_verdicts_with_three_seeds():
    rows = obstacle_claims(_results(), _reference())
    v = _verdicts(rows)
    collide = next(r for r in rows if r.claim.startswith("fewer collisions"))
    assert collide.verdict == "holds" and collide.seeds == 3 and collide.p_holm is not None
    assert next(r for r in rows if "prevents collisions" in r.claim).verdict == "holds"
    costs = {r.claim.split(", ")[1].split(" / ")[0]: r for r in rows if "costs little" in r.claim}
    assert LANE_KEEPING_TOLERANCE < 0.075 / 0.05
    assert costs["CBF-CLF-QP"].verdict == "does not hold"  # 1.5 over the reference
    assert costs["NMPC"].verdict == "holds"  # 0.6
    assert "holds" in v.values()


def test_claims_one_seed_and_absent_rows():
    one = obstacle_claims(_results(learned_seeds=1), _reference())
    assert next(r for r in one if r.claim.startswith("fewer collisions")).verdict == "1 seed: not a verdict"
    classical = obstacle_claims(_results(learned=False), None)
    assert all(r.verdict == "not measured" for r in classical if "costs little" in r.claim)  # no reference
    collide = next(r for r in classical if r.claim.startswith("fewer collisions"))
    assert collide.verdict == "not measured" and "no per-episode collisions" in collide.detail
    # the classical claim still has its verdict: the family is what is measured
    assert next(r for r in classical if "prevents collisions" in r.claim).verdict == "holds"
    assert all(r.verdict == "not measured" for r in obstacle_claims(None, None))


def _tracks() -> dict:
    s = np.linspace(0, 120, 121)
    return {"suite": {"lane_width": 4.0}, "footprint": {"half_length": 2.3, "half_width": 0.9, "margin": 0.3},
            "episodes": [{"seed": SEED0, "obstacles": [[50.0, 1.4, 2.2, 0.9]],
                          "tracks": {"clf": {"s": s[:48].tolist(), "d": [0.0] * 48, "collision": 47, "infeasible": []},
                                     "cbf-clf": {"s": s.tolist(), "d": (0.5 * np.exp(-((s - 50) / 10) ** 2)).tolist(),
                                                 "collision": None, "infeasible": [45, 46]}}}]}


def _obstacle_run(root: Path, tracks: bool = True) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    (root / "results_obstacles.json").write_text(json.dumps(_results()))
    (root / "obstacle_reference.json").write_text(json.dumps(_reference()))
    if tracks:
        (root / "obstacle_tracks.json").write_text(json.dumps(_tracks()))
    return root


def test_report_of_an_obstacle_run(tmp_path: Path):
    root = _obstacle_run(tmp_path / "run")
    html = write_report(root).read_text()
    for name in ("table_obstacles.md", "claims_obstacles.md", "obstacle_tracks.png", "report.html"):
        assert (root / name).is_file(), name
    for name in ("table1.md", "table2.md", "claims.md", "deviation_curve.png"):
        assert not (root / name).exists(), name  # no lane-keeping files for an obstacle run
    assert 'id="obstacles"' in html and 'id="claims-obstacles"' in html and 'src="obstacle_tracks.png"' in html
    assert 'id="table1"' not in html
    run = load_run(root)
    assert not run.lane_keeping and run.missing == []  # nothing of lane keeping is expected
    assert "holds" in (root / "claims_obstacles.md").read_text()


def test_missing_tracks_are_listed_and_lane_keeping_runs_have_no_section(tmp_path: Path):
    root = _obstacle_run(tmp_path / "run", tracks=False)
    html = write_report(root).read_text()
    assert "obstacle_tracks.json (not found)" in html and not (root / "obstacle_tracks.png").exists()
    plain = tmp_path / "plain"
    plain.mkdir()
    (plain / "results.json").write_text(json.dumps({"controllers": {"clf": _controller(0, 0.1)}}))
    html = write_report(plain).read_text()
    assert 'id="obstacles"' not in html and not (plain / "table_obstacles.md").exists()
    assert not any("obstacle" in m for m in load_run(plain).missing)


def test_cli_report_on_an_obstacle_run(tmp_path: Path, capsys):
    root = _obstacle_run(tmp_path / "run")
    assert main([str(root)]) == 0
    out = capsys.readouterr().out
    assert "Obstacles: collisions" in out and "report:" in out


def test_a_lane_keeping_run_with_obstacle_results_has_both(tmp_path: Path):
    root = _obstacle_run(tmp_path / "run")
    (root / "results.json").write_text(json.dumps({"suite": {"scenario": "normal"},
                                                   "controllers": {"clf": _controller(0, 0.1)}}))
    html = write_report(root).read_text()
    assert 'id="table1"' in html and 'id="obstacles"' in html and 'href="#obstacles"' in html
    assert "results_obstacles.json</code>)</th>" in html and "results.json</code>)</th>" in html  # both suites
    assert (root / "table1.md").is_file() and (root / "table_obstacles.md").is_file()
    assert load_run(root).lane_keeping


def test_cli_refuses_a_corrupt_obstacle_results_file(tmp_path: Path):
    from attclf.errors import UserError

    root = _obstacle_run(tmp_path / "run")
    (root / "results_obstacles.json").write_text("{not json")
    with pytest.raises(UserError, match="results_obstacles.json"):
        main([str(root)])
    assert not (root / "report.html").exists()
    # the library call lists it instead
    write_report(root)
    assert any(m.startswith("results_obstacles.json") for m in load_run(root).missing)
