"""Tables of the report: Table 1, the robustness study (Table 2), all metrics, and the claims
check. Each is a :class:`Table` of already formatted strings, rendered to Markdown, plain text
(the terminal) or HTML from that one source, so the three never disagree.
"""

from __future__ import annotations

import html
import math
import statistics
from dataclasses import dataclass, field
from typing import Any, Callable

from attclf.reporting.paper import (METHOD_BY_NAME, METHODS, PAPER_GLARE_DEVIATION, PAPER_HARDWARE,
                                    PAPER_INTERVENTIONS, PAPER_REAL_CAR_DEVIATION, ROBUSTNESS_METHODS,
                                    label)

MISSING = "—"
NOT_MEASURED = "not measured"
Controllers = dict[str, dict[str, Any]]


# ---------------------------------------------------------------------------- formatting


def _num(value: Any) -> float | None:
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
    x = _num(value)
    return MISSING if x is None else f"{x:.{digits}f}"


def fmt_ms(value: Any) -> str:
    """Milliseconds with about three significant digits (0.312, 4.18, 31.2, 818)."""
    x = _num(value)
    if x is None:
        return MISSING
    return f"{x:.0f}" if abs(x) >= 100 else f"{x:.1f}" if abs(x) >= 10 else f"{x:.2f}" if abs(x) >= 1 else f"{x:.3f}"


def fmt_pct(value: Any) -> str:
    """A rate in [0, 1] as a percentage."""
    x = _num(value)
    return MISSING if x is None else f"{100 * x:.1f} %"


def _episode_sd(ctrl: dict[str, Any], key: str) -> float | None:
    vals = [x for ep in ctrl.get("episodes") or [] if isinstance(ep, dict) and (x := _num(ep.get(key))) is not None]
    return statistics.stdev(vals) if len(vals) >= 2 else None


def fmt_pm(mean: Any, sd: float | None, digits: int) -> str:
    """``mean ± sd``; the mean alone when the spread is unknown."""
    if _num(mean) is None:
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


def _ordered(controllers: Controllers, wanted: tuple[str, ...] | None = None) -> list[str]:
    """Known methods in the paper's order, then any other controllers in the results."""
    names = list(wanted) if wanted is not None else [m.name for m in METHODS]
    if wanted is None:
        names += [n for n in controllers if n not in METHOD_BY_NAME]
    return names


def _observation(name: str, ctrl: dict[str, Any] | None) -> str:
    obs = (ctrl or {}).get("observation") or (METHOD_BY_NAME[name].observation if name in METHOD_BY_NAME else "")
    return str(obs).capitalize() if obs else MISSING


def _suite_line(results: dict[str, Any] | None) -> str:
    suite = (results or {}).get("suite") or {}
    if not suite:
        return "ours: suite definition not recorded"
    parts = [f"{suite.get('episodes', '?')} episodes", f"at most {suite.get('steps', '?')} steps",
             f"scenario {suite.get('scenario', '?')}", f"first seed {suite.get('seed', '?')}"]
    return f"ours: suite {suite.get('name', '?')!s}, " + ", ".join(parts)


# ---------------------------------------------------------------------------- Table 1


def table1(results: dict[str, Any] | None) -> Table:
    """The paper's Table 1 with our numbers beside the paper's.

    Args:
        results: the parsed normal-scenario ``results.json`` (or None: every cell of ours is
            missing, the paper's column still shows).
    """
    ctrls: Controllers = dict((results or {}).get("controllers") or {})
    rows = []
    for name in _ordered(ctrls):
        c = ctrls.get(name)
        m = METHOD_BY_NAME.get(name)
        rows.append([label(name), _observation(name, c),
                     fmt((c or {}).get("mean_deviation_m")), fmt(m.paper_mean_deviation_m) if m else MISSING,
                     fmt_ms((c or {}).get("inference_ms_median")), fmt_ms((c or {}).get("inference_ms_p95")),
                     fmt_ms(m.paper_inference_ms) if m else MISSING])
    notes = [f"paper: VISTA, 100 episodes of at most 300 steps, on an {PAPER_HARDWARE} "
             "(the paper prints seconds; here milliseconds)",
             _suite_line(results) + "; inference = per-step time of the controller alone, on the CPU the suite ran on (no GPU)",
             f"{MISSING} = not measured (ours) or not in the paper; UP = uncertainty propagation"]
    return Table("Table 1: mean lane deviation and inference time",
                 ["Method", "Obs.", "Mean dev. [m]", "Paper [m]", "Infer. median [ms]", "Infer. p95 [ms]",
                  "Paper [ms]"], rows, notes, key="table1", align="llrrrrr")


# ---------------------------------------------------------------------------- all metrics


