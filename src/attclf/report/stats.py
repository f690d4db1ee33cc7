"""Intervals over training seeds and held-out episodes, their p-values and the three-way verdict.

The data of one method (an *arm*) is a matrix ``X (S, E)``: one row per training seed (its
controllers ``m``, ``m@1``, ... in results.json; one row for a method without training), one
column per held-out episode of the suite. Every method drives the same episode seeds, so the
columns of two arms are the same episodes.

The scheme (a two-level bootstrap; docs/report.md, "The statistics"):

* **Seed level** (the upper level): the training seeds of an arm are resampled with
  replacement, ``S`` draws, each drawn seed keeping all its episodes. Two arms that share a
  checkpoint (a variant ``+up``, ``+upN``, ``+oracle`` and its base: same base name by
  :func:`attclf.methods.split_name`, a learned kind by ``policy_kind``, and no
  contradicting ``checkpoint_sha256`` in results.json) form one *seed group*: they are resampled
  with the same draw of seed indices, on the seed indices both ran. Arms that do not share a
  checkpoint (different networks) are separate groups, drawn independently, unless they are in
  one *seed block*: arms whose rows at seed index ``k`` share that seed's upstream training by
  design (the perception stage every image policy of seed ``k`` starts from, ``attclf reproduce
  --perception pretrained``). A seed group is the arms linked by a shared checkpoint or a shared
  block (transitively), resampled like a checkpoint group: one draw of seed indices, on the seed
  indices all of them ran (a blocked design; docs/report.md). An arm without training
  (``nmpc``, ``clf``) or with one seed has no seed level.
* **Episode level**: the episodes are resampled with replacement, ``E`` draws, with the *same*
  episode indices for every arm and every seed (the pairing: an easy or a hard episode is easy
  or hard for everyone).
* The statistic (a mean, ``mean(A) - s mean(B)``, or ``log(mean(A) / mean(B))`` for a ratio:
  the ratio itself is bootstrapped) is recomputed on ``n_boot`` draws of each level; the
  variance of the seed-level draws of group ``g`` is ``W_g``, that of the episode-level draws
  ``W_e``.
* **Small-sample correction**: resampling ``S`` seeds underestimates their variance by
  ``(S - 1) / S`` and, with 3 seeds, its percentile interval is far too short (the t quantile
  with 2 degrees of freedom is 4.30, the normal one 1.96). So the interval is
  ``T ± t_{ν, (1+level)/2} sqrt(V)`` with ``V = Σ_g c_g + c_e``: ``c_g = max(S_g/(S_g-1) W_g -
  I_g, 0)`` the seed component of group g, ``I_g`` the seed-by-episode interaction that the seed
  means and the episode means both carry (counted once, in ``c_e``: ``I_g = MSE_g / (S_g E)``,
  ``MSE_g`` the two-way residual mean square of the group's matrix, linearised for a ratio) and
  ``c_e = E/(E-1) W_e``; ``ν`` the Welch-Satterthwaite degrees of freedom of those components
  (``S_g - 1`` each, ``E - 1`` for the episodes). With seeds dominating this is the t interval
  over seed means; with episodes dominating, the interval over episodes.
* **Why not both levels at once**: drawing seeds and then episodes within each drawn seed counts
  the episode noise twice (a seed's mean already carries it) and keeps the seed level's
  ``(S-1)/S`` and normal-quantile shortfall; with 3 seeds it covers ~75 % at a nominal 95 %
  (tests/report/test_stats.py measures both).

The p-value of a null value ``θ0`` is ``2 P(t_ν > |T - θ0| / sqrt(V))`` (the interval inverted:
``p < 1 - level`` exactly when the interval excludes ``θ0``); :func:`holm` adjusts a family of them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np
from scipy import stats as sps

from attclf.methods import policy_kind, split_name, split_seed

Verdict = Literal["holds", "does not hold", "inconclusive"]
N_BOOT = 4000
LEVEL = 0.95
SEED = 0  # the bootstrap's own seed: a report is the same every time it is written
MIN_SEEDS = 3  # a claim about learned methods needs this many training seeds for a verdict


@dataclass(frozen=True)
class Arm:
    """One method's per-episode numbers.

    Attributes:
        X: ``(S, E)``, row i = training seed ``seeds[i]``, columns = the suite's episodes.
        seeds: the training seed indices of the rows (``k`` of ``name@k``).
        trained: a learned method (its rows are separate trainings); False for nmpc and clf,
            whose single row has no seed level.
        checkpoint: arms with the same non-empty ``checkpoint`` drive the same network at the
            same seed index (a variant and its base).
        block: arms with the same non-empty ``block`` share the upstream training of each seed
            index (its name says what they share, e.g. ``perception stage``); resampled on seeds
            together like a checkpoint group.
    """

    X: np.ndarray
    seeds: tuple[int, ...] = (0,)
    trained: bool = True
    checkpoint: str = ""
    block: str = ""

    def __post_init__(self) -> None:
        X = np.asarray(self.X, dtype=np.float64)
        if X.ndim != 2 or X.size == 0 or X.shape[0] != len(self.seeds):
            raise ValueError(f"Arm needs a non-empty (seeds, episodes) matrix with one row per seed index, "
                             f"got shape {X.shape} for seeds {self.seeds}")
        object.__setattr__(self, "X", X)

    @property
    def links(self) -> set[str]:
        """What this arm shares with others at each seed index: its checkpoint and its block."""
        return {f"{what}:{v}" for what, v in (("checkpoint", self.checkpoint), ("block", self.block)) if v}

    def rows(self, seeds: tuple[int, ...]) -> np.ndarray:
        """The rows of the given seed indices, ``(len(seeds), E)``."""
        return self.X[[self.seeds.index(k) for k in seeds]]


@dataclass(frozen=True)
class Interval:
    """A point estimate with its interval.

    Attributes:
        mean: the statistic on the data (a ratio for :func:`ratio_interval`).
        lo, hi: the ``level`` interval.
        seeds: training seeds behind it (the smallest count among the trained arms; 1 without any).
        episodes: episodes behind it (paired ones for two arms).
        se: standard error of the statistic (of its log for a ratio).
        df: degrees of freedom of the t quantile.
        log: the interval was built on the log scale (a ratio).
        paired_seeds: the arms share checkpoints or a seed block and were resampled with the same seeds.
        block: the seed block(s) that paired arms of different checkpoints (``""`` when only a
            shared checkpoint did, or nothing was paired).
    """

    mean: float
    lo: float
    hi: float
    seeds: int
    episodes: int
    se: float = 0.0
    df: float = math.inf
    log: bool = False
    paired_seeds: bool = False
    block: str = ""

    def text(self, digits: int = 3) -> str:
        return f"{self.mean:.{digits}f} [{self.lo:.{digits}f}, {self.hi:.{digits}f}]"

    def p_value(self, null: float = 0.0) -> float:
        """Two-sided p-value of "the statistic equals ``null``" (the interval inverted)."""
        est, ref = (math.log(self.mean), math.log(null)) if self.log else (self.mean, null)
        if self.se == 0.0:
            return 1.0 if est == ref else 0.0
        return float(2 * sps.t.sf(abs(est - ref) / self.se, self.df))


# ---------------------------------------------------------------------------- results.json


def _value(ep: dict[str, Any], key: str) -> float | None:
    v = ep.get(key) if "." not in key else (ep.get(key.split(".")[0]) or {}).get(key.split(".")[1])
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return None
    return float(v)


def seed_controllers(controllers: dict[str, dict[str, Any]], name: str) -> dict[int, dict[str, Any]]:
    """``{training seed index k: controller record}`` of method ``name`` (``name``, ``name@1``, ...)."""
    return dict(sorted((split_seed(n)[1], c) for n, c in controllers.items()
                       if split_seed(n)[0] == name and isinstance(c, dict)))


def seed_variants(controllers: dict[str, dict[str, Any]], name: str) -> list[dict[str, Any]]:
    """The controllers of method ``name`` for every training seed, in seed order."""
    return list(seed_controllers(controllers, name).values())


def seed_rows(controllers: dict[str, dict[str, Any]], name: str, key: str) -> dict[int, dict[int, float]]:
    """Per training seed index of method ``name``: ``{episode seed: value of key}`` (``key`` an
    episode field, e.g. ``mean_abs_d``, or ``smoothness.steering_tv``); seeds without values left out."""
    out = {}
    for k, c in seed_controllers(controllers, name).items():
        row = {int(ep["seed"]): v for ep in c.get("episodes") or []
               if isinstance(ep, dict) and "seed" in ep and (v := _value(ep, key)) is not None}
        if row:
            out[k] = row
    return out


def episode_values(controllers: dict[str, dict[str, Any]], name: str, key: str) -> list[dict[int, float]]:
    """:func:`seed_rows` as a list in seed order."""
    return list(seed_rows(controllers, name, key).values())


def paired_matrices(a: list[dict[int, float]], b: list[dict[int, float]]) -> tuple[np.ndarray, np.ndarray]:
    """``(A (S_a, E), B (S_b, E))`` on the E episodes every seed of both methods ran."""
    common = sorted(set.intersection(*(set(r) for r in a + b))) if a and b else []
    return (np.array([[r[e] for e in common] for r in a], dtype=np.float64).reshape(len(a), len(common)),
            np.array([[r[e] for e in common] for r in b], dtype=np.float64).reshape(len(b), len(common)))


def checkpoint_group(name: str) -> str:
    """The base name of a learned controller (its variants drive the same checkpoint); ``""``
    for nmpc, clf and names attclf.methods does not know."""
    try:
        return split_name(name)[0] if policy_kind(name) is not None else ""
    except (KeyError, ValueError):
        return ""


def is_trained(name: str) -> bool:
    """Whether ``name``'s rows are trainings (unknown names count as trained: the cautious side)."""
    try:
        return policy_kind(name) is not None
    except (KeyError, ValueError):
        return True


