"""The one table of controllers: CLI names, policy kinds, what each looks at, which variants it has.

A controller name is a base name from :data:`METHODS` optionally followed by a variant suffix:

* ``NAME+up`` / ``NAME+upN``: uncertainty propagation (Sec. 4.2) with the default or N samples;
  only policies with Gaussian state heads and a QP (``e2e-clf``, ``e2e-clf-uref``, ``att-clf-image``);
* ``NAME+oracle``: the policy's own attention and ``u_ref`` with the true ``d, mu, kappa`` fed to
  its QP instead of its estimates; only CLF policies that estimate the state (the same three).

This module imports nothing heavy: policies, training, reporting and the CLI read it freely.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

__all__ = [
    "ATTENTION_KINDS",
    "CONTROLLER_NAMES",
    "IMAGE_KINDS",
    "LEARNED_NAMES",
    "METHODS",
    "ORACLE_NAMES",
    "POLICY_KINDS",
    "UP_NAMES",
    "Method",
    "controller_name",
    "method",
    "policy_kind",
    "split_name",
]


@dataclass(frozen=True)
class Method:
    """One base controller.

    Attributes:
        name: CLI name and results.json key, e.g. ``att-clf-image``.
        kind: policy kind of its checkpoint (:mod:`attclf.policies`), None for nmpc and clf.
        observation: ``image`` or ``state`` (Table 1's Obs. column; state ones skip the camera).
        uncertainty: has Gaussian state heads and a QP, so ``+up`` applies.
        oracle: a CLF policy that estimates ``d, mu, kappa``, so ``+oracle`` applies.
        attention: learns the attention ``k1, k2, c1``.
    """

    name: str
    kind: str | None
    observation: Literal["image", "state"]
    uncertainty: bool = False
    oracle: bool = False
    attention: bool = False


# The paper's order: the expert, the classical CLF-QP, then the four learned policies, with the
# ablation E2E-CLF + learned u_ref (fixed gains) between E2E-CLF and att-CLF (image).
METHODS: tuple[Method, ...] = (
    Method("nmpc", None, "state"),
    Method("clf", None, "state"),
    Method("att-clf-state", "att_clf_state", "state", attention=True),
    Method("v-e2e", "v_e2e", "image"),
    Method("e2e-clf", "e2e_clf", "image", uncertainty=True, oracle=True),
    Method("e2e-clf-uref", "e2e_clf_uref", "image", uncertainty=True, oracle=True),
    Method("att-clf-image", "att_clf_image", "image", uncertainty=True, oracle=True, attention=True),
)
_BY_NAME = {m.name: m for m in METHODS}
_BY_KIND = {m.kind: m for m in METHODS if m.kind is not None}

CONTROLLER_NAMES: tuple[str, ...] = tuple(m.name for m in METHODS)
LEARNED_NAMES: tuple[str, ...] = tuple(m.name for m in METHODS if m.kind is not None)
UP_NAMES: tuple[str, ...] = tuple(m.name for m in METHODS if m.uncertainty)
ORACLE_NAMES: tuple[str, ...] = tuple(m.name for m in METHODS if m.oracle)
#: Policy kinds in the paper's order (the order runs train them in).
POLICY_KINDS: tuple[str, ...] = tuple(m.kind for m in METHODS if m.kind is not None)
IMAGE_KINDS: tuple[str, ...] = tuple(m.kind for m in METHODS if m.kind is not None and m.observation == "image")
ATTENTION_KINDS: tuple[str, ...] = tuple(m.kind for m in METHODS if m.kind is not None and m.attention)

_NAME = re.compile(r"^(?P<base>[a-z0-9-]+)(?:\+(?:(?P<up>up)(?P<n>\d+)?|(?P<oracle>oracle)))?$")


def method(name: str) -> Method:
    """The :class:`Method` of a base name; ``KeyError`` naming the known ones otherwise."""
    try:
        return _BY_NAME[name]
    except KeyError:
        raise KeyError(f"unknown controller {name!r}; known: {', '.join(CONTROLLER_NAMES)}") from None


def controller_name(kind: str) -> str:
    """``att_clf_image`` -> ``att-clf-image``."""
    try:
        return _BY_KIND[kind].name
    except KeyError:
        raise KeyError(f"unknown policy kind {kind!r}; known: {', '.join(POLICY_KINDS)}") from None


def policy_kind(name: str) -> str | None:
    """``att-clf-image`` (or a variant of it) -> ``att_clf_image``; None for nmpc and clf."""
    return method(split_name(name)[0]).kind


def split_name(name: str) -> tuple[str, Literal["", "up", "oracle"], int | None]:
    """``(base, variant, samples)`` of a controller name: ``att-clf-image+up8`` ->
    ``("att-clf-image", "up", 8)``, ``e2e-clf+oracle`` -> ``("e2e-clf", "oracle", None)``,
    ``clf`` -> ``("clf", "", None)``. The base is not checked here; ``ValueError`` if the
    name does not have this shape."""
    m = _NAME.match(name)
    if m is None:
        raise ValueError(f"controller name {name!r} is not NAME, NAME+up, NAME+upN or NAME+oracle")
    if m["up"]:
        return m["base"], "up", int(m["n"]) if m["n"] else None
    return m["base"], "oracle" if m["oracle"] else "", None
