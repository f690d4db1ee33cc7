"""The obstacle suite in the report: its table and its claims (beyond the paper; docs/obstacles.md).

Both read ``results_obstacles.json`` (``attclf evaluate --scenario obstacles``: one record per
episode with ``collisions``, ``min_clearance``, ``interventions``, ``mean_abs_d_away`` and
``obstacles_passed``) and, for the lane-keeping reference, ``obstacle_reference.json``: the same
controllers' ``mean_abs_d_away`` on the same episodes with no obstacle on the road, counted over
the steps the obstacle suite would count as away from them
(:func:`attclf.experiments.obstacle_tracks.reference_results`).

Intervals are those of Table 1 (:mod:`attclf.report.stats`): training seeds and episodes
resampled, the same episodes for every method; the classical rows (``nmpc``, ``clf``,
``cbf-clf``) have no training and so no seed level (episodes only). A per-episode number is
averaged over the episodes that have it: ``mean_abs_d_away`` over the episodes with at least one
step away from the obstacles (the summary's ``mean_deviation_away_m`` pools steps instead), the
passed rate is each episode's ``obstacles_passed`` over the suite's obstacles per road.

The claims are checked like the paper's (:func:`attclf.report.claims.decide`: Holm over the
claims with a verdict, ``"<n> seeds: not a verdict"`` below 3 training seeds, ``not measured``
where a row is absent), as their own family.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from attclf.evaluation.metrics import AWAY_M
from attclf.methods import label, observation, split_seed
from attclf.report.claims import ClaimRow, claims_table, decide, measured, ratio_claim, seeds_text
from attclf.report.stats import (
    LEVEL,
    arms,
    difference_interval,
    mean_interval,
    seed_variants,
)
from attclf.report.tables import MISSING, NOT_MEASURED, Controllers, Table, fmt, fmt_ms, number

#: The obstacle suite's rows in the order of the table: the expert, lane keeping alone, the
#: classical barrier, then the learned ones and the image barrier policy's oracle probe (the same
#: network with the true state and obstacles in its QP: what its perception costs).
OBSTACLE_NAMES = ("nmpc", "clf", "cbf-clf", "att-clf-cbf-state", "v-e2e", "att-clf-cbf-image",
                  "att-clf-cbf-image+oracle")
#: Claims about lane keeping away from obstacles allow this much over the lane-keeping reference.
LANE_KEEPING_TOLERANCE = 1.10
#: The lane-keeping reference of the claims: lane keeping alone on the roads without obstacles.
REFERENCE = "clf"

BlockOf = Callable[[str], str]
# (per-episode key, digits, column header)
_COLUMNS = (("collisions", 2, "Collisions / ep."), ("min_clearance", 3, "Mean min. clearance [m]"),
            ("interventions", 2, "Interv. / ep."), ("mean_abs_d_away", 3, "Mean |d| away [m]"),
            ("passed", 2, "Passed (of the obstacles)"))


def obstacle_controllers(results: dict[str, Any] | None) -> Controllers:
    """The controllers of an obstacle-suite results file, each episode row given ``passed``:
    its ``obstacles_passed`` over the suite's obstacles per road (``suite.obstacles.count``)."""
    count = number((((results or {}).get("suite") or {}).get("obstacles") or {}).get("count"))
    out: Controllers = {}
    for name, c in ((results or {}).get("controllers") or {}).items():
        if not isinstance(c, dict):
            continue
        eps = [dict(ep, passed=ep["obstacles_passed"] / count)
               if isinstance(ep, dict) and count and number(ep.get("obstacles_passed")) is not None else ep
               for ep in c.get("episodes") or []]
        out[name] = {**c, "episodes": eps}
    return out


def _ordered(ctrls: Controllers) -> list[str]:
    names = [n for n in OBSTACLE_NAMES if n in ctrls]
    return names + [n for n in ctrls if n not in OBSTACLE_NAMES and split_seed(n)[1] == 0]


