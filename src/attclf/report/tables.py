"""The report's tables: the table type (a titled grid of already formatted strings, rendered to
Markdown, plain text (the terminal) or HTML from that one source, so the three never disagree),
the number formats every table uses, and the tables themselves (Table 1, the robustness study
(Table 2) and all metrics) built from parsed ``results.json`` files.
"""

from __future__ import annotations

import html
import math
import statistics
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from attclf.methods import (
    COMPARISON_NAMES,
    CONTROLLER_NAMES,
    PAPER_GLARE_DEVIATION,
    PAPER_HARDWARE,
    PAPER_INTERVENTIONS,
    PAPER_REAL_CAR_DEVIATION,
    ROBUSTNESS_NAMES,
    find,
    label,
    observation,
    split_seed,
)
from attclf.report.stats import LEVEL, arms, mean_interval, seed_variants

MISSING = "—"
NOT_MEASURED = "not measured"
Controllers = dict[str, dict[str, Any]]


# ---------------------------------------------------------------------------- formatting


def number(value: Any) -> float | None:
    """A finite float, or None (absent, null, NaN, not a number)."""
    if isinstance(value, bool):
        return None
    try:
        x = float(value)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def fmt(value: Any, digits: int = 3) -> str:
    """Fixed decimals; :data:`MISSING` for absent values."""
    x = number(value)
    return MISSING if x is None else f"{x:.{digits}f}"


def fmt_ms(value: Any) -> str:
    """Milliseconds with about three significant digits (0.312, 4.18, 31.2, 818)."""
    x = number(value)
    if x is None:
        return MISSING
    return f"{x:.0f}" if abs(x) >= 100 else f"{x:.1f}" if abs(x) >= 10 else f"{x:.2f}" if abs(x) >= 1 else f"{x:.3f}"


def fmt_pct(value: Any) -> str:
    """A rate in [0, 1] as a percentage."""
    x = number(value)
    return MISSING if x is None else f"{100 * x:.1f} %"


def episode_sd(ctrl: dict[str, Any], key: str) -> float | None:
    vals = [x for ep in ctrl.get("episodes") or [] if isinstance(ep, dict) and (x := number(ep.get(key))) is not None]
    return statistics.stdev(vals) if len(vals) >= 2 else None


def fmt_pm(mean: Any, sd: float | None, digits: int) -> str:
    """``mean ± sd``; the mean alone when the spread is unknown."""
    if number(mean) is None:
        return MISSING
    return fmt(mean, digits) if sd is None else f"{fmt(mean, digits)} ± {fmt(sd, digits)}"


# ---------------------------------------------------------------------------- the table type


