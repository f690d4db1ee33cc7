"""The report's table type: a titled grid of already formatted strings, rendered to Markdown,
plain text (the terminal) or HTML from that one source, so the three never disagree; and the
number formats every table uses.
"""

from __future__ import annotations

import html
import math
import statistics
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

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
