"""The paper's claims checked on our numbers, each with a verdict from a confidence interval.

Every claim is a sign of a paired difference: "A < B" is ``mean(A) - mean(B) < 0``, "A / B at
most the paper's ratio r" is ``mean(A) - r mean(B) <= 0``. The verdict comes from the paired
bootstrap interval of that difference over episodes and training seeds
(:mod:`attclf.report.stats`): ``holds`` when the interval is below 0, ``does not hold`` when it
is above, ``inconclusive`` when it contains 0; never from two point estimates. A claim whose
numbers are absent is ``not measured``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any

from attclf.methods import label, method
from attclf.report.stats import (
    LEVEL,
    Interval,
    Verdict,
    bootstrap_difference,
    bootstrap_mean,
    combine,
    episode_values,
    paired_matrices,
    verdict,
)
from attclf.report.table import NOT_MEASURED, Controllers, Table

HOLDS, DOES_NOT_HOLD, INCONCLUSIVE = "holds", "does not hold", "inconclusive"


@dataclass(frozen=True)
class ClaimRow:
    """One claim of the paper checked on our numbers.

    Attributes:
        claim: the claim in words.
        paper: the paper's numbers.
        ours: our numbers: the means with their intervals (or :data:`NOT_MEASURED`).
        verdict: ``holds``, ``does not hold``, ``inconclusive`` or ``not measured``.
        detail: the paired difference(s) with their intervals, or why the claim is not measured.
    """

    claim: str
    paper: str
    ours: str
    verdict: str
    detail: str = ""

    @property
    def holds(self) -> bool | None:
        """True / False when the interval decides, None when inconclusive or not measured."""
        return {HOLDS: True, DOES_NOT_HOLD: False}.get(self.verdict)


def _missing(claim: str, paper: str, ctrls: Controllers, names: tuple[str, ...], key: str) -> ClaimRow | None:
    absent = [label(n) for n in names if not episode_values(ctrls, n, key)]
    if absent:
        return ClaimRow(claim, paper, NOT_MEASURED, NOT_MEASURED, f"no per-episode {key} for {', '.join(absent)}")
    return None


def _pair(ctrls: Controllers, a: str, b: str, key: str, scale: float = 1.0) -> tuple[Interval, Interval, Interval]:
    A, B = paired_matrices(episode_values(ctrls, a, key), episode_values(ctrls, b, key))
    if A.shape[1] == 0:
        raise ValueError(f"{label(a)} and {label(b)} share no episode")
    return bootstrap_mean(A), bootstrap_mean(B), bootstrap_difference(A, B, scale)


def _diff_text(a: str, b: str, d: Interval, scale: float = 1.0, digits: int = 3) -> str:
    rhs = label(b) if scale == 1.0 else f"{scale:g} × {label(b)}"
    return (f"{label(a)} − {rhs}: {d.text(digits)} ({d.seeds} seed(s) × {d.episodes} paired episodes)")


def _less(claim: str, paper: str, ctrls: Controllers, names: tuple[str, ...], key: str = "mean_abs_d",
          digits: int = 3, unit: str = "") -> ClaimRow:
    """``names[0] < names[1] < ...`` in the per-episode ``key``."""
    if (row := _missing(claim, paper, ctrls, names, key)) is not None:
        return row
    parts: list[tuple[Verdict, str]] = []
    means: dict[str, Interval] = {}
    for a, b in itertools.pairwise(names):
        try:
            ma, mb, d = _pair(ctrls, a, b, key)
        except ValueError as exc:
            return ClaimRow(claim, paper, NOT_MEASURED, NOT_MEASURED, str(exc))
        means.setdefault(a, ma)
        means[b] = mb
        parts.append((verdict(d), _diff_text(a, b, d, digits=digits)))
    ours = "; ".join(f"{label(n)} {m.text(digits)}{unit}" for n, m in means.items())
    return ClaimRow(claim, paper, ours, combine([v for v, _ in parts]), "; ".join(t for _, t in parts))


def _ratio(ctrls: Controllers, num: str, den: str, paper_ratio: float) -> ClaimRow:
    """``mean(num) / mean(den) <= paper_ratio``: an improvement at least as large as the paper's."""
    claim = f"mean deviation ratio {label(num)} / {label(den)} at most the paper's"
    pn, pd = method(num).paper_mean_deviation_m, method(den).paper_mean_deviation_m
    paper = f"{paper_ratio:.2f} ({pn:.3f} / {pd:.3f})"
    if (row := _missing(claim, paper, ctrls, (num, den), "mean_abs_d")) is not None:
        return row
    try:
        ma, mb, d = _pair(ctrls, num, den, "mean_abs_d", scale=paper_ratio)
    except ValueError as exc:
        return ClaimRow(claim, paper, NOT_MEASURED, NOT_MEASURED, str(exc))
    ours = (f"{ma.mean / mb.mean:.2f} ({ma.mean:.3f} / {mb.mean:.3f})" if mb.mean > 0
            else f"{ma.mean:.3f} / {mb.mean:.3f}")
    return ClaimRow(claim, paper, ours, verdict(d), _diff_text(num, den, d, scale=paper_ratio))