@dataclass
class Table:
    """A titled table of strings.

    Attributes:
        title: one line.
        headers: column names.
        rows: one list of cells per row, ``len(headers)`` each.
        notes: footnotes (plain text).
        key: a short id (file stem and HTML anchor).
        align: one letter per column, ``l`` or ``r``; default: the first left, the rest right.
    """

    title: str
    headers: list[str]
    rows: list[list[str]]
    notes: list[str] = field(default_factory=list)
    key: str = ""
    align: str = ""

    def __post_init__(self) -> None:
        if not self.align:
            self.align = "l" + "r" * (len(self.headers) - 1)
        if len(self.align) != len(self.headers) or set(self.align) - {"l", "r"}:
            raise ValueError(f"table {self.title!r}: align {self.align!r} must be one l/r per column")
        for r in self.rows:
            if len(r) != len(self.headers):
                raise ValueError(f"table {self.title!r}: row {r!r} has {len(r)} cells, expected {len(self.headers)}")

    def to_markdown(self) -> str:
        """GitHub-flavoured Markdown: a bold title, the table (numbers right-aligned), notes."""
        def cell(s: str) -> str:
            return s.replace("|", "\\|")

        align = ["---:" if a == "r" else "---" for a in self.align]
        lines = [f"**{self.title}**", "", "| " + " | ".join(map(cell, self.headers)) + " |",
                 "|" + "|".join(align) + "|"]
        lines += ["| " + " | ".join(map(cell, r)) + " |" for r in self.rows]
        if self.notes:
            lines += [""] + [f"- {n}" for n in self.notes]
        return "\n".join(lines) + "\n"

    def to_text(self) -> str:
        """Fixed-width text for a terminal (first column left-aligned, the others right)."""
        widths = [max(len(h), *(len(r[i]) for r in self.rows)) if self.rows else len(h)
                  for i, h in enumerate(self.headers)]

        def line(cells: list[str]) -> str:
            return "  ".join(c.rjust(w) if a == "r" else c.ljust(w)
                             for c, w, a in zip(cells, widths, self.align)).rstrip()

        rule = "-" * (sum(widths) + 2 * (len(widths) - 1))
        out = [self.title, rule, line(self.headers), rule] + [line(r) for r in self.rows] + [rule]
        out += [f"  {n}" for n in self.notes]
        return "\n".join(out) + "\n"

    def to_html(self, cell_class: Callable[[int, int, str], str] | None = None) -> str:
        """An HTML ``<table>`` with a caption and the notes below; ``cell_class(row, col, text)``
        may return a CSS class for a body cell."""
        e = html.escape
        # The paper's columns are shown muted so ours stand out.
        paper = [h.startswith("Paper") for h in self.headers]
        head = "".join(f'<th class="paper">{e(h)}</th>' if p else f"<th>{e(h)}</th>"
                       for h, p in zip(self.headers, paper))
        body = []
        for i, r in enumerate(self.rows):
            cells = []
            for j, c in enumerate(r):
                cls = (["num"] if self.align[j] == "r" else []) + (["paper"] if paper[j] else [])
                if cell_class and (extra := cell_class(i, j, c)):
                    cls.append(extra)
                cells.append(f'<td class="{" ".join(cls)}">{e(c)}</td>' if cls else f"<td>{e(c)}</td>")
            body.append("<tr>" + "".join(cells) + "</tr>")
        notes = "".join(f"<li>{e(n)}</li>" for n in self.notes)
        return (f'<table id="{e(self.key)}"><caption>{e(self.title)}</caption><thead><tr>{head}</tr></thead>'
                f'<tbody>{"".join(body)}</tbody></table>' + (f'<ul class="notes">{notes}</ul>' if notes else ""))


# ---------------------------------------------------------------------------- helpers


def _ordered(controllers: Controllers, wanted: tuple[str, ...] | None = None, seeds: bool = True) -> list[str]:
    """Known methods in the paper's order, then any other controllers in the results (without
    the further training seeds ``name@k`` when ``seeds`` is False)."""
    names = list(wanted) if wanted is not None else list(COMPARISON_NAMES)
    if wanted is None:
        names += [n for n in controllers if n not in COMPARISON_NAMES and (seeds or split_seed(n)[1] == 0)]
    return names


def _pooled(controllers: Controllers, name: str, key: str) -> str:
    """``key`` of method ``name``: the recorded value for one seed, the mean over seeds for several."""
    vals = [x for c in seed_variants(controllers, name) if (x := number(c.get(key))) is not None]
    return fmt(sum(vals) / len(vals)) if vals else MISSING


def deviation_interval(controllers: Controllers, name: str) -> tuple[str, str, str]:
    """``(mean, interval, seeds x episodes)`` cells of method ``name``'s mean deviation over every
    training seed and episode; the mean of a one-seed method is its recorded ``mean_deviation_m``."""
    variants = seed_variants(controllers, name)
    means = [x for c in variants if (x := number(c.get("mean_deviation_m"))) is not None]
    if not means:
        return MISSING, MISSING, MISSING
    mean = fmt(means[0] if len(means) == 1 else sum(means) / len(means))
    try:
        ci = mean_interval(arms(controllers, (name,), "mean_abs_d")[0])
    except ValueError:
        return mean, MISSING, MISSING
    return mean, f"[{ci.lo:.3f}, {ci.hi:.3f}]", f"{ci.seeds} × {ci.episodes}"


def _observation(name: str, ctrl: dict[str, Any] | None) -> str:
    obs = (ctrl or {}).get("observation") or observation(name) or ""
    return str(obs).capitalize() if obs else MISSING


def _suite_line(results: dict[str, Any] | None) -> str:
    suite = (results or {}).get("suite") or {}
    if not suite:
        return "ours: suite definition not recorded"
    parts = [f"{suite.get('episodes', '?')} episodes", f"at most {suite.get('steps', '?')} steps",
             f"scenario {suite.get('scenario', '?')}", f"first seed {suite.get('seed', '?')}"]
    return f"ours: suite {suite.get('name', '?')!s}, " + ", ".join(parts)


