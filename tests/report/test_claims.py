"""The claims check: verdicts on crafted numbers, the pairing of seeds that share a checkpoint or a
perception stage, ratio intervals, no verdict from fewer than 3 seeds, Holm over the family."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from attclf.report import check_claims, claims_table, load_run, table1, write_report
from attclf.report.claims import ClaimRow, decide, family_line
from attclf.report.writer import claims_notes

from .conftest import (
    fake_controller,
    fake_glare,
    fake_results,
    make_fake_run,
    variants_of,
    with_seeds,
)


def test_claims_on_crafted_numbers():
    rows = {r.claim: r for r in check_claims(fake_results(), fake_glare())}
    image = rows["mean deviation: att-CLF (image) < E2E-CLF < V-E2E"]
    assert image.verdict == "holds" and image.holds is True
    assert image.ours.startswith("att-CLF (image) 0.200 [") and "V-E2E 0.500 [" in image.ours
    assert "att-CLF (image) − E2E-CLF: -0.100 [" in image.detail
    assert "3 seeds × 3 episodes, paired episodes, seeds drawn per method" in image.detail
    state = rows["mean deviation: NMPC < att-CLF (state) < CLF"]
    assert state.verdict == "does not hold" and state.holds is False
    assert "att-CLF (state) − CLF: 0.020 [" in state.detail
    r = rows["mean deviation ratio att-CLF (state) / CLF at most the paper's"]
    assert r.verdict == "does not hold" and r.ours.startswith("1.14") and r.paper.startswith("0.57")
    # the ratio carries its own interval, next to the point estimate
    assert re.fullmatch(r"1\.14 \[1\.1\d, 1\.1\d\] \(0\.160 / 0\.140\)", r.ours), r.ours
    assert "att-CLF (state) / CLF: 1.143 [" in r.detail and "against the paper's 0.57" in r.detail
    r = rows["mean deviation ratio att-CLF (image) / E2E-CLF at most the paper's"]
    # 0.667 against 0.66: above on every episode, but the seed spread (±1 %) keeps 0.66 in the interval
    assert r.ours.startswith("0.67 [") and r.verdict == "inconclusive" and r.p_holm >= r.p > 0.05
    r = rows["mean deviation ratio att-CLF (image) / V-E2E at most the paper's"]
    assert r.ours.startswith("0.40") and r.verdict == "does not hold"
    ablation = next(r for c, r in rows.items() if c.startswith("learned attention adds to a learned reference"))
    assert ablation.verdict == "holds" and "E2E-CLF + learned u_ref 0.250 [" in ablation.ours
    assert "att-CLF (image) − E2E-CLF + learned u_ref: -0.050 [" in ablation.detail
    up = next(r for c, r in rows.items() if c.startswith("uncertainty propagation lowers"))
    assert up.verdict == "holds" and up.ours.startswith("att-CLF (image) + UP 0.500 [")
    assert "paired on seeds and episodes" in up.detail
    fewer = next(r for c, r in rows.items() if "fewer interventions" in c and "normal" in c)
    assert fewer.verdict == "holds" and fewer.paper.startswith("1.6 vs 4.0")


@pytest.mark.parametrize("perception", ["pretrained", "none", None])
def test_a_run_with_a_perception_stage_pairs_its_image_policies_on_seeds(tmp_path: Path, perception: str | None):
    """``perception: pretrained`` in the run's config (stages.json): every image policy of seed k
    starts from seed k's perception stage, so the claims between image policies are paired on
    seeds. The fake run's seed spread is shared by every method (SPREAD), so the pairing removes
    it: the ratio claim that the spread kept inconclusive is decided."""
    (tmp_path / "results.json").write_text(json.dumps(fake_results()))
    (tmp_path / "results_sun-glare.json").write_text(json.dumps(fake_glare()))
    if perception is not None:
        (tmp_path / "stages.json").write_text(json.dumps({"config": {"preset": "study", "perception": perception},
                                                          "done": {}}))
    run = load_run(tmp_path)
    blocked = perception == "pretrained"
    for name in ("v-e2e", "e2e-clf", "e2e-clf-uref", "att-clf-image", "att-clf-image+up", "e2e-clf+oracle",
                 "att-clf-state+perception"):
        assert (run.seed_block(name) == "perception stage") is blocked, name
    assert not any(run.seed_block(n) for n in ("att-clf-state", "nmpc", "clf", "cbf-clf", "unknown"))
    rows = {r.claim: r for r in check_claims(run.results, run.results_glare, run.seed_block)}
    plain = {r.claim: r for r in check_claims(run.results, run.results_glare)}
    image = rows["mean deviation: att-CLF (image) < E2E-CLF < V-E2E"]
    shared = "3 seeds × 3 episodes, paired on seeds (shared perception stage) and episodes"
    assert (shared in image.detail) is blocked
    assert ("seeds drawn per method" in image.detail) is not blocked
    state = rows["mean deviation: NMPC < att-CLF (state) < CLF"]  # no image policy: unchanged before Holm
    assert (state.detail, state.p) == (plain[state.claim].detail, plain[state.claim].p)
    assert "seeds drawn per method" in state.detail
    up = next(r for c, r in rows.items() if c.startswith("uncertainty propagation lowers"))
    assert "paired on seeds and episodes" in up.detail and "shared" not in up.detail  # one checkpoint
    ratio = "mean deviation ratio att-CLF (image) / E2E-CLF at most the paper's"
    assert plain[ratio].verdict == "inconclusive"
    assert rows[ratio].verdict == ("does not hold" if blocked else "inconclusive")
    note = any("perception stage" in line for line in claims_notes(run))
    assert note is blocked


def test_claim_with_overlapping_episodes_is_inconclusive():
    res = fake_results()
    # att-CLF (image) better on one episode, worse on another: the paired interval contains 0.
    for name, devs in (("att-clf-image", (0.1, 0.5, 0.3)), ("e2e-clf", (0.3, 0.3, 0.3))):
        for c in variants_of(res, name):
            for ep, d in zip(c["episodes"], devs):
                ep["mean_abs_d"] = d
    row = check_claims(res, None)[1]
    assert row.verdict == "inconclusive" and row.holds is None


def test_claims_use_every_training_seed():
    res = fake_results(seeds=1)
    for k, shift in ((1, 0.05), (2, -0.05)):
        c = json.loads(json.dumps(res["controllers"]["att-clf-state"]))
        for ep in c["episodes"]:
            ep["mean_abs_d"] += shift
        c["mean_deviation_m"] += shift
        res["controllers"][f"att-clf-state@{k}"] = c
    md = table1(res).to_markdown()
    assert "att-clf-state@1" not in md and "(seed 1)" not in md  # one row per method
    row = next(line for line in md.splitlines() if line.startswith("| att-CLF (state) |"))
    assert "| 3 × 3 |" in row and "| 0.160 |" in row
    state = check_claims(res, None)[0]
    assert "3 seeds × 3 episodes" in state.detail and not state.verdict.endswith("not a verdict")


def test_claims_ratio_that_holds_and_not_measured():
    res = fake_results()
    for c in variants_of(res, "att-clf-state"):
        for ep in c["episodes"]:
            ep["mean_abs_d"] *= 0.07 / 0.16  # 0.07 / 0.14 = 0.50 <= 0.57 on every episode
    rows = check_claims(res, None)
    r = next(r for r in rows if r.claim.startswith("mean deviation ratio att-CLF (state) / CLF"))
    assert r.verdict == "holds" and r.ours.startswith("0.50")
    glare_rows = [r for r in rows if "glare" in r.claim]
    assert glare_rows and all(r.verdict == "not measured" and r.ours == "not measured" for r in glare_rows)
    uref = with_seeds({"e2e-clf-uref": fake_controller("e2e-clf-uref", 0.15, 1.0, 2.0)}, 3)  # below att-CLF (image)
    res["controllers"].update(uref)
    r = next(r for r in check_claims(res, None) if r.claim.startswith("learned attention adds"))
    assert r.verdict == "does not hold"
    for name in uref:
        del res["controllers"][name]
    r = next(r for r in check_claims(res, None) if r.claim.startswith("learned attention adds"))
    assert r.verdict == "not measured" and "E2E-CLF + learned u_ref" in r.detail
    del res["controllers"]["nmpc"]
    r = check_claims(res, None)[0]
    assert r.verdict == "not measured" and "NMPC" in r.detail
    assert all(r.holds is None for r in check_claims(None, None))
    md = claims_table(rows).to_markdown()
    assert "| Claim | Paper | Ours | Verdict | p (Holm) | Paired statistic |" in md and "not measured" in md


def test_one_seed_is_not_a_verdict_anywhere(tmp_path: Path):
    """The demo trains each policy once: no claim about a learned method gets a verdict, in the
    rows, in claims.md and in report.html."""
    rows = check_claims(fake_results(seeds=1), fake_glare(seeds=1))
    measured = [r for r in rows if r.verdict != "not measured"]
    assert measured and all(r.verdict == "1 seed: not a verdict" and r.holds is None and r.p_holm is None
                            for r in measured)
    root = make_fake_run(tmp_path / "demo")
    (root / "results.json").write_text(json.dumps(fake_results(seeds=1)))
    (root / "results_sun-glare.json").write_text(json.dumps(fake_glare(seeds=1)))
    html_text = write_report(root).read_text()
    claims_md = (root / "claims.md").read_text()
    for text in (claims_md, html_text):
        assert "1 seed: not a verdict" in text and "the family is the 0 claim(s)" in text
    assert "| holds |" not in claims_md and "| does not hold |" not in claims_md
    assert '<span class="verdict">holds</span>' not in html_text
    assert "9 without a verdict (fewer than 3 training seeds)" in html_text


def test_two_seeds_is_not_a_verdict():
    rows = check_claims(fake_results(seeds=2), None)
    assert rows[0].verdict == "2 seeds: not a verdict" and rows[0].seeds == 2


def test_holm_over_the_family_of_verdicts():
    def row(p: float, seeds: int | None = 3, direction: str = "holds") -> ClaimRow:
        return ClaimRow("c", "", "", "inconclusive", "", p, None, seeds, direction)

    # raw p 0.001, 0.01, 0.03, 0.04: Holm gives 0.004, 0.03, 0.06, 0.06; the 1-seed row is outside the family
    # (it does not make the family larger), the not-measured one too; a claim between methods
    # without training (seeds None) needs no seeds
    out = decide([row(0.04), row(0.01, direction="does not hold"), row(0.03), row(1e-6, seeds=1),
                  ClaimRow("c", "", "not measured", "not measured"), row(0.001, seeds=None)])
    assert [r.verdict for r in out] == ["inconclusive", "does not hold", "inconclusive", "1 seed: not a verdict",
                                        "not measured", "holds"]
    assert [r.p_holm for r in out] == [pytest.approx(0.06), pytest.approx(0.03), pytest.approx(0.06), None, None,
                                       pytest.approx(0.004)]
    assert "the family is the 4 claim(s)" in family_line(out) and "Holm-Bonferroni" in family_line(out)
    # without the correction 0.03 and 0.04 would be verdicts too
    assert sum(r.p < 0.05 for r in out if r.in_family) == 4


def test_episode_counts_that_differ_are_stated(tmp_path: Path):
    res = fake_results()
    for c in variants_of(res, "att-clf-image"):
        c["episodes"] = c["episodes"][:2]  # an interrupted evaluation
    line = "episode counts differ"
    assert not any(line in n for n in table1(fake_results()).notes)
    note = next(n for n in table1(res).notes if n.startswith(line))
    assert "3 episodes for most controllers" in note and "att-CLF (image) 2" in note
    row = check_claims(res, None)[1]
    assert "3 seeds × 2 episodes" in row.detail  # the claim compares on the common episodes ...
    root = make_fake_run(tmp_path / "run")
    (root / "results.json").write_text(json.dumps(res))
    html_text = write_report(root).read_text()
    assert (root / "claims.md").read_text().count(f"{line} (normal)") == 1  # ... and says so
    assert f"{line} (normal)" in html_text and f"{line}:" in (root / "table1.md").read_text()
