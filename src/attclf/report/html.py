"""``report.html``: one self-contained page (inline CSS, no scripts, no network).

Figures are referenced by relative path inside the run folder (the folder is the unit you copy)
or, with ``embed=True``, inlined as base64 data URIs so the HTML file alone is enough. A figure
that is absent is drawn as a labelled placeholder, never as a broken image.
"""

from __future__ import annotations

import base64
import html
import mimetypes
import re
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any
from urllib.parse import quote

from attclf.report.claims import ClaimRow, claims_table, family_line
from attclf.report.obstacles import obstacle_claims_table
from attclf.report.run_folder import RunFolder
from attclf.report.stats import MIN_SEEDS
from attclf.report.tables import Table

e = html.escape

CSS = """
:root { --fg:#1d2330; --muted:#5b6475; --line:#d9dee7; --band:#f5f7fa; --accent:#2457a6;
        --yes:#1f7a3a; --yes-bg:#e3f4e8; --no:#a32020; --no-bg:#fbe6e6; --na:#6b6b6b; --na-bg:#efefef; }
* { box-sizing: border-box; }
body { margin:0; font:15px/1.5 -apple-system,"Segoe UI",Roboto,"Helvetica Neue",Arial,"DejaVu Sans",sans-serif;
       color:var(--fg); background:#fff; }
main { max-width:1180px; margin:0 auto; padding:28px 32px 64px; }
header { border-bottom:3px solid var(--accent); margin-bottom:8px; padding-bottom:10px; }
h1 { font-size:26px; margin:0 0 4px; }
h2 { font-size:20px; margin:36px 0 10px; padding-bottom:4px; border-bottom:1px solid var(--line); }
h3 { font-size:16px; margin:18px 0 6px; }
.sub { color:var(--muted); margin:0; }
nav { margin:14px 0 0; font-size:14px; }
nav a { color:var(--accent); text-decoration:none; margin-right:14px; white-space:nowrap; }
p { margin:6px 0 10px; }
code { font:13px/1.4 "DejaVu Sans Mono",Menlo,Consolas,monospace; background:var(--band); padding:1px 4px; border-radius:3px; }
table { border-collapse:collapse; margin:8px 0 4px; font-size:14px; width:auto; max-width:100%; }
caption { text-align:left; font-weight:600; padding:0 0 6px; font-size:15px; }
th, td { border-bottom:1px solid var(--line); padding:5px 10px; vertical-align:top; }
th { background:var(--band); text-align:left; font-weight:600; border-bottom:2px solid #b9c1cf; }
td.paper, th.paper { color:var(--muted); font-style:italic; }
td.num { text-align:right; font-variant-numeric:tabular-nums; white-space:nowrap; }
tbody tr:nth-child(even) td { background:#fafbfc; }
ul.notes { margin:2px 0 14px; padding-left:18px; color:var(--muted); font-size:13px; }
.kv td:first-child { color:var(--muted); white-space:nowrap; }
.verdict { font-weight:600; border-radius:3px; padding:1px 8px; white-space:nowrap; }
td.yes .verdict { color:var(--yes); background:var(--yes-bg); }
td.no .verdict { color:var(--no); background:var(--no-bg); }
td.na .verdict { color:var(--na); background:var(--na-bg); }
figure { margin:10px 0 18px; }
figure img, figure video { max-width:100%; height:auto; border:1px solid var(--line); border-radius:4px; background:#fff; }
figcaption { color:var(--muted); font-size:13px; margin-top:4px; }
.grid { display:grid; grid-template-columns:repeat(auto-fill,minmax(260px,1fr)); gap:14px; }
.grid figure { margin:0; }
.placeholder { border:2px dashed #c4cad6; border-radius:6px; padding:18px; color:var(--muted);
               background:var(--band); font-size:14px; }
.missing li { font-family:"DejaVu Sans Mono",Menlo,Consolas,monospace; font-size:13px; }
.ok { color:var(--yes); }
.notes-md { background:var(--band); border-left:4px solid var(--accent); padding:8px 16px; border-radius:0 4px 4px 0; }
footer { margin-top:40px; color:var(--muted); font-size:12px; border-top:1px solid var(--line); padding-top:8px; }
"""


@dataclass
class Page:
    """What :func:`render` needs; paths are relative to the run folder.

    Attributes:
        run: the loaded run folder.
        table1, metrics, table2: the tables (``metrics``: one per scenario present).
        claims: the claims rows.
        figures: ``{figure key: relative path or None}`` for the generated and found figures.
        embed: inline images as data URIs instead of relative paths.
        claims_notes: extra lines under the claims table (e.g. episode counts that differ).
        obstacles: the obstacle table (None: the run has no obstacle-suite results, no section).
        obstacle_claims: the obstacle claims rows.
    """

    run: RunFolder
    table1: Table
    metrics: list[Table]
    table2: tuple[Table, Table]
    claims: list[ClaimRow]
    figures: dict[str, str | None] = field(default_factory=dict)
    embed: bool = False
    claims_notes: list[str] = field(default_factory=list)
    obstacles: Table | None = None
    obstacle_claims: list[ClaimRow] = field(default_factory=list)


