"""The paper's claims checked on our numbers, each with a verdict from an interval, corrected for
multiplicity over the claims table.

Every claim is the sign of a statistic of per-episode numbers: "A < B" is ``mean(A) - mean(B) <
0``, "A / B at most the paper's ratio r" is ``mean(A) / mean(B) <= r`` (the ratio's own
interval). Intervals and p-values come from :mod:`attclf.report.stats` (training seeds and
episodes resampled, a variant paired with its base on seeds as well as episodes, and so are the
methods of one seed block, e.g. the image policies that share their seed's perception stage). A claim's
p-value: for an order ``a < b < c`` the largest of its parts' when every part points the claimed
way (all must hold), else the smallest of those pointing against, times their number.

The family is the claims of one table that get a verdict (measured, and backed by at least
:data:`~attclf.report.stats.MIN_SEEDS` training seeds of every learned method in them); their
p-values are Holm-Bonferroni adjusted, and a claim ``holds`` / ``does not hold`` when its
adjusted p-value is below ``1 - LEVEL`` (familywise error at most 5 %), else ``inconclusive``.
With fewer seeds the verdict reads ``"<n> seeds: not a verdict"``; a claim whose numbers are
absent is ``not measured``. Never from two point estimates.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import partial
from itertools import pairwise
from typing import Any

from attclf.methods import label, method
from attclf.report.stats import (
    LEVEL,
    MIN_SEEDS,
    Interval,
    arms,
    difference_interval,
    holm,
    is_trained,
    mean_interval,
    not_a_verdict,
    ratio_interval,
)
from attclf.report.tables import MISSING, NOT_MEASURED, Controllers, Table

HOLDS, DOES_NOT_HOLD, INCONCLUSIVE = "holds", "does not hold", "inconclusive"
ALPHA = 1 - LEVEL


@dataclass(frozen=True)
class ClaimRow:
    """One claim of the paper checked on our numbers.

    Attributes:
        claim: the claim in words.
        paper: the paper's numbers.
        ours: our numbers: the means (or the ratio) with their intervals (or :data:`NOT_MEASURED`).
        verdict: ``holds``, ``does not hold``, ``inconclusive``, ``"<n> seeds: not a verdict"`` or
            ``not measured``.
        detail: the paired statistic(s) with their intervals, or why the claim is not measured.
        p: the claim's p-value before the correction (None when not measured).
        p_holm: its Holm-adjusted p-value within the family (None outside the family).
        seeds: the fewest training seeds of a learned method in the claim (None without one).
        direction: ``holds`` or ``does not hold``: where the point estimates point.
    """

    claim: str
    paper: str
    ours: str
    verdict: str
    detail: str = ""
    p: float | None = None
    p_holm: float | None = None
    seeds: int | None = None
    direction: str = ""

    @property
    def holds(self) -> bool | None:
        """True / False when the (corrected) interval decides, None otherwise."""
        return {HOLDS: True, DOES_NOT_HOLD: False}.get(self.verdict)

    @property
    def in_family(self) -> bool:
        """Whether the claim gets a verdict (and so is one of the family Holm corrects over)."""
        return self.p is not None and (self.seeds is None or self.seeds >= MIN_SEEDS)


def seeds_text(d: Interval) -> str:
    seeds = f"{d.seeds} seed{'' if d.seeds == 1 else 's'}"
    how = (f"paired on seeds (shared {d.block}) and episodes" if d.block else
           "paired on seeds and episodes" if d.paired_seeds else "paired episodes, seeds drawn per method")
    return f"{seeds} × {d.episodes} episodes, {how}"


def measured(claim: str, paper: str, ours: str, detail: str, parts: list[tuple[Interval, float]],
              names: tuple[str, ...]) -> ClaimRow:
    """A measured claim from its parts ``(interval, null)`` (the claim: each statistic < its null)."""
    against = [d.p_value(null) for d, null in parts if d.mean >= null]
    if against:
        p, direction = min(1.0, len(against) * min(against)), DOES_NOT_HOLD
    else:
        p, direction = max(d.p_value(null) for d, null in parts), HOLDS
    seeds = min(d.seeds for d, _ in parts) if any(is_trained(n) for n in names) else None
    return ClaimRow(claim, paper, ours, INCONCLUSIVE, detail, p, None, seeds, direction)


BlockOf = Callable[[str], str]


def _less(claim: str, paper: str, ctrls: Controllers, names: tuple[str, ...], key: str = "mean_abs_d",
          digits: int = 3, unit: str = "", block_of: BlockOf | None = None) -> ClaimRow:
    """``names[0] < names[1] < ...`` in the per-episode ``key`` (``block_of``: the seed block of a
    method, :func:`attclf.report.stats.arms`)."""
    try:
        arm = dict(zip(names, arms(ctrls, names, key, label, block_of)))
        parts = [(difference_interval(arm[a], arm[b]), 0.0) for a, b in pairwise(names)]
    except ValueError as exc:
        return ClaimRow(claim, paper, NOT_MEASURED, NOT_MEASURED, str(exc))
    ours = "; ".join(f"{label(n)} {mean_interval(arm[n]).text(digits)}{unit}" for n in names)
    detail = "; ".join(f"{label(a)} − {label(b)}: {d.text(digits)} ({seeds_text(d)})"
                       for (a, b), (d, _) in zip(pairwise(names), parts))
    return measured(claim, paper, ours, detail, parts, names)


def ratio_claim(claim: str, paper: str, ctrls: Controllers, names: tuple[str, str], key: str, bound: float,
                against: str, name_of: Callable[[str], str] = label, block_of: BlockOf | None = None,
                unit: str = "") -> ClaimRow:
    """The claim ``mean(key of names[0]) / mean(key of names[1]) <= bound`` with the interval of
    the ratio; ``against`` names the bound in the detail, ``unit`` follows the two means."""
    num, den = names
    try:
        a, b = arms(ctrls, names, key, name_of, block_of)
        r = ratio_interval(a, b)
    except ValueError as exc:
        return ClaimRow(claim, paper, NOT_MEASURED, NOT_MEASURED, str(exc))
    ours = f"{r.text(2)} ({a.X.mean():.3f} / {b.X.mean():.3f}{unit})"
    detail = f"{name_of(num)} / {name_of(den)}: {r.text(3)} against {against} ({seeds_text(r)})"
    return measured(claim, paper, ours, detail, [(r, bound)], names)


def _ratio(ctrls: Controllers, num: str, den: str, paper_ratio: float, block_of: BlockOf | None = None) -> ClaimRow:
    """``mean(num) / mean(den) <= paper_ratio``: an improvement at least as large as the paper's."""
    claim = f"mean deviation ratio {label(num)} / {label(den)} at most the paper's"
    pn, pd = method(num).paper_mean_deviation_m, method(den).paper_mean_deviation_m
    paper = f"{paper_ratio:.2f} ({pn:.3f} / {pd:.3f})"
    return ratio_claim(claim, paper, ctrls, (num, den), "mean_abs_d", paper_ratio, f"the paper's {paper_ratio:g}",
                       block_of=block_of)