def episode_count_line(results: dict[str, Any] | None, scenario: str = "") -> str | None:
    """A line for the report when the controllers of one results file ran different numbers of
    episodes (an interrupted or extended run); None when they agree. Table 1's mean is then over
    each controller's own episodes, while its interval and every claim use the episodes common to
    the methods they compare, so the two can disagree: the line says so."""
    counts = {n: len(c.get("episodes") or []) for n, c in ((results or {}).get("controllers") or {}).items()
              if isinstance(c, dict) and c.get("episodes")}
    if len(set(counts.values())) <= 1:
        return None
    usual = max(set(counts.values()), key=list(counts.values()).count)
    odd = ", ".join(f"{label(n)} {k}" for n, k in counts.items() if k != usual)
    where = f" ({scenario})" if scenario else ""
    return (f"episode counts differ{where}: {usual} episodes for most controllers, but {odd}; Table 1's mean "
            "dev. is over each controller's own episodes, its interval and every claim over the episodes the "
            "compared controllers have in common (the episode counts they state)")


# ---------------------------------------------------------------------------- Table 1


def table1(results: dict[str, Any] | None) -> Table:
    """The paper's Table 1 with our numbers beside the paper's.

    Args:
        results: the parsed normal-scenario ``results.json`` (or None: every cell of ours is
            missing, the paper's column still shows).
    """
    ctrls: Controllers = dict((results or {}).get("controllers") or {})
    rows = []
    for name in _ordered(ctrls, seeds=False):
        c = ctrls.get(name)
        m = find(name) if name in CONTROLLER_NAMES else None  # the paper's numbers are per base method
        rows.append([label(name), _observation(name, c), *deviation_interval(ctrls, name),
                     _pooled(ctrls, name, "mean_deviation_until_exit_m"), fmt(m.paper_mean_deviation_m) if m else MISSING,
                     fmt_ms((c or {}).get("inference_ms_median")), fmt_ms((c or {}).get("inference_ms_p95")),
                     fmt_ms(m.paper_inference_ms) if m else MISSING])
    notes = [f"paper: VISTA, 100 episodes of at most 300 steps, on an {PAPER_HARDWARE} "
             "(the paper prints seconds; here milliseconds)",
             _suite_line(results) + "; inference = per-step time of the controller alone, on the CPU the suite ran on (no GPU)",
             f"ours: mean over training seeds and episodes, {100 * LEVEL:.0f} % interval (training seeds and "
             "episodes resampled, small-sample t correction; docs/report.md); with 1 training seed it covers the "
             "episodes only, the spread between trainings is not measured; inference times from the first seed",
             "mean dev. charges a step that ends in an intervention as |d| = 2 m and drives on; to 1st exit = the "
             "paper's protocol, each episode ends at its first lane exit",
             f"{MISSING} = not measured (ours) or not in the paper; UP = uncertainty propagation; oracle state = "
             "the policy's own attention and u_ref with the true d, mu, kappa in its QP"]
    if any("+perception" in n for n in ctrls):
        notes.append("+ perception = the modular pipeline: att-CLF (state) and its QP on a perception stage's "
                     "camera estimates of d, mu, kappa (the same seed's), instead of the true state")
    notes += [line] if (line := episode_count_line(results)) else []
    return Table("Table 1: mean lane deviation and inference time",
                 ["Method", "Obs.", "Mean dev. [m]", f"{100 * LEVEL:.0f} % CI [m]", "Seeds × ep.", "To 1st exit [m]",
                  "Paper [m]", "Infer. median [ms]", "Infer. p95 [ms]", "Paper [ms]"], rows, notes, key="table1",
                 align="llrrrrrrrr")


# ---------------------------------------------------------------------------- all metrics


