"""Report layer: tables (Markdown / text, paper column), figures, report.html (every image exists,
missing artefacts listed) and a headless-Chromium render of the page; the claims in test_claims.py."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest

from attclf.commands.report import main
from attclf.errors import UserError
from attclf.report import load_run, table1, table1_text, table2, write_report
from attclf.report.html import markdown_to_html

from .conftest import fake_controller, fake_glare, fake_results

CHROMIUM = Path("/usr/bin/chromium")


def _img_srcs(html_text: str) -> list[str]:
    return re.findall(r'<(?:img|video)[^>]*\ssrc="([^"]+)"', html_text)


# ---------------------------------------------------------------------------- tables


def test_table1_markdown_has_ours_and_paper():
    md = table1(fake_results()).to_markdown()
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
    res = fake_results()
    res["controllers"]["my-policy"] = fake_controller("clf", 0.3, 1.0, 1.0)
    md = table1(res).to_markdown()
    assert "| my-policy |" in md


def test_table2_robustness():
    a, b = table2(fake_results(), fake_glare())
    md = a.to_markdown()
    row = next(line for line in md.splitlines() if line.startswith("| att-CLF (image) |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    # interventions: mean, then sd over the 3 episodes (1, 2, 1 normal)
    assert cells[1].startswith("1.00 ± 0.58") and cells[3] == "1.6 ± 0.4"
    assert cells[5].startswith("0.700 ±") and cells[7] == "1.29"
    assert "| att-CLF (image) + UP |" in md
    assert "steering TV glare [rad]" in b.to_markdown()
    # glare file absent: our glare cells are missing, not an error
    a2, _ = table2(fake_results(), None)
    assert "—" in a2.to_markdown()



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
    res = fake_results()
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
