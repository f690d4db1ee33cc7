"""The methods of the comparison and the paper's published numbers for them.

One registry, so the tables, the figures and the claims check agree on labels, order and the
paper's figures. The paper's numbers are quoted exactly as published (Table 1: NVIDIA 2080Ti +
Ryzen 7 3800X, VISTA, 100 episodes; Table 2 and Sec. 5.4: the real car, 3 trials).
"""

from __future__ import annotations

import re
from dataclasses import dataclass


@dataclass(frozen=True)
class Method:
    """One row of the comparison.

    Attributes:
        name: the controller name in ``results.json`` (``controllers.<name>``).
        label: how the paper (and our tables) call it.
        observation: ``"state"`` or ``"image"``; used when the results do not say.
        paper_mean_deviation_m: Table 1, mean lane deviation [m]; None where the paper has none.
        paper_inference_ms: Table 1, inference time [ms] (the paper prints seconds).
    """

    name: str
    label: str
    observation: str
    paper_mean_deviation_m: float | None = None
    paper_inference_ms: float | None = None


# Table 1 order. Ours only: the ablation E2E-CLF + learned u_ref (fixed gains), the UP row (the
# paper measures UP on the real car, not in Table 1) and the oracle probes (the policy's own
# attention and u_ref with the true d, mu, kappa in its QP).
METHODS: tuple[Method, ...] = (
    Method("nmpc", "NMPC", "state", 0.011, 818.0),
    Method("clf", "CLF", "state", 0.150, 5.0),
    Method("att-clf-state", "att-CLF (state)", "state", 0.085, 28.0),
    Method("v-e2e", "V-E2E", "image", 0.573, 2.0),
    Method("e2e-clf", "E2E-CLF", "image", 0.328, 33.0),
    Method("e2e-clf-uref", "E2E-CLF + learned u_ref", "image", None, None),
    Method("att-clf-image", "att-CLF (image)", "image", 0.218, 32.0),
    Method("att-clf-image+up", "att-CLF (image) + UP", "image", None, None),
    Method("e2e-clf+oracle", "E2E-CLF + oracle state", "image", None, None),
    Method("e2e-clf-uref+oracle", "E2E-CLF + learned u_ref + oracle state", "image", None, None),
    Method("att-clf-image+oracle", "att-CLF (image) + oracle state", "image", None, None),
)
METHOD_BY_NAME: dict[str, Method] = {m.name: m for m in METHODS}

# The robustness study (the paper's Table 2 and Fig. 6): which controllers, in which order.
ROBUSTNESS_METHODS: tuple[str, ...] = ("v-e2e", "att-clf-image", "att-clf-image+up")

# Table 2 of the paper (real car, 3 trials, mean +- sd) and the sun-glare numbers of Sec. 5.4.
PAPER_INTERVENTIONS: dict[str, str] = {"v-e2e": "4.0 ± 1.6", "att-clf-image": "1.6 ± 0.4"}
PAPER_REAL_CAR_DEVIATION: dict[str, str] = {"v-e2e": "0.779 ± 0.178", "att-clf-image": "0.687 ± 0.083"}
PAPER_GLARE_DEVIATION: dict[str, str] = {"att-clf-image": "1.29", "att-clf-image+up": "0.84"}

PAPER_HARDWARE = "NVIDIA 2080Ti GPU + AMD Ryzen 7 3800X"


_UP = re.compile(r"^(?P<base>.+)\+up(?P<n>\d*)$")
# A learned method trained with its k-th seed is the controller ``<name>@k`` in results.json
# (k >= 1; seed 0 keeps the plain name, as ``attclf evaluate`` writes it).
SEED_SEP = "@"
_SEEDED = re.compile(r"^(?P<name>.+)@(?P<k>[1-9]\d*)$")


def seeded(name: str, k: int) -> str:
    """The results.json name of method ``name`` trained with its k-th seed."""
    return name if k == 0 else f"{name}{SEED_SEP}{k}"


def split_seed(name: str) -> tuple[str, int]:
    """``(method, k)`` of a results.json controller name (``k = 0`` without a seed suffix)."""
    m = _SEEDED.match(name)
    return (m["name"], int(m["k"])) if m else (name, 0)


def label(name: str) -> str:
    """The display label of controller ``name``: the paper's name; ``<base>+upN`` (uncertainty
    propagation with N samples, docs/evaluation.md) becomes ``<base label> + UP (N)``; the name
    itself for controllers we do not know; ``<name>@k`` is ``<label> (seed k)``."""
    base, k = split_seed(name)
    if k:
        return f"{label(base)} (seed {k})"
    if (m := METHOD_BY_NAME.get(name)) is not None:
        return m.label
    if (up := _UP.match(name)) and up["base"] in METHOD_BY_NAME:
        return f"{METHOD_BY_NAME[up['base']].label} + UP" + (f" ({up['n']})" if up["n"] else "")
    return name