def arms(controllers: dict[str, dict[str, Any]], names: tuple[str, ...], key: str,
         name_of: Callable[[str], str] = str, block_of: Callable[[str], str] | None = None) -> tuple[Arm, ...]:
    """The arms of ``names`` on the episodes every seed of every one of them ran (``name_of``
    names a method in the error messages, ``block_of`` gives its seed block, ``""`` for none;
    without it no arm is in a block).

    Two arms keep a common checkpoint group only if results.json does not contradict it (their
    ``checkpoint_sha256`` differ at a seed both ran).

    Raises:
        ValueError: a method without per-episode ``key``, or no episode common to all.
    """
    rows = {n: seed_rows(controllers, n, key) for n in names}
    if absent := [n for n, r in rows.items() if not r]:
        raise ValueError(f"no per-episode {key} for {', '.join(map(name_of, absent))}")
    common = sorted(set.intersection(*(set(r) for rs in rows.values() for r in rs.values())))
    if not common:
        raise ValueError(f"{' and '.join(map(name_of, names))} share no episode")
    groups = {n: checkpoint_group(n) for n in names}
    shas = {n: {k: c.get("checkpoint_sha256") for k, c in seed_controllers(controllers, n).items()} for n in names}
    for a in names:
        for b in names:
            if a < b and groups[a] and groups[a] == groups[b] and any(
                    shas[a][k] and shas[b].get(k) and shas[a][k] != shas[b][k] for k in shas[a]):
                groups[b] = f"{groups[b]}:{b}"
    return tuple(Arm(np.array([[r[e] for e in common] for r in rows[n].values()]), tuple(rows[n]),
                     is_trained(n), groups[n], block_of(n) if block_of else "") for n in names)


