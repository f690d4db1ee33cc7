"""Report layer: tables (Markdown / text, paper column), the claims check on crafted numbers,
figures, report.html (every image exists, missing artefacts listed) and a headless-Chromium
render of the page."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest

from attclf.commands.report import main
from attclf.errors import UserError
from attclf.report import (
    check_claims,
    claims_table,
    load_run,
    table1,
    table1_text,
    table2,
    write_report,
)
from attclf.report.claims import ClaimRow, decide, family_line
from attclf.report.html import markdown_to_html
from attclf.report.writer import claims_notes

CHROMIUM = Path("/usr/bin/chromium")

# Our numbers for the fake run: the image-based order holds, the state-based one fails
# (att-CLF (state) worse than CLF), UP helps under glare.
DEV = {"nmpc": 0.012, "clf": 0.140, "att-clf-state": 0.160, "v-e2e": 0.50, "e2e-clf": 0.30, "e2e-clf-uref": 0.25,
       "att-clf-image": 0.20, "att-clf-image+up": 0.19, "e2e-clf+oracle": 0.11, "e2e-clf-uref+oracle": 0.09,
       "att-clf-image+oracle": 0.08}
MS = {"nmpc": 41.3, "clf": 0.412, "att-clf-state": 1.87, "v-e2e": 1.2, "e2e-clf": 3.3, "e2e-clf-uref": 3.4,
      "att-clf-image": 3.4, "att-clf-image+up": 12.5, "e2e-clf+oracle": 3.3, "e2e-clf-uref+oracle": 3.4,
      "att-clf-image+oracle": 3.5}
OBS = {"nmpc": "state", "clf": "state", "att-clf-state": "state"}


def _controller(name: str, dev: float, interventions: float, tv: float, seed0: int = 1000) -> dict:
    lam = np.linspace(0, 2, 41)
    p = 1 - np.exp(-lam / dev)
    eps = [{"seed": seed0 + i, "mean_abs_d": dev * (1 + 0.1 * (i - 1)), "max_abs_d": 3 * dev,
            "interventions": int(round(interventions)) + (i % 2), "steps": 300} for i in range(3)]
    return {"observation": OBS.get(name, "image"), "mean_deviation_m": dev, "mean_deviation_until_exit_m": 0.9 * dev,
            "interventions_per_episode": interventions, "off_lane_rate": 0.02,
            "inference_ms_median": MS[name], "inference_ms_p95": 1.3 * MS[name],
            "deviation_curve": {"lambda_m": lam.tolist(), "p": p.tolist()},
            "deviation_auc": float(np.sum((p[1:] + p[:-1]) * np.diff(lam)) / 2 / 2.0),
            "smoothness": {"mean_abs_du_omega": 0.05 * tv, "mean_abs_du_a": 0.1, "steering_tv": tv},
            "episodes": eps}


def _suite(scenario: str) -> dict:
    return {"name": "heldout-v1", "episodes": 3, "seed": 1000, "steps": 300, "dt": 0.1, "scenario": scenario,
            "versions": {"attclf": "0.1.0", "torch": "2.13.0", "machine": "2-core CPU"}}


# Further training seeds of a learned method: every episode of seed k scaled by SPREAD[k] (their
# mean is 1, so a method's mean over seeds is its DEV), interventions unchanged.
SPREAD = (1.0, 1.01, 0.99)


def _with_seeds(controllers: dict, seeds: int) -> dict:
    """``controllers`` plus ``name@k`` (k < seeds) for every learned one, as ``attclf reproduce --seeds`` names them."""
    out = dict(controllers)
    for name, c in controllers.items():
        if name in OBS and name != "att-clf-state":
            continue
        for k in range(1, seeds):
            ck = json.loads(json.dumps(c))
            for ep in ck["episodes"]:
                ep["mean_abs_d"] *= SPREAD[k]
            ck["mean_deviation_m"] *= SPREAD[k]
            out[f"{name}@{k}"] = ck
    return out


def _variants(results: dict, name: str) -> list[dict]:
    """The controllers of method ``name`` for every training seed."""
    return [c for n, c in results["controllers"].items() if n == name or n.startswith(f"{name}@")]


def _results(seeds: int = 3) -> dict:
    return {"suite": _suite("normal"), "controllers": _with_seeds(
        {n: _controller(n, d, 1.0 if "att" in n else 3.0, 2.0) for n, d in DEV.items()}, seeds)}


def _glare(seeds: int = 3) -> dict:
    c = {"v-e2e": _controller("v-e2e", 0.9, 5.0, 6.0),
         "att-clf-image": _controller("att-clf-image", 0.7, 2.0, 5.0),
         "att-clf-image+up": _controller("att-clf-image+up", 0.5, 1.0, 3.0)}
    return {"suite": _suite("sun-glare"), "controllers": _with_seeds(c, seeds)}


def _png(path: Path, color: tuple[int, int, int]) -> None:
    import imageio.v3 as iio

    img = np.zeros((60, 100, 3), np.uint8)
    img[:] = color
    img[20:40, 30:70] = 255
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, img)


def make_fake_run(root: Path) -> Path:
    """Write a complete fake run folder at ``root``."""
    root.mkdir(parents=True)
    (root / "results.json").write_text(json.dumps(_results()))
    (root / "results_sun-glare.json").write_text(json.dumps(_glare()))
    for kind in ("att_clf_state", "v_e2e", "e2e_clf", "e2e_clf_uref", "att_clf_image"):
        d = root / "train" / kind
        d.mkdir(parents=True)
        lines = ["epoch,step,train_loss,val_loss,train_control,val_control"]
        lines += [f"{e},{10 * e},{1 / e},{1.2 / e},{0.5 / e},{0.6 / e}" for e in range(1, 6)]
        (d / "history.csv").write_text("\n".join(lines) + "\n")
    _png(root / "attention_profile.png", (40, 90, 160))
    _png(root / "attention_profile_state.png", (40, 90, 160))
    _png(root / "uncertainty_density.png", (160, 90, 40))
    _png(root / "frames" / "v-e2e_0000.png", (30, 120, 30))
    _png(root / "frames" / "att-clf-image_0000.png", (90, 90, 90))
    import imageio.v3 as iio

    (root / "drives").mkdir()
    iio.imwrite(root / "drives" / "att-clf-image.gif",
                np.stack([np.full((40, 60, 3), 40 * i, np.uint8) for i in range(4)]), loop=0)
    (root / "notes.md").write_text("# Findings\n\nThe **state** order fails: see `claims.md`.\n\n"
                                   "- item one\n- item <b>two</b>\n")
    return root


@pytest.fixture
def run_dir(tmp_path: Path) -> Path:
    """A complete fake run folder."""
    return make_fake_run(tmp_path / "demo")


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A complete fake run folder with its report written once (drawing the figures is the slow
    part of these tests); tests that use it only read it."""
    root = make_fake_run(tmp_path_factory.mktemp("written") / "demo")
    write_report(root)
    return root


