"""Writing a run folder's report: tables, figures and a self-contained ``report.html``.

Written into the run folder: ``table1.md``, ``table2.md``, ``claims.md``, ``deviation_curve.png``,
``robustness.png``, ``training_curves.png``, ``report.html``; with obstacle-suite results also
``table_obstacles.md``, ``claims_obstacles.md`` and ``obstacle_tracks.png``. Read from it (all optional; what is
absent is listed in the report): see :mod:`attclf.report.run_folder`.
"""

from __future__ import annotations

from pathlib import Path

from attclf import atomic
from attclf.report import figures
from attclf.report.claims import check_claims, claims_table
from attclf.report.html import Page, render
from attclf.report.obstacle_figure import plot_obstacle_tracks
from attclf.report.obstacles import obstacle_claims, obstacle_claims_table, obstacle_table
from attclf.report.run_folder import (
    ATTENTION_PROFILE,
    ATTENTION_PROFILE_STATE,
    UNCERTAINTY_DENSITY,
    RunFolder,
    load_run,
)
from attclf.report.tables import episode_count_line, metrics_table, table1, table2
from attclf.training.curves import plot_training_curves

TABLE1_MD = "table1.md"
TABLE2_MD = "table2.md"
CLAIMS_MD = "claims.md"
DEVIATION_CURVE = "deviation_curve.png"
ROBUSTNESS = "robustness.png"
TRAINING_CURVES = "training_curves.png"
REPORT_HTML = "report.html"
TABLE_OBSTACLES_MD = "table_obstacles.md"
CLAIMS_OBSTACLES_MD = "claims_obstacles.md"
OBSTACLE_FIGURE = "obstacle_tracks.png"


def table1_text(run_dir: str | Path) -> str:
    """Table 1 of ``run_dir/results.json`` as fixed-width text (paper column beside ours)."""
    return table1(load_run(run_dir).results).to_text()


def obstacles_text(run_dir: str | Path) -> str:
    """The obstacle table of ``run_dir/results_obstacles.json`` as fixed-width text ("" without it)."""
    run = load_run(run_dir)
    table = obstacle_table(run.results_obstacles, run.obstacle_reference, run.seed_block)
    return "" if table is None else table.to_text()


def claims_notes(run: RunFolder) -> list[str]:
    """The lines the claims table adds about this run: episode counts that differ between
    controllers, and the image policies' pairing on seeds when they share a perception stage."""
    lines = [episode_count_line(run.results, "normal"), episode_count_line(run.results_glare, "sun glare")]
    if run.seed_block("att-clf-image"):
        lines.append("the image policies of training seed k all start from seed k's perception stage "
                     "(perception: pretrained): compared with each other they are paired on training seeds "
                     "(a blocked design; docs/report.md)")
    return [line for line in lines if line]


def _generated(run: RunFolder, name: str, made: Path | None, what: str) -> str | None:
    """The relative path of a figure we just drew; a stale file from an earlier run is removed
    when the data for it is gone, so the report never shows a figure its numbers do not back."""
    path = run.root / name
    if made is None:
        path.unlink(missing_ok=True)
        run.missing.append(f"{name} (not drawn: {what})")
        return None
    return name


def write_report(run_dir: str | Path, embed: bool = False) -> Path:
    """Write the tables, figures and ``report.html`` of a run folder.

    Args:
        run_dir: a folder as written by ``attclf reproduce`` (any subset of its artefacts).
        embed: inline every image into the HTML as a base64 data URI (a single portable file)
            instead of referencing it by relative path.

    Returns:
        The path of ``report.html``.

    Raises:
        FileNotFoundError: ``run_dir`` is not a folder. Absent or unreadable artefacts are not
            errors; they are listed under "Missing artefacts".
    """
    run = load_run(run_dir)
    root = run.root
    t1 = table1(run.results)
    t2 = table2(run.results, run.results_glare)
    claims = check_claims(run.results, run.results_glare, run.seed_block)
    metrics = [metrics_table(res, title, key) for res, title, key in (
        (run.results, "All metrics: normal scenario", "metrics-normal"),
        (run.results_glare, "All metrics: sun glare", "metrics-glare"),
        (run.results_obstacles, "All metrics: obstacles", "metrics-obstacles")) if res is not None]
    obstacles = obstacle_table(run.results_obstacles, run.obstacle_reference, run.seed_block)
    o_claims = obstacle_claims(run.results_obstacles, run.obstacle_reference, run.seed_block) if obstacles else []

    lk = run.lane_keeping  # a run of the obstacle suite alone writes none of the lane-keeping files
    if lk:
        atomic.write_text(root / TABLE1_MD, t1.to_markdown())
        atomic.write_text(root / TABLE2_MD, t2[0].to_markdown() + "\n" + t2[1].to_markdown())
        atomic.write_text(root / CLAIMS_MD, claims_table(claims, claims_notes(run)).to_markdown())
    if obstacles is not None:
        atomic.write_text(root / TABLE_OBSTACLES_MD, obstacles.to_markdown())
        atomic.write_text(root / CLAIMS_OBSTACLES_MD, obstacle_claims_table(o_claims).to_markdown())

    figs: dict[str, str | None] = {
        "training_curves": _generated(run, TRAINING_CURVES, plot_training_curves(
            run.histories, root / TRAINING_CURVES), "no training history"),
        "attention_profile": ATTENTION_PROFILE if run.has(ATTENTION_PROFILE) else None,
        "attention_profile_state": ATTENTION_PROFILE_STATE if run.has(ATTENTION_PROFILE_STATE) else None,
        "uncertainty_density": UNCERTAINTY_DENSITY if run.has(UNCERTAINTY_DENSITY) else None,
    }
    if lk:
        figs["deviation_curve"] = _generated(run, DEVIATION_CURVE, figures.plot_deviation_curves(
            run.controllers(), root / DEVIATION_CURVE), "no deviation_curve in results.json")
        figs["robustness"] = _generated(run, ROBUSTNESS, figures.plot_robustness(
            run.controllers(), run.controllers(glare=True), root / ROBUSTNESS), "no robustness controllers")
    if obstacles is not None:
        figs["obstacle_tracks"] = _generated(run, OBSTACLE_FIGURE, plot_obstacle_tracks(
            run.obstacle_tracks, root / OBSTACLE_FIGURE), "no obstacle_tracks.json")
    out = root / REPORT_HTML
    atomic.write_text(out, render(Page(run=run, table1=t1, metrics=metrics, table2=t2, claims=claims,
                                       figures=figs, embed=embed, claims_notes=claims_notes(run),
                                       obstacles=obstacles, obstacle_claims=o_claims)))
    return out