# ---------------------------------------------------------------------------- the interval


def _linked(arms: tuple[Arm, ...], i: int) -> list[int]:
    """The arm indices linked to arm ``i`` by a shared checkpoint or block, transitively (``i`` included)."""
    members, todo = {i}, [i]
    while todo:
        links = arms[todo.pop()].links
        new = [j for j, b in enumerate(arms) if j not in members and links & b.links]
        members.update(new)
        todo += new
    return sorted(members)


def _aligned(arms: tuple[Arm, ...]) -> tuple[tuple[Arm, ...], list[list[int]]]:
    """The arms with every seed group cut to the seed indices all its members ran, and the seed
    groups ``[arm indices]``: the arms linked by a shared checkpoint or seed block together,
    every other trained arm alone (untrained arms have no seed level)."""
    out, groups, done = list(arms), [], set()
    for i, a in enumerate(arms):
        if i in done or not a.trained:
            continue
        members = _linked(arms, i)
        done.update(members)
        seeds = tuple(k for k in a.seeds if all(k in arms[j].seeds for j in members))
        if not seeds:
            raise ValueError("arms that share a checkpoint or a seed block have no training seed in common")
        for j in members:
            out[j] = replace(arms[j], X=arms[j].rows(seeds), seeds=seeds)
        groups.append(members)
    return tuple(out), groups