def _cell(ctrls: Controllers, name: str, key: str, digits: int, block_of: BlockOf | None) -> tuple[str, str]:
    """``(mean [interval], seeds x episodes)`` of method ``name``'s per-episode ``key``."""
    try:
        ci = mean_interval(arms(ctrls, (name,), key, label, block_of)[0])
    except ValueError:
        return MISSING, MISSING
    return ci.text(digits), f"{ci.seeds} × {ci.episodes}"


def _smallest(ctrls: Controllers, name: str) -> str:
    vals = [x for c in seed_variants(ctrls, name) for ep in c.get("episodes") or []
            if isinstance(ep, dict) and (x := number(ep.get("min_clearance"))) is not None]
    return fmt(min(vals)) if vals else MISSING


def obstacle_table(results: dict[str, Any] | None, reference: dict[str, Any] | None = None,
                   block_of: BlockOf | None = None) -> Table | None:
    """The obstacle table: per method collisions, clearance, interventions, ``|d|`` away from
    obstacles, passed rate (each ``mean [interval]`` over training seeds and episodes), the
    median step time; the lane-keeping reference rows below. None without obstacle-suite results.

    Args:
        results: parsed ``results_obstacles.json``.
        reference: parsed ``obstacle_reference.json`` (or None: no reference rows).
        block_of: the seed block of a method (:meth:`attclf.report.run_folder.RunFolder.seed_block`).
    """
    ctrls = obstacle_controllers(results)
    if not ctrls:
        return None
    rows = []
    for name in _ordered(ctrls):
        cells = [_cell(ctrls, name, key, digits, block_of) for key, digits, _ in _COLUMNS]
        first = ctrls[name]
        rows.append([label(name), str(first.get("observation") or MISSING).capitalize(), cells[0][0],
                     _smallest(ctrls, name), *(c[0] for c in cells[1:]), fmt_ms(first.get("inference_ms_median")),
                     cells[0][1]])
    ref = dict((reference or {}).get("controllers") or {})
    for name, c in ref.items():
        cell, n = _cell(ref, name, "mean_abs_d_away", 3, None)
        obs = (c if isinstance(c, dict) else {}).get("observation") or observation(name) or MISSING
        rows.append([f"{label(name)} without obstacles (reference)", str(obs).capitalize(),
                     MISSING, MISSING, MISSING, MISSING, cell, MISSING, MISSING, n])
    suite = (results or {}).get("suite") or {}
    pct = f"{100 * LEVEL:.0f} %"
    notes = [f"suite {suite.get('name', '?')}, scenario {suite.get('scenario', '?')}: {suite.get('episodes', '?')} "
             f"episodes of at most {suite.get('steps', '?')} steps from seed {suite.get('seed', '?')}, "
             f"{(suite.get('obstacles') or {}).get('count', '?')} obstacles per road; a collision ends the episode",
             f"each cell: mean [{pct} interval] over training seeds and episodes (docs/report.md); the classical rows "
             "(NMPC, CLF, CBF-CLF-QP) have no training: episodes only; seeds × ep. = those behind the collisions",
             "min. clearance = footprint to the nearest obstacle box [m]: smallest over the episodes, then the "
             "episodes' minima averaged; passed = obstacles whose front end the car's rear passed by the end "
             "(a car that stops behind an obstacle never collides)",
             f"|d| away = mean |d| over the steps more than {AWAY_M:g} m along the road from every obstacle, averaged over "
             "the episodes with such steps; an episode that ends at a collision has few, mostly its start",
             "reference rows: the same controller and episodes without obstacles, |d| over the steps the "
             "obstacle suite counts as away from where its obstacles would stand",
             "step median = the controller's per-step time (first training seed), on the machine the suite ran on"]
    return Table("Obstacles: collisions, clearance and lane keeping away from obstacles",
                 ["Method", "Obs.", *(h for _, _, h in _COLUMNS[:1]), "Min. clearance [m]",
                  *(h for _, _, h in _COLUMNS[1:]), "Step median [ms]", "Seeds × ep."],
                 rows, notes, key="obstacles", align="llrrrrrrrr")


# ---------------------------------------------------------------------------- claims