def metrics_table(results: dict[str, Any] | None, title: str, key: str) -> Table:
    """Every scalar metric of every controller of one results file."""
    ctrls: Controllers = dict((results or {}).get("controllers") or {})
    rows = []
    for name in _ordered(ctrls):
        if name not in ctrls:
            continue
        c = ctrls[name]
        rows.append([label(name), fmt(c.get("mean_deviation_m")), fmt(c.get("deviation_auc")),
                     fmt(c.get("interventions_per_episode"), 2), fmt_pct(c.get("off_lane_rate")),
                     fmt_ms(c.get("inference_ms_median")), fmt_ms(c.get("inference_ms_p95")),
                     str(len(c.get("episodes") or [])) if c.get("episodes") else MISSING])
    return Table(title, ["Method", "Mean dev. [m]", "Dev. AUC", "Interv./ep.", "Episodes off lane",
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
    for name in ROBUSTNESS_METHODS:
        n, g = n_ctrls.get(name) or {}, g_ctrls.get(name) or {}
        rows_a.append([
            label(name),
            fmt_pm(n.get("interventions_per_episode"), _episode_sd(n, "interventions"), 2),
            fmt_pm(g.get("interventions_per_episode"), _episode_sd(g, "interventions"), 2),
            PAPER_INTERVENTIONS.get(name, MISSING),
            fmt_pm(n.get("mean_deviation_m"), _episode_sd(n, "mean_abs_d"), 3),
            fmt_pm(g.get("mean_deviation_m"), _episode_sd(g, "mean_abs_d"), 3),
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
               "glare: " + _suite_line(glare).removeprefix("ours: ")], key="table2")
    b = Table("Table 2b: control smoothness, normal vs sun glare",
              ["Method", "mean |Δu_ω| normal [rad/s]", "mean |Δu_ω| glare [rad/s]", "mean |Δu_a| normal [m/s²]",
               "mean |Δu_a| glare [m/s²]", "steering TV normal [rad]", "steering TV glare [rad]"], rows_b,
              ["per-step changes of the command (attclf.evaluation.smoothness); steering TV = total variation of the "
               "steering angle per episode; the paper shows this only as a plot (Fig. 6b)"], key="table2b")
    return a, b


# ---------------------------------------------------------------------------- claims


@dataclass(frozen=True)
class ClaimRow:
    """One claim of the paper checked on our numbers.

    Attributes:
        claim: the claim in words.
        paper: the paper's numbers.
        ours: our numbers (or :data:`NOT_MEASURED`).
        holds: True / False, or None when we lack the numbers to tell.
        detail: a factual remark (e.g. the order we measured when the claimed one fails).
    """

    claim: str
    paper: str
    ours: str
    holds: bool | None
    detail: str = ""

    @property
    def verdict(self) -> str:
        """``"yes"``, ``"no"`` or ``"not measured"``."""
        return NOT_MEASURED if self.holds is None else "yes" if self.holds else "no"


def _metric(ctrls: Controllers, name: str, key: str) -> float | None:
    return _num((ctrls.get(name) or {}).get(key))


def _order_claim(ctrls: Controllers, names: tuple[str, ...], paper: str) -> ClaimRow:
    claim = "mean deviation: " + " < ".join(label(n) for n in names)
    vals = [_metric(ctrls, n, "mean_deviation_m") for n in names]
    if any(v is None for v in vals):
        absent = ", ".join(label(n) for n, v in zip(names, vals) if v is None)
        have = ", ".join(f"{label(n)} {v:.3f}" for n, v in zip(names, vals) if v is not None)
        return ClaimRow(claim, paper, NOT_MEASURED, None,
                        f"no mean deviation for {absent}" + (f" (measured: {have})" if have else ""))
    ours = " < ".join(f"{v:.3f}" for v in vals) if all(a < b for a, b in zip(vals, vals[1:])) \
        else ", ".join(f"{label(n)} {v:.3f}" for n, v in zip(names, vals))
    holds = all(a < b for a, b in zip(vals, vals[1:]))
    detail = "" if holds else "measured order: " + " < ".join(
        label(n) for n, _ in sorted(zip(names, vals), key=lambda t: t[1]))
    return ClaimRow(claim, paper, ours, holds, detail)


def _ratio_claim(ctrls: Controllers, num: str, den: str, paper_ratio: float) -> ClaimRow:
    claim = f"mean deviation ratio {label(num)} / {label(den)}"
    a, b = _metric(ctrls, num, "mean_deviation_m"), _metric(ctrls, den, "mean_deviation_m")
    pn, pd = METHOD_BY_NAME[num].paper_mean_deviation_m, METHOD_BY_NAME[den].paper_mean_deviation_m
    paper = f"{paper_ratio:.2f} ({pn:.3f} / {pd:.3f})"
    if a is None or b is None or b <= 0:
        return ClaimRow(claim, paper, NOT_MEASURED, None,
                        "a mean deviation is missing" if a is None or b is None else "denominator is 0")
    r = a / b
    # "Holds" = an improvement at least as large as the paper's; a smaller one is reported as such.
    holds = r <= paper_ratio
    if holds:
        detail = "improvement at least as large as the paper's"
    elif r < 1:
        detail = f"{label(num)} is better, by less than in the paper"
    else:
        detail = f"{label(num)} is not better than {label(den)}"
    return ClaimRow(claim, paper, f"{r:.2f} ({a:.3f} / {b:.3f})", holds, detail)


def _less_claim(claim: str, paper: str, a: float | None, b: float | None, digits: int,
                names: tuple[str, str], unit: str = "") -> ClaimRow:
    if a is None or b is None:
        absent = " and ".join(n for n, v in zip(names, (a, b)) if v is None)
        return ClaimRow(claim, paper, NOT_MEASURED, None, f"no value for {absent}")
    ours = f"{a:.{digits}f}{unit} vs {b:.{digits}f}{unit}"
    holds = a < b
    return ClaimRow(claim, paper, ours, holds, "" if holds else ("equal" if a == b else "the reverse holds"))


def check_claims(normal: dict[str, Any] | None, glare: dict[str, Any] | None) -> list[ClaimRow]:
    """The paper's claims (issue 7, "reading the results honestly") evaluated on our numbers.

    No thresholds are tuned: an order claim holds when the strict order holds, a ratio claim when
    our ratio is at most the paper's, a "fewer / helps" claim when our number is strictly lower.

    Args:
        normal: parsed ``results.json`` (normal scenario) or None.
        glare: parsed ``results_sun-glare.json`` or None.

    Returns:
        One :class:`ClaimRow` per claim, in the issue's order (missing data: ``holds=None``).
    """
    n: Controllers = dict((normal or {}).get("controllers") or {})
    g: Controllers = dict((glare or {}).get("controllers") or {})
    rows = [
        _order_claim(n, ("nmpc", "att-clf-state", "clf"), "0.011 < 0.085 < 0.150"),
        _order_claim(n, ("att-clf-image", "e2e-clf", "v-e2e"), "0.218 < 0.328 < 0.573"),
        _ratio_claim(n, "att-clf-state", "clf", 0.57),
        _ratio_claim(n, "att-clf-image", "e2e-clf", 0.66),
        _ratio_claim(n, "att-clf-image", "v-e2e", 0.38),
        _less_claim("fewer interventions per episode: att-CLF (image) than V-E2E (normal scenario)",
                    "1.6 vs 4.0 (real car)", _metric(n, "att-clf-image", "interventions_per_episode"),
                    _metric(n, "v-e2e", "interventions_per_episode"), 2, ("att-CLF (image)", "V-E2E")),
        _less_claim("fewer interventions per episode: att-CLF (image) than V-E2E (sun glare)",
                    "1.6 vs 4.0 (real car, all trials)", _metric(g, "att-clf-image", "interventions_per_episode"),
                    _metric(g, "v-e2e", "interventions_per_episode"), 2, ("att-CLF (image)", "V-E2E")),
        _less_claim("uncertainty propagation lowers the mean deviation under sun glare (with UP vs without)",
                    "0.84 m vs 1.29 m (real car)", _metric(g, "att-clf-image+up", "mean_deviation_m"),
                    _metric(g, "att-clf-image", "mean_deviation_m"), 3,
                    ("att-CLF (image) + UP", "att-CLF (image)"), " m"),
    ]
    up_tv = _num(((g.get("att-clf-image+up") or {}).get("smoothness") or {}).get("steering_tv"))
    no_tv = _num(((g.get("att-clf-image") or {}).get("smoothness") or {}).get("steering_tv"))
    rows.append(_less_claim("uncertainty propagation smooths the steering under sun glare (steering TV, with UP vs without)",
                            "qualitative (Fig. 6b)", up_tv, no_tv, 3, ("att-CLF (image) + UP", "att-CLF (image)"),
                            " rad"))
    return rows


def claims_table(rows: list[ClaimRow]) -> Table:
    """The claims check as a :class:`Table`."""
    return Table("Claims of the paper, checked on our simulator",
                 ["Claim", "Paper", "Ours", "Holds", "Remark"],
                 [[r.claim, r.paper, r.ours, r.verdict, r.detail] for r in rows],
                 ["no tuning: strict order / ratio at most the paper's / strictly lower; the paper's "
                  "interventions and glare numbers come from its real car, ours from the simulator"],
                 key="claims", align="lllll")