def _src(run: RunFolder, rel: str, embed: bool) -> str:
    if embed:
        mime = mimetypes.guess_type(rel)[0] or "application/octet-stream"
        return f"data:{mime};base64," + base64.b64encode((run.root / rel).read_bytes()).decode("ascii")
    return quote(rel)


def _figure(run: RunFolder, rel: str | None, caption: str, embed: bool, what: str) -> str:
    if rel is None or not run.has(rel):
        return f'<div class="placeholder">Missing: {e(what)} (<code>{e(rel or "not generated")}</code>).</div>'
    src = e(_src(run, rel, embed))
    if rel.lower().endswith((".mp4", ".webm")):
        media = f'<video src="{src}" controls loop muted></video>'
    else:
        media = f'<img src="{src}" alt="{e(caption)}" loading="lazy">'
    return f"<figure>{media}<figcaption>{e(caption)}</figcaption></figure>"


def _inline_md(text: str) -> str:
    s = e(text)
    s = re.sub(r"`([^`]+)`", r"<code>\1</code>", s)
    s = re.sub(r"\*\*([^*]+)\*\*", r"<strong>\1</strong>", s)
    s = re.sub(r"(?<![*\w])\*([^*]+)\*(?!\w)", r"<em>\1</em>", s)
    return s


def markdown_to_html(text: str) -> str:
    """A small Markdown subset for ``notes.md``: ``#`` headings, ``-``/``*``/``1.`` lists,
    paragraphs, fenced code, inline code, bold, italics. Everything is escaped first, so notes
    cannot inject markup."""
    out: list[str] = []
    para: list[str] = []
    list_tag: str | None = None
    fence: list[str] | None = None

    def flush() -> None:
        nonlocal list_tag
        if para:
            out.append("<p>" + " ".join(_inline_md(p) for p in para) + "</p>")
            para.clear()
        if list_tag:
            out.append(f"</{list_tag}>")
            list_tag = None

    for line in text.splitlines():
        if fence is not None:
            if line.strip().startswith("```"):
                out.append("<pre><code>" + e("\n".join(fence)) + "</code></pre>")
                fence = None
            else:
                fence.append(line)
            continue
        s = line.strip()
        if s.startswith("```"):
            flush()
            fence = []
        elif not s:
            flush()
        elif m := re.match(r"(#{1,4})\s+(.*)", s):
            flush()
            level = min(len(m.group(1)) + 2, 6)  # notes sit under an <h2>
            out.append(f"<h{level}>{_inline_md(m.group(2))}</h{level}>")
        elif m := re.match(r"([-*]|\d+\.)\s+(.*)", s):
            tag = "ol" if m.group(1)[0].isdigit() else "ul"
            if para:
                out.append("<p>" + " ".join(_inline_md(p) for p in para) + "</p>")
                para.clear()
            if list_tag != tag:
                if list_tag:
                    out.append(f"</{list_tag}>")
                out.append(f"<{tag}>")
                list_tag = tag
            out.append(f"<li>{_inline_md(m.group(2))}</li>")
        else:
            if list_tag:
                flush()
            para.append(s)
    if fence is not None:
        out.append("<pre><code>" + e("\n".join(fence)) + "</code></pre>")
    flush()
    return "\n".join(out)


_SUITE_KEYS = ("name", "scenario", "episodes", "seed", "steps", "dt")


def _suite_rows(results: dict[str, Any] | None) -> dict[str, str]:
    """``{row label: value}`` of one results file's suite definition (empty when absent)."""
    if results is None:
        return {}
    suite = results.get("suite") or {}
    rows = {k: str(suite[k]) for k in _SUITE_KEYS if k in suite}
    rows |= {k: "—" if v is None else str(v) for k, v in suite.items() if k not in _SUITE_KEYS and k != "versions"}
    seeds = sorted({ep["seed"] for c in (results.get("controllers") or {}).values() if isinstance(c, dict)
                    for ep in (c.get("episodes") or []) if isinstance(ep, dict) and isinstance(ep.get("seed"), int)})
    if seeds:
        contiguous = seeds == list(range(seeds[0], seeds[-1] + 1))
        rows["episode seeds"] = (f"{seeds[0]} … {seeds[-1]} ({len(seeds)} seeds, "
                                 + ("contiguous)" if contiguous else "not contiguous)"))
    versions = suite.get("versions") or {}
    if isinstance(versions, dict):
        rows |= {f"version: {k}": "—" if v is None else str(v) for k, v in versions.items()}
    return rows


