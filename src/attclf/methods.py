"""The one table of methods: controller names, policy kinds, variants, labels, the paper's numbers.

A controller name (the CLI's ``--controller``, the keys of ``results.json``) is a base name from
:data:`METHODS`, optionally a variant suffix, optionally a seed suffix -- one grammar, one regex:

* ``NAME+up`` / ``NAME+upN``: uncertainty propagation (Sec. 4.2) with the default or N samples;
  only policies with Gaussian state heads and a QP (``e2e-clf``, ``e2e-clf-uref``, ``att-clf-image``,
  ``att-clf-cbf-image``, which also samples its obstacle positions);
* ``NAME+oracle``: the policy's own attention and ``u_ref`` with the true ``d, mu, kappa`` fed to
  its QP instead of its estimates; only CLF policies that estimate the state (the same three,
  and ``att-clf-cbf-image``, whose probe also gets the true obstacle slots);
* ``NAME+perception``: the modular pipeline, a perception stage's camera estimates of ``d, mu,
  kappa`` fed to the state policy and its QP in place of the true state; only ``att-clf-state``
  (it reads the camera, so it is an image controller);
* ``...@k`` (``k >= 1``): the method trained with its k-th seed, in ``results.json`` only (seed 0
  keeps the plain name, as ``attclf evaluate`` writes it).

The paper's numbers are quoted exactly as published (Table 1: NVIDIA 2080Ti + Ryzen 7 3800X,
VISTA, 100 episodes; Table 2 and Sec. 5.4: the real car, 3 trials).

This module imports nothing from attclf and nothing heavy: every layer may read it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

__all__ = [
    "ATTENTION_KINDS",
    "COMPARISON_NAMES",
    "CONTROLLER_NAMES",
    "IMAGE_KINDS",
    "LEARNED_KINDS",
    "LEARNED_NAMES",
    "METHODS",
    "OBSTACLE_KINDS",
    "ORACLE_NAMES",
    "PAPER_GLARE_DEVIATION",
    "PAPER_HARDWARE",
    "PAPER_INTERVENTIONS",
    "PAPER_REAL_CAR_DEVIATION",
    "PERCEPTION_NAMES",
    "POLICY_KINDS",
    "ROBUSTNESS_NAMES",
    "SEED_SEP",
    "UP_NAMES",
    "Method",
    "controller_name",
    "find",
    "label",
    "method",
    "observation",
    "policy_kind",
    "seeded",
    "split_name",
    "split_seed",
]


@dataclass(frozen=True)
class Method:
    """One base controller.

    Attributes:
        name: CLI name and results.json key, e.g. ``att-clf-image``.
        kind: policy kind of its checkpoint (:mod:`attclf.policies`), None for nmpc, clf and cbf-clf.
        observation: ``image`` or ``state`` (Table 1's Obs. column; state ones skip the camera).
        label: how the paper (and the report's tables) call it.
        uncertainty: has Gaussian state heads and a QP, so ``+up`` applies.
        oracle: a CLF policy that estimates ``d, mu, kappa``, so ``+oracle`` applies.
        perception: a state policy that can run on a perception stage's estimates of ``d, mu,
            kappa``, so ``+perception`` applies (the variant then observes the camera).
        attention: learns the attention ``k1, k2, c1``.
        paper_mean_deviation_m: Table 1, mean lane deviation [m]; None where the paper has none.
        paper_inference_ms: Table 1, inference time [ms] (the paper prints seconds).
        comparison: a row of the comparison (Table 1's methods); False for ours only beyond
            the paper (the obstacle extension, docs/obstacles.md).
    """

    name: str
    kind: str | None
    observation: Literal["image", "state"]
    label: str
    uncertainty: bool = False
    oracle: bool = False
    perception: bool = False
    attention: bool = False
    paper_mean_deviation_m: float | None = None
    paper_inference_ms: float | None = None
    comparison: bool = True


# The paper's order (Table 1): the expert, the classical CLF-QP, then the learned policies, with
# the ablation E2E-CLF + learned u_ref (fixed gains, ours only) between E2E-CLF and att-CLF (image).
METHODS: tuple[Method, ...] = (
    Method("nmpc", None, "state", "NMPC", paper_mean_deviation_m=0.011, paper_inference_ms=818.0),
    Method("clf", None, "state", "CLF", paper_mean_deviation_m=0.150, paper_inference_ms=5.0),
    Method("att-clf-state", "att_clf_state", "state", "att-CLF (state)", attention=True, perception=True,
           paper_mean_deviation_m=0.085, paper_inference_ms=28.0),
    Method("v-e2e", "v_e2e", "image", "V-E2E", paper_mean_deviation_m=0.573, paper_inference_ms=2.0),
    Method("e2e-clf", "e2e_clf", "image", "E2E-CLF", uncertainty=True, oracle=True,
           paper_mean_deviation_m=0.328, paper_inference_ms=33.0),
    Method("e2e-clf-uref", "e2e_clf_uref", "image", "E2E-CLF + learned u_ref", uncertainty=True, oracle=True),
    Method("att-clf-image", "att_clf_image", "image", "att-CLF (image)", uncertainty=True, oracle=True,
           attention=True, paper_mean_deviation_m=0.218, paper_inference_ms=32.0),
    # Beyond the paper (docs/obstacles.md): the classical CLF-QP with a hard barrier row per
    # obstacle, and the att-CLF with learned barrier gains, from the true state and from images.
    Method("cbf-clf", None, "state", "CBF-CLF-QP", comparison=False),
    Method("att-clf-cbf-state", "att_clf_cbf_state", "state", "att-CLF + CBF (state)", attention=True,
           comparison=False),
    Method("att-clf-cbf-image", "att_clf_cbf_image", "image", "att-CLF + CBF (image)", uncertainty=True,
           oracle=True, attention=True, comparison=False),
)
_BY_NAME = {m.name: m for m in METHODS}
# The learned barrier policies: their oracle probe replaces the obstacle estimates too.
_BARRIER_NAMES = ("att-clf-cbf-state", "att-clf-cbf-image")
_BY_KIND = {m.kind: m for m in METHODS if m.kind is not None}

CONTROLLER_NAMES: tuple[str, ...] = tuple(m.name for m in METHODS)
LEARNED_NAMES: tuple[str, ...] = tuple(m.name for m in METHODS if m.kind is not None)
UP_NAMES: tuple[str, ...] = tuple(m.name for m in METHODS if m.uncertainty)
ORACLE_NAMES: tuple[str, ...] = tuple(m.name for m in METHODS if m.oracle)
PERCEPTION_NAMES: tuple[str, ...] = tuple(m.name for m in METHODS if m.perception)
#: Policy kinds of the comparison in the paper's order (the kinds ``reproduce`` trains, in that order).
POLICY_KINDS: tuple[str, ...] = tuple(m.kind for m in METHODS if m.kind is not None and m.comparison)
#: Policy kinds beyond the comparison: the obstacle extension's, trained on obstacle data.
OBSTACLE_KINDS: tuple[str, ...] = tuple(m.kind for m in METHODS if m.kind is not None and not m.comparison)
#: Every policy kind (a checkpoint holds one of these).
LEARNED_KINDS: tuple[str, ...] = POLICY_KINDS + OBSTACLE_KINDS
IMAGE_KINDS: tuple[str, ...] = tuple(m.kind for m in METHODS if m.kind is not None and m.observation == "image")
ATTENTION_KINDS: tuple[str, ...] = tuple(m.kind for m in METHODS if m.kind is not None and m.attention)

#: The rows of the comparison (Table 1's order), then ours only: UP on att-CLF (image) (the paper
#: measures UP on the real car, not in Table 1) and the oracle probes.
COMPARISON_NAMES: tuple[str, ...] = (*(m.name for m in METHODS if m.comparison), "att-clf-image+up",
                                     *(f"{n}+oracle" for n in ORACLE_NAMES if _BY_NAME[n].comparison))
#: The robustness study (the paper's Table 2 and Fig. 6): which controllers, in which order.
ROBUSTNESS_NAMES: tuple[str, ...] = ("v-e2e", "att-clf-image", "att-clf-image+up")

# Table 2 of the paper (real car, 3 trials, mean +- sd) and the sun-glare numbers of Sec. 5.4.
PAPER_INTERVENTIONS: dict[str, str] = {"v-e2e": "4.0 ± 1.6", "att-clf-image": "1.6 ± 0.4"}
PAPER_REAL_CAR_DEVIATION: dict[str, str] = {"v-e2e": "0.779 ± 0.178", "att-clf-image": "0.687 ± 0.083"}
PAPER_GLARE_DEVIATION: dict[str, str] = {"att-clf-image": "1.29", "att-clf-image+up": "0.84"}
PAPER_HARDWARE = "NVIDIA 2080Ti GPU + AMD Ryzen 7 3800X"

SEED_SEP = "@"
# base, then at most one variant (+up, +upN, +oracle, +perception), then at most one seed suffix (@k, k >= 1)
_NAME = re.compile(r"^(?P<base>[a-z0-9-]+)"
                   r"(?:\+(?:(?P<up>up)(?P<n>\d+)?|(?P<oracle>oracle)|(?P<perception>perception)))?"
                   r"(?:@(?P<k>[1-9]\d*))?$")
Variant = Literal["", "up", "oracle", "perception"]


def method(name: str) -> Method:
    """The :class:`Method` of a base name; ``KeyError`` naming the known ones otherwise."""
    try:
        return _BY_NAME[name]
    except KeyError:
        raise KeyError(f"unknown controller {name!r}; known: {', '.join(CONTROLLER_NAMES)}") from None


def find(name: str) -> Method | None:
    """The :class:`Method` under any controller name (variant and seed suffixes included); None
    for a name that is not of a known method."""
    m = _NAME.match(name)
    return _BY_NAME.get(m["base"]) if m else None


def controller_name(kind: str) -> str:
    """``att_clf_image`` -> ``att-clf-image``."""
    try:
        return _BY_KIND[kind].name
    except KeyError:
        raise KeyError(f"unknown policy kind {kind!r}; known: {', '.join(POLICY_KINDS)}") from None


def policy_kind(name: str) -> str | None:
    """``att-clf-image`` (or a variant of it) -> ``att_clf_image``; None for nmpc and clf."""
    return method(split_name(name)[0]).kind


def split_name(name: str) -> tuple[str, Variant, int | None]:
    """``(base, variant, samples)`` of a controller name: ``att-clf-image+up8`` ->
    ``("att-clf-image", "up", 8)``, ``e2e-clf+oracle`` -> ``("e2e-clf", "oracle", None)``,
    ``att-clf-state+perception`` -> ``("att-clf-state", "perception", None)``, ``clf`` ->
    ``("clf", "", None)``. The base is not checked here; ``ValueError`` if the name does not
    have this shape (a seed suffix is a results.json name, not a controller's)."""
    m = _NAME.match(name)
    if m is None or m["k"]:
        raise ValueError(f"controller name {name!r} is not NAME, NAME+up, NAME+upN, NAME+oracle or NAME+perception")
    if m["up"]:
        return m["base"], "up", int(m["n"]) if m["n"] else None
    return m["base"], "oracle" if m["oracle"] else "perception" if m["perception"] else "", None


def observation(name: str) -> Literal["image", "state"] | None:
    """What controller ``name`` (variant and seed suffixes included) looks at: its method's
    observation, ``"image"`` for ``+perception`` (the state policy then runs on camera
    estimates); None for a name that is not of a known method."""
    m = _NAME.match(name)
    base = _BY_NAME.get(m["base"]) if m else None
    if base is None or m is None:
        return None
    return "image" if m["perception"] else base.observation


def seeded(name: str, k: int) -> str:
    """The results.json name of method ``name`` trained with its k-th seed."""
    return name if k == 0 else f"{name}{SEED_SEP}{k}"


def split_seed(name: str) -> tuple[str, int]:
    """``(controller, k)`` of a results.json controller name (``k = 0`` without a seed suffix)."""
    m = _NAME.match(name)
    if m is None or not m["k"]:
        return name, 0
    return name[:m.start("k") - len(SEED_SEP)], int(m["k"])


def label(name: str) -> str:
    """The display label of controller ``name``: the paper's name; ``<base>+upN`` (uncertainty
    propagation with N samples, docs/evaluation.md) becomes ``<base label> + UP (N)``;
    ``<base>+oracle`` is ``<base label> + oracle state`` (``+ oracle state and obstacles`` for a
    barrier policy, whose probe also gets the true obstacles), ``<base>+perception`` ``<base label> +
    perception``; ``<name>@k`` is ``<label> (seed k)``;
    the name itself for controllers not in :data:`METHODS`."""
    base, k = split_seed(name)
    if k:
        return f"{label(base)} (seed {k})"
    m = _NAME.match(name)
    if m is None or m["base"] not in _BY_NAME:
        return name
    text = _BY_NAME[m["base"]].label
    if m["up"]:
        return f"{text} + UP" + (f" ({m['n']})" if m["n"] else "")
    if m["perception"]:
        return f"{text} + perception"
    if m["oracle"]:
        return f"{text} + oracle state" + (" and obstacles" if m["base"] in _BARRIER_NAMES else "")
    return text