def _pairing_block(arms: tuple[Arm, ...], groups: list[list[int]]) -> str:
    """The seed block(s) behind the seed groups whose members are not all one checkpoint."""
    blocks = {arms[j].block for g in groups if len(g) > 1 and (len({arms[j].checkpoint for j in g}) > 1
                                                               or not arms[g[0]].checkpoint) for j in g}
    return ", ".join(sorted(blocks - {""}))


def _interaction(L: np.ndarray) -> float:
    """``MSE / (S E)`` of ``L (S, E)``: its two-way (seed x episode) residual mean square, the
    part of the variance of its mean that both the seed means and the episode means carry."""
    S, E = L.shape
    if S < 2 or E < 2:
        return 0.0
    res = L - L.mean(1, keepdims=True) - L.mean(0, keepdims=True) + L.mean()
    return float((res**2).sum() / ((S - 1) * (E - 1)) / (S * E))


def _interval(arms: tuple[Arm, ...], stat, weights, n_boot: int, level: float, seed: int,
              log: bool = False) -> Interval:
    """The interval of ``stat(means (..., n_arms))`` (module docstring); ``weights(means)`` its
    gradient (the linearisation for the interaction term)."""
    arms, groups = _aligned(arms)
    rng = np.random.default_rng(seed)
    means = np.array([a.X.mean() for a in arms])
    E = arms[0].X.shape[1]
    point = float(stat(means))
    w = weights(means)
    comps: list[tuple[float, float]] = []  # (variance component, degrees of freedom)
    shared = 0.0  # episode noise the seed means already carry
    for members in groups:
        rows = [arms[j].X for j in members]
        S = rows[0].shape[0]
        if S < 2:
            continue
        draw = rng.integers(0, S, size=(n_boot, S))
        m = np.broadcast_to(means, (n_boot, len(arms))).copy()
        for j, X in zip(members, rows):
            m[:, j] = X.mean(1)[draw].mean(1)
        comps.append((S / (S - 1) * float(np.var(stat(m), ddof=1)), S - 1.0))
        shared += _interaction(np.asarray(sum(w[j] * X for j, X in zip(members, rows))))
    if E >= 2:
        draw = rng.integers(0, E, size=(n_boot, E))
        m = np.stack([a.X.mean(0)[draw].mean(1) for a in arms], axis=1)
        comps.append((max(E / (E - 1) * float(np.var(stat(m), ddof=1)) - shared, 0.0), E - 1.0))
    V = sum(c for c, _ in comps)
    df = V**2 / sum(c**2 / d for c, d in comps) if V > 0 else math.inf
    half = float(sps.t.ppf((1 + level) / 2, df)) * math.sqrt(V) if V > 0 else 0.0
    lo, hi = point - half, point + half
    n_seeds = min((a.X.shape[0] for a in arms if a.trained), default=1)
    paired = any(len(m) > 1 for m in groups)
    if log:
        point, lo, hi = math.exp(point), math.exp(lo), math.exp(hi)
    return Interval(point, lo, hi, n_seeds, E, math.sqrt(V), df, log, paired, _pairing_block(arms, groups))