def _img_srcs(html_text: str) -> list[str]:
    return re.findall(r'<(?:img|video)[^>]*\ssrc="([^"]+)"', html_text)


# ---------------------------------------------------------------------------- tables


def test_table1_markdown_has_ours_and_paper():
    md = table1(_results()).to_markdown()
    header = md.splitlines()[2]
    assert "Mean dev. [m]" in header and "Paper [m]" in header and "Paper [ms]" in header
    row = next(line for line in md.splitlines() if line.startswith("| NMPC "))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[:3] + cells[4:] == ["NMPC", "State", "0.012", "1 × 3", "0.011", "0.011", "41.3", "53.7", "818"]
    lo, hi = (float(x) for x in cells[3].strip("[]").split(","))
    # episodes 0.0108, 0.012, 0.0132 (sd 0.0012): 0.012 ± t(2 df) 4.30 x 0.0012 / sqrt(3) = ± 0.0030
    assert hi - 0.012 == pytest.approx(0.012 - lo, abs=2e-4) and 0.0026 <= hi - 0.012 <= 0.0034
    row = next(line for line in md.splitlines() if line.startswith("| att-CLF (image) |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[:3] + cells[4:] == ["att-CLF (image)", "Image", "0.200", "3 × 3", "0.180", "0.218", "3.40", "4.42",
                                     "32.0"]
    assert "| CLF | State | 0.140 | [0.1" in md and "| 1 × 3 | 0.126 | 0.150 | 0.412 | 0.536 | 5.00 |" in md
    assert "2080Ti" in md
    lines = md.splitlines()
    oracle = [i for i, line in enumerate(lines) if "+ oracle state |" in line]
    assert [lines[i].split("|")[1].strip() for i in oracle] == ["E2E-CLF + oracle state",
                                                                "E2E-CLF + learned u_ref + oracle state",
                                                                "att-CLF (image) + oracle state"]
    assert lines[oracle[-1]].startswith("| att-CLF (image) + oracle state | Image | 0.080 |")
    assert oracle[0] > next(i for i, line in enumerate(lines) if line.startswith("| att-CLF (image) + UP |"))
    assert "oracle state = the policy's own attention and u_ref with the true d, mu, kappa" in md


def test_table1_without_results_shows_paper_and_dashes():
    t = table1(None)
    md = t.to_markdown()
    assert "| V-E2E | Image | — | — | — | — | 0.573 | — | — | 2.00 |" in md
    text = t.to_text()
    assert "Table 1" in text and "0.573" in text


def test_unknown_controller_gets_a_row():
    res = _results()
    res["controllers"]["my-policy"] = _controller("clf", 0.3, 1.0, 1.0)
    md = table1(res).to_markdown()
    assert "| my-policy |" in md


def test_table2_robustness():
    a, b = table2(_results(), _glare())
    md = a.to_markdown()
    row = next(line for line in md.splitlines() if line.startswith("| att-CLF (image) |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    # interventions: mean, then sd over the 3 episodes (1, 2, 1 normal)
    assert cells[1].startswith("1.00 ± 0.58") and cells[3] == "1.6 ± 0.4"
    assert cells[5].startswith("0.700 ±") and cells[7] == "1.29"
    assert "| att-CLF (image) + UP |" in md
    assert "steering TV glare [rad]" in b.to_markdown()
    # glare file absent: our glare cells are missing, not an error
    a2, _ = table2(_results(), None)
    assert "—" in a2.to_markdown()


# ---------------------------------------------------------------------------- claims


def test_claims_on_crafted_numbers():
    rows = {r.claim: r for r in check_claims(_results(), _glare())}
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
    (tmp_path / "results.json").write_text(json.dumps(_results()))
    (tmp_path / "results_sun-glare.json").write_text(json.dumps(_glare()))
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
    res = _results()
    # att-CLF (image) better on one episode, worse on another: the paired interval contains 0.
    for name, devs in (("att-clf-image", (0.1, 0.5, 0.3)), ("e2e-clf", (0.3, 0.3, 0.3))):
        for c in _variants(res, name):
            for ep, d in zip(c["episodes"], devs):
                ep["mean_abs_d"] = d
    row = check_claims(res, None)[1]
    assert row.verdict == "inconclusive" and row.holds is None


def test_claims_use_every_training_seed():
    res = _results(seeds=1)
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
    res = _results()
    for c in _variants(res, "att-clf-state"):
        for ep in c["episodes"]:
            ep["mean_abs_d"] *= 0.07 / 0.16  # 0.07 / 0.14 = 0.50 <= 0.57 on every episode
    rows = check_claims(res, None)
    r = next(r for r in rows if r.claim.startswith("mean deviation ratio att-CLF (state) / CLF"))
    assert r.verdict == "holds" and r.ours.startswith("0.50")
    glare_rows = [r for r in rows if "glare" in r.claim]
    assert glare_rows and all(r.verdict == "not measured" and r.ours == "not measured" for r in glare_rows)
    uref = _with_seeds({"e2e-clf-uref": _controller("e2e-clf-uref", 0.15, 1.0, 2.0)}, 3)  # below att-CLF (image)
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
    rows = check_claims(_results(seeds=1), _glare(seeds=1))
    measured = [r for r in rows if r.verdict != "not measured"]
    assert measured and all(r.verdict == "1 seed: not a verdict" and r.holds is None and r.p_holm is None
                            for r in measured)
    root = make_fake_run(tmp_path / "demo")
    (root / "results.json").write_text(json.dumps(_results(seeds=1)))
    (root / "results_sun-glare.json").write_text(json.dumps(_glare(seeds=1)))
    html_text = write_report(root).read_text()
    claims_md = (root / "claims.md").read_text()
    for text in (claims_md, html_text):
        assert "1 seed: not a verdict" in text and "the family is the 0 claim(s)" in text
    assert "| holds |" not in claims_md and "| does not hold |" not in claims_md
    assert '<span class="verdict">holds</span>' not in html_text
    assert "9 without a verdict (fewer than 3 training seeds)" in html_text


def test_two_seeds_is_not_a_verdict():
    rows = check_claims(_results(seeds=2), None)
    assert rows[0].verdict == "2 seeds: not a verdict" and rows[0].seeds == 2


def test_holm_over_the_family_of_verdicts():
    def row(p: float, seeds: int | None = 3, direction: str = "holds") -> ClaimRow:
        return ClaimRow("c", "", "", "inconclusive", "", p, None, seeds, direction)

    # raw p 0.001, 0.01, 0.03, 0.04: Holm gives 0.004, 0.03, 0.06, 0.06; the 1-seed row is outside the family
    # (it does not make the family larger) and the not-measured one too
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
    res = _results()
    for c in _variants(res, "att-clf-image"):
        c["episodes"] = c["episodes"][:2]  # an interrupted evaluation
    line = "episode counts differ"
    assert not any(line in n for n in table1(_results()).notes)
    note = next(n for n in table1(res).notes if n.startswith(line))
    assert "3 episodes for most controllers" in note and "att-CLF (image) 2" in note
    row = check_claims(res, None)[1]
    assert "3 seeds × 2 episodes" in row.detail  # the claim compares on the common episodes ...
    root = make_fake_run(tmp_path / "run")
    (root / "results.json").write_text(json.dumps(res))
    html_text = write_report(root).read_text()
    assert (root / "claims.md").read_text().count(f"{line} (normal)") == 1  # ... and says so
    assert f"{line} (normal)" in html_text and f"{line}:" in (root / "table1.md").read_text()


# ---------------------------------------------------------------------------- report


def test_write_report_full(written: Path):
    run_dir, out = written, written / "report.html"
    for name in ("table1.md", "table2.md", "claims.md", "deviation_curve.png", "robustness.png",
                 "training_curves.png"):
        assert (run_dir / name).is_file(), name
    html_text = out.read_text()
    srcs = _img_srcs(html_text)
    assert len(srcs) == 9  # 3 drawn, 3 given figures, 2 frames, 1 drive
    for src in srcs:
        assert (run_dir / src).is_file(), src
    for needle in ("Table 1", "0.218", "heldout-v1", "1000 … 1002", "torch", "Claims", "Missing artefacts",
                   "Nothing is missing", "att-CLF (image) + UP"):
        assert needle in html_text, needle
    # notes.md rendered, and escaped
    assert "<strong>state</strong>" in html_text and "&lt;b&gt;two&lt;/b&gt;" in html_text
    assert "<b>two</b>" not in html_text
    assert '<td class="no"><span class="verdict">does not hold</span></td>' in html_text
    assert '<td class="yes"><span class="verdict">holds</span></td>' in html_text
    assert "http://" not in html_text and "https://" not in html_text  # nothing fetched from the network
    assert (run_dir / "table1.md").read_text() == table1(json.loads((run_dir / "results.json").read_text())).to_markdown()


def test_write_report_embedded(run_dir: Path):
    html_text = write_report(run_dir, embed=True).read_text()
    srcs = _img_srcs(html_text)
    assert srcs and all(s.startswith("data:image/") for s in srcs)


def test_partial_run_lists_missing(tmp_path: Path):
    root = tmp_path / "partial"
    root.mkdir()
    res = _results()
    del res["controllers"]["nmpc"]
    for c in res["controllers"].values():
        del c["deviation_curve"]
    (root / "results.json").write_text(json.dumps(res))
    (root / "deviation_curve.png").write_bytes(b"stale")  # from an earlier run: must not be shown
    html_text = write_report(root).read_text()
    missing = load_run(root).missing
    assert "results_sun-glare.json (not found)" in missing
    assert "results.json: controller 'nmpc' (not evaluated)" in missing
    assert any("attention_profile.png" in m for m in missing)
    assert any(m.startswith("train/v_e2e/history") for m in missing)
    for needle in ("results_sun-glare.json (not found)", "deviation_curve.png (not drawn",
                   "no sample frames", "no drives", "not measured", "Missing: attention profile"):
        assert needle in html_text, needle
    assert not (root / "deviation_curve.png").exists()
    for src in _img_srcs(html_text):
        assert (root / src).is_file(), src


def test_empty_and_corrupt_run(tmp_path: Path):
    root = tmp_path / "empty"
    root.mkdir()
    html_text = write_report(root).read_text()
    assert "results.json (not found)" in html_text and _img_srcs(html_text) == []
    (root / "results.json").write_text('{"controllers": {')  # interrupted write
    assert "results.json (unreadable" in write_report(root).read_text()
    with pytest.raises(FileNotFoundError, match="nope"):
        write_report(tmp_path / "nope")


def test_history_json_and_metrics_jsonl(tmp_path: Path):
    root = tmp_path / "r"
    (root / "train" / "v_e2e").mkdir(parents=True)
    (root / "train" / "v_e2e" / "history.json").write_text(json.dumps({"epoch": [1, 2], "train_loss": [1.0, 0.5],
                                                                       "val_loss": [1.1, 0.7]}))
    (root / "train" / "e2e_clf").mkdir()
    (root / "train" / "e2e_clf" / "metrics.jsonl").write_text(
        json.dumps({"kind": "train_step", "step": 1, "loss": 2.0}) + "\n"
        + json.dumps({"kind": "epoch", "step": 5, "epoch": 1, "train_loss": 1.0, "val_loss": 1.5}) + "\n")
    run = load_run(root)
    assert run.histories["v_e2e"] == [{"epoch": 1, "train_loss": 1.0, "val_loss": 1.1},
                                      {"epoch": 2, "train_loss": 0.5, "val_loss": 0.7}]
    assert run.histories["e2e_clf"][0]["val_loss"] == 1.5
    write_report(root)
    assert (root / "training_curves.png").is_file()


def test_markdown_subset():
    out = markdown_to_html("## Title\ntext `code` *it*\n\n1. a\n2. b\n\n```\n<x>\n```\n")
    assert "<h4>Title</h4>" in out and "<code>code</code>" in out and "<em>it</em>" in out
    assert "<ol>" in out and "<li>b</li>" in out and "<pre><code>&lt;x&gt;</code></pre>" in out


def test_main_prints_table(run_dir: Path, capsys):
    assert main([str(run_dir)]) == 0
    out = capsys.readouterr().out
    assert "Table 1" in out and "att-CLF (image)" in out and "report.html" in out
    assert table1_text(run_dir) in out
    with pytest.raises(UserError, match="absent"):
        main([str(run_dir / "absent")])


# ---------------------------------------------------------------------------- browser


@pytest.mark.skipif(not CHROMIUM.exists(), reason="headless Chromium test needs /usr/bin/chromium "
                    "(Debian: apt-get install chromium)")
def test_report_renders_in_headless_chromium(written: Path, tmp_path: Path):
    from PIL import Image

    html_path = written / "report.html"
    shot = tmp_path / "shot.png"
    cmd = [str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           "--hide-scrollbars", f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}",
           "--window-size=1280,2000", html_path.resolve().as_uri()]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=90)
    assert shot.is_file(), f"no screenshot; chromium rc={proc.returncode}\n{proc.stderr[-2000:]}"
    img = np.asarray(Image.open(shot).convert("RGB"), dtype=np.int32)
    assert img.shape[:2] == (2000, 1280)
    # Not blank: many distinct colours (text, tables, figures) and a fair share of non-white pixels.
    packed = (img[..., 0] << 16) | (img[..., 1] << 8) | img[..., 2]  # 1-D unique is fast, axis=0 is not
    assert len(np.unique(packed)) > 50
    assert (img.min(axis=2) < 200).mean() > 0.02
    # Our stylesheet was applied (not an error page): the header rule in the accent colour #2457a6.
    assert (packed == (0x24 << 16 | 0x57 << 8 | 0xA6)).sum() > 1000


def test_labels_and_auc_fallback():
    from attclf.methods import label
    from attclf.report.figures import deviation_auc

    assert label("att-clf-image+up") == "att-CLF (image) + UP"
    assert label("e2e-clf+up10") == "E2E-CLF + UP (10)"
    assert label("mystery") == "mystery"
    lam = np.linspace(0, 2, 101)
    # P = 1 everywhere: normalized area 1; recorded value wins when present
    assert deviation_auc({"deviation_curve": {"lambda_m": lam.tolist(), "p": [1.0] * 101}}) == pytest.approx(1.0)
    assert deviation_auc({"deviation_auc": 0.25, "deviation_curve": {"lambda_m": [0, 1], "p": [1, 1]}}) == 0.25
    assert deviation_auc({"deviation_curve": {"lambda_m": [0, 1], "p": [1]}}) is None
