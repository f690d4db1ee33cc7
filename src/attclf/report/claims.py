"""The paper's claims checked on our numbers: one :class:`ClaimRow` per claim."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from attclf.report.paper import METHOD_BY_NAME, label
from attclf.report.table import NOT_MEASURED, Controllers, Table, number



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
    return number((ctrls.get(name) or {}).get(key))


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
    """The paper's claims evaluated on our numbers.

    No thresholds are tuned: an order claim holds when the strict order holds, a ratio claim when
    our ratio is at most the paper's, a "fewer / helps" claim when our number is strictly lower.

    Args:
        normal: parsed ``results.json`` (normal scenario) or None.
        glare: parsed ``results_sun-glare.json`` or None.

    Returns:
        One :class:`ClaimRow` per claim, in the order of the paper's sections (missing data: ``holds=None``).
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
    up_tv = number(((g.get("att-clf-image+up") or {}).get("smoothness") or {}).get("steering_tv"))
    no_tv = number(((g.get("att-clf-image") or {}).get("smoothness") or {}).get("steering_tv"))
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