NORMAL_COLUMN = "normal (<code>results.json</code>)"
GLARE_COLUMN = "sun glare (<code>results_sun-glare.json</code>)"
OBSTACLES_COLUMN = "obstacles (<code>results_obstacles.json</code>)"


def _suites(columns: list[tuple[str, dict[str, Any] | None]]) -> str:
    """The suite definitions side by side, one column ``(heading HTML, results)`` each (rows:
    the union of their fields)."""
    rows = [_suite_rows(res) for _, res in columns]
    keys = list(dict.fromkeys(k for r in rows for k in r))
    if not keys:
        return '<div class="placeholder">No suite definition (no results file).</div>'
    dash = "—"
    body = "".join(f"<tr><td>{e(k)}</td>" + "".join(f"<td>{e(r.get(k, dash))}</td>" for r in rows) + "</tr>"
                   for k in keys)
    head = "<th></th>" + "".join(f"<th>{h}</th>" for h, _ in columns)
    return f'<table class="kv"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def _claims_html(table: Table) -> str:
    """The claims table with the verdict cell coloured (holds / does not hold / inconclusive or
    not measured)."""
    verdicts = {"holds": "yes", "does not hold": "no"}
    col = table.headers.index("Verdict")
    raw = table.to_html(lambda i, j, c: (verdicts.get(c, "na") if j == col else ""))
    # Wrap the verdict text in a badge; the text stays, colour is only a second cue.
    return re.sub(r'(<td class="(?:yes|no|na)">)([^<]*)(</td>)', r'\1<span class="verdict">\2</span>\3', raw)


SECTIONS = [("suite", "Suite"), ("table1", "Table 1"), ("deviation", "Deviation curves"),
            ("metrics", "All metrics"), ("robustness", "Robustness"), ("training", "Training"),
            ("attention", "Attention"), ("uncertainty", "Uncertainty"), ("frames", "Frames"),
            ("drives", "Drives"), ("claims", "Claims"), ("notes", "Notes"), ("missing", "Missing")]


def _obstacles(page: Page) -> list[str]:
    """The obstacle section: its table, the top-view figure and its claims (empty without results)."""
    if page.obstacles is None:
        return []
    rows = page.obstacle_claims
    held = sum(r.verdict == "holds" for r in rows)
    return ['<h2 id="obstacles">Obstacles (beyond the paper)</h2>', page.obstacles.to_html(),
            _figure(page.run, page.figures.get("obstacle_tracks"), "Top view in the road's curvilinear frame "
                    "(s along, d across, stretched): obstacle boxes, the grown boxes and the barrier's boundary "
                    "b = 0, and each controller's path; a cross marks a collision, open circles frames whose "
                    "barrier was infeasible, diamonds interventions (the path is cut there).", page.embed, "obstacle trajectories (obstacle_tracks.json)"),
            f"<p><strong>{held}</strong> of {len(rows)} obstacle claims hold; {e(family_line(rows))}.</p>",
            _claims_html(obstacle_claims_table(rows))]