def mean_interval(arm: Arm, n_boot: int = N_BOOT, level: float = LEVEL, seed: int = SEED) -> Interval:
    """The mean of one arm over seeds and episodes with its interval."""
    return _interval((arm,), lambda m: m[..., 0], lambda m: np.ones(1), n_boot, level, seed)


def difference_interval(a: Arm, b: Arm, scale: float = 1.0, n_boot: int = N_BOOT, level: float = LEVEL,
                        seed: int = SEED) -> Interval:
    """``mean(A) - scale * mean(B)`` of two arms on the same episodes, with its interval."""
    if a.X.shape[1] != b.X.shape[1]:
        raise ValueError(f"a difference needs the same episodes on both sides, got {a.X.shape}, {b.X.shape}")
    return _interval((a, b), lambda m: m[..., 0] - scale * m[..., 1], lambda m: np.array([1.0, -scale]),
                     n_boot, level, seed)


def ratio_interval(a: Arm, b: Arm, n_boot: int = N_BOOT, level: float = LEVEL, seed: int = SEED) -> Interval:
    """``mean(A) / mean(B)`` with the interval of the ratio itself (bootstrapped on the log scale).

    Raises:
        ValueError: different episodes, or a mean that is not positive.
    """
    if a.X.shape[1] != b.X.shape[1]:
        raise ValueError(f"a ratio needs the same episodes on both sides, got {a.X.shape}, {b.X.shape}")
    if min(a.X.min(), b.X.min()) < 0 or min(a.X.mean(0).min(), b.X.mean(0).min(), a.X.mean(1).min(),
                                            b.X.mean(1).min()) <= 0:
        raise ValueError("a ratio needs non-negative numbers with positive seed and episode means")
    return _interval((a, b), lambda m: np.log(m[..., 0]) - np.log(m[..., 1]),
                     lambda m: np.array([1 / m[0], -1 / m[1]]), n_boot, level, seed, log=True)


# ---------------------------------------------------------------------------- verdicts


def verdict(diff: Interval, null: float = 0.0) -> Verdict:
    """For a claim "the statistic is below ``null``": ``holds`` when the whole interval is below,
    ``does not hold`` when it is all above, ``inconclusive`` when it contains ``null``."""
    if diff.hi < null:
        return "holds"
    if diff.lo > null:
        return "does not hold"
    return "inconclusive"


def combine(verdicts: list[Verdict]) -> Verdict:
    """A claim made of parts (an order ``a < b < c``): holds when every part holds, does not hold
    when any part does not, inconclusive otherwise."""
    if any(v == "does not hold" for v in verdicts):
        return "does not hold"
    return "holds" if verdicts and all(v == "holds" for v in verdicts) else "inconclusive"


def holm(p: list[float]) -> list[float]:
    """Holm-Bonferroni adjusted p-values of a family (same order as ``p``): the i-th smallest
    gets ``max_{j <= i} min(1, (m - j + 1) p_(j))``; rejecting where the adjusted value is below
    ``alpha`` keeps the chance of any false verdict in the family at most ``alpha``."""
    order = sorted(range(len(p)), key=lambda i: p[i])
    out, run = [0.0] * len(p), 0.0
    for rank, i in enumerate(order):
        run = max(run, min(1.0, (len(p) - rank) * p[i]))
        out[i] = run
    return out


def not_a_verdict(seeds: int) -> str:
    """The verdict cell of a claim backed by fewer than :data:`MIN_SEEDS` training seeds."""
    return f"{seeds} seed{'' if seeds == 1 else 's'}: not a verdict"