def _less(claim: str, ctrls: Controllers, a: str, b: str, key: str, digits: int,
          block_of: BlockOf | None) -> ClaimRow:
    """``mean(a) < mean(b)`` in the per-episode ``key``, paired on episodes (and seeds where shared)."""
    paper = "beyond the paper"
    try:
        arm_a, arm_b = arms(ctrls, (a, b), key, label, block_of)
        d = difference_interval(arm_a, arm_b)
    except ValueError as exc:
        return ClaimRow(claim, paper, NOT_MEASURED, NOT_MEASURED, str(exc))
    ours = f"{label(a)} {mean_interval(arm_a).text(digits)}; {label(b)} {mean_interval(arm_b).text(digits)}"
    detail = f"{label(a)} − {label(b)}: {d.text(digits)} ({seeds_text(d)})"
    return measured(claim, paper, ours, detail, [(d, 0.0)], (a, b))


def _costs_little(ctrls: Controllers, reference: Controllers, name: str, block_of: BlockOf | None) -> ClaimRow:
    """``mean |d| away (name) / mean |d| away (the reference without obstacles) <= tolerance``."""
    tol = LANE_KEEPING_TOLERANCE
    claim = (f"the barrier costs little lane keeping: mean |d| away from obstacles, {label(name)} / "
             f"{label(REFERENCE)} without obstacles at most {tol:.2f}")
    paper = f"not in the paper (target: within {100 * (tol - 1):.0f} % of CLF without obstacles)"
    if REFERENCE not in reference:
        return ClaimRow(claim, paper, NOT_MEASURED, NOT_MEASURED,
                        f"no lane-keeping reference ({label(REFERENCE)} without obstacles)")
    # The reference keeps its own name (no training: no seed level); the obstacle suite's row of
    # the same name is left out of this comparison.
    merged = {n: c for n, c in ctrls.items() if split_seed(n)[0] != REFERENCE} | {REFERENCE: reference[REFERENCE]}

    def name_of(n: str) -> str:
        return f"{label(n)} without obstacles" if n == REFERENCE else label(n)

    return ratio_claim(claim, paper, merged, (name, REFERENCE), "mean_abs_d_away", tol, f"{tol:g}", name_of, block_of,
                       unit=" m")


def obstacle_claims(results: dict[str, Any] | None, reference: dict[str, Any] | None = None,
                    block_of: BlockOf | None = None) -> list[ClaimRow]:
    """The obstacle claims with their verdicts (their own Holm family).

    Args:
        results: parsed ``results_obstacles.json`` or None (every claim not measured).
        reference: parsed ``obstacle_reference.json`` or None (the lane-keeping claims not measured).
        block_of: the seed block of a method, as for :func:`attclf.report.claims.check_claims`.
    """
    ctrls = obstacle_controllers(results)
    ref: Controllers = dict((reference or {}).get("controllers") or {})
    return decide([
        _less("fewer collisions per episode: att-CLF + CBF (image) than V-E2E (both imitating the obstacle data)",
              ctrls, "att-clf-cbf-image", "v-e2e", "collisions", 2, block_of),
        _less("the barrier prevents collisions: CBF-CLF-QP fewer per episode than CLF (lane keeping alone)",
              ctrls, "cbf-clf", "clf", "collisions", 2, block_of),
        _costs_little(ctrls, ref, "cbf-clf", block_of),
        _costs_little(ctrls, ref, "nmpc", block_of),
        _costs_little(ctrls, ref, "att-clf-cbf-image", block_of),
    ])


def obstacle_claims_table(rows: list[ClaimRow]) -> Table:
    """The obstacle claims as a table (the layout of :func:`attclf.report.claims.claims_table`)."""
    table = claims_table(rows, ["obstacle suite (results_obstacles.json); the lane-keeping reference is CLF on "
                                "the same episodes without obstacles (obstacle_reference.json); |d| away is "
                                "each episode's mean over its steps away from obstacles, on the episodes "
                                "both rows have such steps"])
    table.title, table.key = "Claims beyond the paper: obstacles", "claims-obstacles"
    table.notes = [n for n in table.notes if "real car" not in n]  # the paper's numbers are not in these
    return table