def render(page: Page) -> str:
    """The whole HTML document as a string."""

    run, fig, emb = page.run, page.figures, page.embed
    parts: list[str] = []
    add = parts.append
    add('<h2 id="suite">Evaluation suite</h2>')
    if not run.lane_keeping:  # a run of the obstacle suite alone
        add(_suites([(OBSTACLES_COLUMN, run.results_obstacles)]))
        parts += _obstacles(page)
        add('<h2 id="training">Training curves</h2>')
        add(_figure(run, fig.get("training_curves"), "Training and validation loss per epoch for each policy.",
                    emb, "training curves (no training history)"))
        return _document(page, parts, [("suite", "Suite"), ("obstacles", "Obstacles"), ("training", "Training"),
                                       ("notes", "Notes"), ("missing", "Missing")])
    add(_suites([(NORMAL_COLUMN, run.results), (GLARE_COLUMN, run.results_glare)]
                 + ([(OBSTACLES_COLUMN, run.results_obstacles)] if run.results_obstacles is not None else [])))

    add('<h2 id="table1">Comparison with the paper</h2>')
    add(page.table1.to_html())
    add('<h2 id="deviation">Deviation curves (paper Fig. 3, right)</h2>')
    add(_figure(run, fig.get("deviation_curve"), "P(|d| < λ) for every method; the legend gives the "
                "area under each curve.", emb, "deviation curves (no controller recorded a deviation_curve)"))
    add('<h2 id="metrics">All metrics</h2>')
    parts += [t.to_html() for t in page.metrics] or ['<div class="placeholder">No results.</div>']

    add('<h2 id="robustness">Robustness study (paper Table 2, Fig. 6)</h2>')
    add(page.table2[0].to_html())
    add(page.table2[1].to_html())
    add(_figure(run, fig.get("robustness"), "Normal (plain) vs sun glare (hatched): interventions, mean "
                "deviation, steering total variation.", emb, "robustness figure"))

    add('<h2 id="training">Training curves</h2>')
    add(_figure(run, fig.get("training_curves"), "Training and validation loss per epoch for each policy "
                "(totals differ in their terms across policies; the last panel compares the shared control L2).",
                emb, "training curves (no training history)"))
    add('<h2 id="attention">Attention profile (paper Fig. 4a)</h2>')
    add(_figure(run, fig.get("attention_profile"), "att-CLF (image) attention k1, k2, c1 against the lateral offset d.",
                emb, "attention profile"))
    add(_figure(run, fig.get("attention_profile_state"), "att-CLF (state): the same attention heads, fed the "
                "true state.", emb, "attention profile (state)"))
    add('<h2 id="uncertainty">Uncertainty propagation (paper Fig. 4b)</h2>')
    add(_figure(run, fig.get("uncertainty_density"), "State samples and the density they induce over the "
                "steering rate u_ω.", emb, "uncertainty density"))

    add('<h2 id="frames">Sample camera frames</h2>')
    if run.frames:
        add('<div class="grid">' + "".join(_figure(run, f, Path(f).stem, emb, f) for f in run.frames) + "</div>")
    else:
        add('<div class="placeholder">Missing: sample frames (<code>frames/*.png</code>).</div>')
    add('<h2 id="drives">Drives</h2>')
    if run.drives:
        add('<div class="grid">' + "".join(_figure(run, f, Path(f).stem, emb, f) for f in run.drives) + "</div>")
    else:
        add('<div class="placeholder">Missing: drive animations (<code>drives/*.gif</code>).</div>')

    add('<h2 id="claims">Reading the results: the paper\'s claims on our simulator</h2>')
    counts = [sum(r.verdict == v for r in page.claims) for v in ("holds", "does not hold", "inconclusive")]
    few = sum(r.verdict.endswith("not a verdict") for r in page.claims)
    unmeasured = len(page.claims) - sum(counts) - few
    add(f"<p><strong>{counts[0]}</strong> of {len(page.claims)} claims hold on our numbers, "
        f"<strong>{counts[1]}</strong> do not, {counts[2]} inconclusive (after the Holm correction), "
        f"{few} without a verdict (fewer than {MIN_SEEDS} training seeds), {unmeasured} not measured.</p>")
    add(f"<p>{e(family_line(page.claims))}.</p>")
    add(_claims_html(claims_table(page.claims, page.claims_notes)))
    parts += _obstacles(page)
    sections = SECTIONS if page.obstacles is None else [*SECTIONS[:-2], ("obstacles", "Obstacles"), *SECTIONS[-2:]]
    return _document(page, parts, sections)


def _document(page: Page, parts: list[str], sections: list[tuple[str, str]]) -> str:
    """The page around ``parts``: the notes, the missing list, the header and its navigation."""
    run = page.run
    add = parts.append
    add('<h2 id="notes">Notes</h2>')
    if run.notes and run.notes.strip():
        add('<div class="notes-md">' + markdown_to_html(run.notes) + "</div>")
    else:
        add('<div class="placeholder">No <code>notes.md</code> in the run folder.</div>')
    add('<h2 id="missing">Missing artefacts</h2>')
    if run.missing:
        add('<ul class="missing">' + "".join(f"<li>{e(m)}</li>" for m in run.missing) + "</ul>")
    else:
        add('<p class="ok">Nothing is missing.</p>')

    nav = "".join(f'<a href="#{k}">{e(v)}</a>' for k, v in sections)
    stamp = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>attclf report: {e(run.root.name)}</title><style>{CSS}</style></head><body><main>"
        "<header><h1>att-CLF reproduction report</h1>"
        f'<p class="sub">Run folder <code>{e(run.root.name)}</code> · generated {e(stamp)} · '
        "paper: <em>Learning Stability Attention in Vision-based End-to-end Driving Policies</em> (L4DC 2023)</p>"
        f"<nav>{nav}</nav></header>"
        + "\n".join(parts)
        + '<footer>Generated by <code>attclf.report</code>; regenerate with '
        f"<code>python -m attclf.report {e(str(run.root))}</code>.</footer></main></body></html>\n"
    )