def check_claims(normal: dict[str, Any] | None, glare: dict[str, Any] | None) -> list[ClaimRow]:
    """The paper's claims evaluated on our numbers, with verdicts from paired bootstrap intervals.

    Args:
        normal: parsed ``results.json`` (normal scenario) or None.
        glare: parsed ``results_sun-glare.json`` or None.

    Returns:
        One :class:`ClaimRow` per claim, in the order of the paper's sections.
    """
    n: Controllers = dict((normal or {}).get("controllers") or {})
    g: Controllers = dict((glare or {}).get("controllers") or {})
    return [
        _less("mean deviation: NMPC < att-CLF (state) < CLF", "0.011 < 0.085 < 0.150", n,
              ("nmpc", "att-clf-state", "clf")),
        _less("mean deviation: att-CLF (image) < E2E-CLF < V-E2E", "0.218 < 0.328 < 0.573", n,
              ("att-clf-image", "e2e-clf", "v-e2e")),
        _less("learned attention adds to a learned reference: att-CLF (image) < E2E-CLF + learned u_ref "
              "(fixed gains)", "not in the paper (our ablation)", n, ("att-clf-image", "e2e-clf-uref")),
        _ratio(n, "att-clf-state", "clf", 0.57),
        _ratio(n, "att-clf-image", "e2e-clf", 0.66),
        _ratio(n, "att-clf-image", "v-e2e", 0.38),
        _less("fewer interventions per episode: att-CLF (image) than V-E2E (normal scenario)",
              "1.6 vs 4.0 (real car)", n, ("att-clf-image", "v-e2e"), "interventions", 2),
        _less("fewer interventions per episode: att-CLF (image) than V-E2E (sun glare)",
              "1.6 vs 4.0 (real car, all trials)", g, ("att-clf-image", "v-e2e"), "interventions", 2),
        _less("uncertainty propagation lowers the mean deviation under sun glare (with UP vs without)",
              "0.84 m vs 1.29 m (real car)", g, ("att-clf-image+up", "att-clf-image"), unit=" m"),
        _less("uncertainty propagation smooths the steering under sun glare (steering TV, with UP vs without)",
              "qualitative (Fig. 6b)", g, ("att-clf-image+up", "att-clf-image"), "smoothness.steering_tv",
              unit=" rad"),
    ]


def claims_table(rows: list[ClaimRow]) -> Table:
    """The claims check as a :class:`Table`."""
    pct = f"{100 * LEVEL:.0f} %"
    return Table("Claims of the paper, checked on our simulator",
                 ["Claim", "Paper", "Ours", "Verdict", "Paired difference"],
                 [[r.claim, r.paper, r.ours, r.verdict, r.detail] for r in rows],
                 [f"ours: mean [{pct} interval] over training seeds and held-out episodes; the verdict is read "
                  f"from the {pct} paired bootstrap interval of the difference (episodes resampled jointly, "
                  "seeds per method): holds = all below 0, does not hold = all above 0, inconclusive = contains 0",
                  "the paper's interventions and glare numbers come from its real car, ours from the simulator"],
                 key="claims", align="lllll")