def decide(rows: list[ClaimRow]) -> list[ClaimRow]:
    """The verdicts of a claims table: Holm-Bonferroni over the rows in the family
    (:attr:`ClaimRow.in_family`), ``"<n> seeds: not a verdict"`` for measured rows with too few
    seeds; ``not measured`` rows unchanged."""
    family = [i for i, r in enumerate(rows) if r.in_family]
    adjusted = dict(zip(family, holm([rows[i].p for i in family])))  # type: ignore[misc]
    out = []
    for i, r in enumerate(rows):
        if i in adjusted:
            out.append(replace(r, p_holm=adjusted[i], verdict=r.direction if adjusted[i] < ALPHA else INCONCLUSIVE))
        elif r.p is not None and r.seeds is not None:
            out.append(replace(r, verdict=not_a_verdict(r.seeds)))
        else:
            out.append(r)
    return out


def check_claims(normal: dict[str, Any] | None, glare: dict[str, Any] | None,
                 block_of: BlockOf | None = None) -> list[ClaimRow]:
    """The paper's claims evaluated on our numbers, with Holm-corrected verdicts.

    Args:
        normal: parsed ``results.json`` (normal scenario) or None.
        glare: parsed ``results_sun-glare.json`` or None.
        block_of: the seed block of a method (``""`` for none), e.g.
            :meth:`attclf.report.run_folder.RunFolder.seed_block`; None: no blocks.

    Returns:
        One :class:`ClaimRow` per claim, in the order of the paper's sections.
    """
    n: Controllers = dict((normal or {}).get("controllers") or {})
    g: Controllers = dict((glare or {}).get("controllers") or {})
    less, ratio = partial(_less, block_of=block_of), partial(_ratio, block_of=block_of)
    return decide([
        less("mean deviation: NMPC < att-CLF (state) < CLF", "0.011 < 0.085 < 0.150", n,
             ("nmpc", "att-clf-state", "clf")),
        less("mean deviation: att-CLF (image) < E2E-CLF < V-E2E", "0.218 < 0.328 < 0.573", n,
             ("att-clf-image", "e2e-clf", "v-e2e")),
        less("learned attention adds to a learned reference: att-CLF (image) < E2E-CLF + learned u_ref "
             "(fixed gains)", "not in the paper (our ablation)", n, ("att-clf-image", "e2e-clf-uref")),
        ratio(n, "att-clf-state", "clf", 0.57),
        ratio(n, "att-clf-image", "e2e-clf", 0.66),
        ratio(n, "att-clf-image", "v-e2e", 0.38),
        less("fewer interventions per episode: att-CLF (image) than V-E2E (normal scenario)",
             "1.6 vs 4.0 (real car)", n, ("att-clf-image", "v-e2e"), "interventions", 2),
        less("fewer interventions per episode: att-CLF (image) than V-E2E (sun glare)",
             "1.6 vs 4.0 (real car, all trials)", g, ("att-clf-image", "v-e2e"), "interventions", 2),
        less("uncertainty propagation lowers the mean deviation under sun glare (with UP vs without)",
             "0.84 m vs 1.29 m (real car)", g, ("att-clf-image+up", "att-clf-image"), unit=" m"),
        less("uncertainty propagation smooths the steering under sun glare (steering TV, with UP vs without)",
             "qualitative (Fig. 6b)", g, ("att-clf-image+up", "att-clf-image"), "smoothness.steering_tv",
             unit=" rad"),
    ])