def metrics_table(results: dict[str, Any] | None, title: str, key: str) -> Table:
    """Every scalar metric of every controller of one results file."""
    ctrls: Controllers = dict((results or {}).get("controllers") or {})
    rows = []
    for name in _ordered(ctrls):
        if name not in ctrls:
            continue
        c = ctrls[name]
        rows.append([label(name), fmt(c.get("mean_deviation_m")), fmt(c.get("mean_deviation_until_exit_m")),
                     fmt(c.get("deviation_auc")),
                     fmt(c.get("interventions_per_episode"), 2), fmt_pct(c.get("off_lane_rate")),
                     fmt_ms(c.get("inference_ms_median")), fmt_ms(c.get("inference_ms_p95")),
                     str(len(c.get("episodes") or [])) if c.get("episodes") else MISSING])
    return Table(title, ["Method", "Mean dev. [m]", "To 1st exit [m]", "Dev. AUC", "Interv./ep.", "Episodes off lane",
                         "Infer. median [ms]", "Infer. p95 [ms]", "Episodes"], rows,
                 [_suite_line(results),
                  "a step that ends in an intervention counts as |d| = 2 m (half the lane) in the deviation "
                  "metrics; AUC = area under P(|d| < λ) divided by the λ range (1 = always centred); "
                  "episodes off lane = share of episodes with at least one intervention"], key=key)


# ---------------------------------------------------------------------------- Table 2


def table2(normal: dict[str, Any] | None, glare: dict[str, Any] | None) -> tuple[Table, Table]:
    """The robustness study (the paper's Table 2 and Sec. 5.4): ``(interventions and deviation,
    control smoothness)`` of V-E2E and att-CLF (image) without / with uncertainty propagation,
    under the normal scenario (from ``results.json``) and under sun glare."""
    n_ctrls: Controllers = dict((normal or {}).get("controllers") or {})
    g_ctrls: Controllers = dict((glare or {}).get("controllers") or {})
    rows_a, rows_b = [], []
    for name in ROBUSTNESS_NAMES:
        n, g = n_ctrls.get(name) or {}, g_ctrls.get(name) or {}
        rows_a.append([
            label(name),
            fmt_pm(n.get("interventions_per_episode"), episode_sd(n, "interventions"), 2),
            fmt_pm(g.get("interventions_per_episode"), episode_sd(g, "interventions"), 2),
            PAPER_INTERVENTIONS.get(name, MISSING),
            fmt_pm(n.get("mean_deviation_m"), episode_sd(n, "mean_abs_d"), 3),
            fmt_pm(g.get("mean_deviation_m"), episode_sd(g, "mean_abs_d"), 3),
            PAPER_REAL_CAR_DEVIATION.get(name, MISSING),
            PAPER_GLARE_DEVIATION.get(name, MISSING)])
        sn, sg = n.get("smoothness") or {}, g.get("smoothness") or {}
        rows_b.append([label(name),
                       fmt(sn.get("mean_abs_du_omega"), 4), fmt(sg.get("mean_abs_du_omega"), 4),
                       fmt(sn.get("mean_abs_du_a"), 4), fmt(sg.get("mean_abs_du_a"), 4),
                       fmt(sn.get("steering_tv"), 3), fmt(sg.get("steering_tv"), 3)])
    a = Table("Table 2: interventions and mean deviation, normal vs sun glare",
              ["Method", "Interv./ep. normal", "Interv./ep. glare", "Paper interv. (car)",
               "Mean dev. normal [m]", "Mean dev. glare [m]", "Paper dev. (car) [m]", "Paper dev. (sun) [m]"],
              rows_a,
              ["ours: mean ± sd over episodes (the mean deviation is over all steps, the sd over episode means); "
               "a step that ends in an intervention counts as |d| = 2 m",
               "paper: the real car, 3 trials, mean ± sd over trials; 'sun' = the trials most corrupted by "
               "sunlight (Sec. 5.4), att-CLF without / with UP",
               "normal: " + _suite_line(normal).removeprefix("ours: "),
               "glare: " + _suite_line(glare).removeprefix("ours: ")]
              + (["ours: the first training seed of each policy (Table 1 and the claims use every seed)"]
                 if any(split_seed(n)[1] for n in [*n_ctrls, *g_ctrls]) else []), key="table2")
    b = Table("Table 2b: control smoothness, normal vs sun glare",
              ["Method", "mean |Δu_ω| normal [rad/s]", "mean |Δu_ω| glare [rad/s]", "mean |Δu_a| normal [m/s²]",
               "mean |Δu_a| glare [m/s²]", "steering TV normal [rad]", "steering TV glare [rad]"], rows_b,
              ["per-step changes of the command (attclf.evaluation.smoothness); steering TV = total variation of the "
               "steering angle per episode; the paper shows this only as a plot (Fig. 6b)"], key="table2b")
    return a, b