def _p_text(p: float | None) -> str:
    return MISSING if p is None else "< 0.001" if p < 0.001 else f"{p:.3f}"


def family_line(rows: list[ClaimRow]) -> str:
    """One sentence: the family the verdicts are corrected over, and how."""
    k = sum(r.in_family for r in rows)
    few = [r for r in rows if r.p is not None and not r.in_family]
    line = (f"multiplicity: the family is the {k} claim(s) of this table with a verdict; their p-values are "
            f"Holm-Bonferroni adjusted (p (Holm)) and a verdict needs adjusted p < {ALPHA:.2f}, so the chance of "
            f"any false verdict in the table is at most {100 * ALPHA:.0f} %")
    if few:
        line += (f"; {len(few)} measured claim(s) rest on fewer than {MIN_SEEDS} training seeds of a learned "
                 "method: no verdict, the spread between trainings is not measured")
    return line


def claims_table(rows: list[ClaimRow], extra_notes: list[str] | None = None) -> Table:
    """The claims check as a :class:`Table`; ``extra_notes`` go below the standard notes."""
    pct = f"{100 * LEVEL:.0f} %"
    return Table("Claims of the paper, checked on our simulator",
                 ["Claim", "Paper", "Ours", "Verdict", "p (Holm)", "Paired statistic"],
                 [[r.claim, r.paper, r.ours, r.verdict, _p_text(r.p_holm), r.detail] for r in rows],
                 [f"ours: mean [{pct} interval] over training seeds and held-out episodes (a ratio: the ratio "
                  f"[{pct} interval of the ratio]); intervals are not adjusted for multiplicity, the verdicts are",
                  "intervals: training seeds and episodes resampled (a variant with its base, and the methods of "
                  "one seed block, on the same seeds and episodes, other methods on the same episodes), "
                  "small-sample t correction (docs/report.md)",
                  family_line(rows),
                  "the paper's interventions and glare numbers come from its real car, ours from the simulator",
                  *(extra_notes or [])],
                 key="claims", align="llllrl")
