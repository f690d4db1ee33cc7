"""The package import graph follows the layer order written in docs/ARCHITECTURE.md.

Every ``import`` statement of every module under ``src/attclf`` counts, lazy ones inside
functions included: a module may import its own package and the packages of lower layers, never
a package of its own layer or of a higher one, so the package graph has no cycle either.
"""

from __future__ import annotations

import ast
import re
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src" / "attclf"
DOC = ROOT / "docs" / "ARCHITECTURE.md"

# (importing module, imported package) -> why the upward import is right. Each entry must still
# be needed: a stale one fails the test.
ALLOWED: dict[tuple[str, str], str] = {}
# Layer units the order names before their module exists -> why. Stale entries fail too.
PLANNED: dict[str, str] = {}


@dataclass(frozen=True)
class Edge:
    module: str   # importing module, e.g. "attclf.policies.policies"
    package: str  # its layer unit, e.g. "policies"
    target: str   # imported layer unit, e.g. "evaluation"
    where: str    # "src/attclf/...py:LINE"


def layers() -> list[list[str]]:
    """The numbered list under ``## Layers`` of docs/ARCHITECTURE.md, lowest layer first."""
    text = DOC.read_text()
    section = re.search(r"^## Layers\n(.*?)(?=^## |\Z)", text, re.MULTILINE | re.DOTALL)
    assert section, "docs/ARCHITECTURE.md has no '## Layers' section"
    rows = re.findall(r"^\d+\.\s+(.+)$", section.group(1), re.MULTILINE)
    assert rows, "the '## Layers' section has no numbered list"
    return [[name.strip(" `") for name in re.sub(r"\s+[—:(].*$", "", row).split(",")] for row in rows]


def units() -> set[str]:
    """The layer units: ``attclf`` (the package's ``__init__``), each subpackage and each
    top-level module."""
    found = {"attclf"}
    for p in SRC.iterdir():
        if p.is_dir() and (p / "__init__.py").exists():
            found.add(p.name)
        elif p.suffix == ".py" and p.name != "__init__.py":
            found.add(p.stem)
    return found


def unit_of(path: Path) -> str:
    """The layer unit of a source file; ``__main__`` modules are entry points, with ``cli``."""
    rel = path.relative_to(SRC)
    if path.name == "__main__.py":
        return "cli"
    if len(rel.parts) == 1:
        return "attclf" if rel.name == "__init__.py" else rel.stem
    return rel.parts[0]


def module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported(node: ast.Import | ast.ImportFrom, module: str, is_package: bool) -> list[str]:
    """The absolute ``attclf...`` names an import statement reads."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    if node.level:
        base = module.split(".")
        base = base[: len(base) - node.level + (1 if is_package else 0)]
        head = ".".join(base + ([node.module] if node.module else []))
    else:
        head = node.module or ""
    # `from attclf import runlock` imports the module attclf.runlock, `from attclf import ENV_ID`
    # a name of the package itself
    return [f"{head}.{a.name}" for a in node.names] if head == "attclf" else [head]


def edges() -> list[Edge]:
    all_units = units()
    out = []
    for path in sorted(SRC.rglob("*.py")):
        module, unit = module_name(path), unit_of(path)
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not isinstance(node, (ast.Import, ast.ImportFrom)):
                continue
            for name in imported(node, module, path.name == "__init__.py"):
                parts = name.split(".")
                if parts[0] != "attclf":
                    continue
                target = parts[1] if len(parts) > 1 and parts[1] in all_units else "attclf"
                if target != unit:
                    out.append(Edge(module, unit, target, f"{path.relative_to(ROOT)}:{node.lineno}"))
    return out


def test_every_package_has_one_layer():
    placed = [u for row in layers() for u in row]
    assert len(placed) == len(set(placed)), f"placed twice: {sorted({u for u in placed if placed.count(u) > 1})}"
    assert set(placed) == units() | set(PLANNED), (
        f"docs/ARCHITECTURE.md '## Layers' misses {sorted(units() - set(placed))} "
        f"and names unknown {sorted(set(placed) - units() - set(PLANNED))}")
    assert not set(PLANNED) & units(), f"planned units that exist now: {sorted(set(PLANNED) & units())}"


def test_imports_only_go_down_the_layers():
    level = {u: i for i, row in enumerate(layers()) for u in row}
    bad, used = [], set()
    for e in edges():
        if level[e.target] < level[e.package]:
            continue
        if (e.module, e.target) in ALLOWED:
            used.add((e.module, e.target))
            continue
        bad.append(f"{e.where}: {e.package} (layer {level[e.package] + 1}) imports {e.target} "
                   f"(layer {level[e.target] + 1})")
    assert not bad, "imports against the layer order of docs/ARCHITECTURE.md:\n" + "\n".join(bad)
    assert used == set(ALLOWED), f"allowed imports no longer made: {sorted(set(ALLOWED) - used)}"


def test_the_package_graph_has_no_cycle():
    graph: dict[str, set[str]] = {}
    for e in edges():
        if (e.module, e.target) not in ALLOWED:
            graph.setdefault(e.package, set()).add(e.target)
    state: dict[str, int] = {}

    def visit(u: str, path: list[str]) -> None:
        state[u] = 1
        for v in sorted(graph.get(u, ())):
            if state.get(v) == 1:
                pytest.fail("import cycle: " + " -> ".join([*path[path.index(v):], v]))
            if v not in state:
                visit(v, [*path, v])
        state[u] = 2

    for u in sorted(graph):
        if u not in state:
            visit(u, [u])


def test_the_checker_sees_lazy_and_relative_imports():
    """The parser on a synthetic module: a function-level import and a relative one count."""
    code = "def f():\n    from attclf.report import tables\nfrom ..qp import solve_qp\n"
    tree = ast.parse(code)
    found = [n for node in ast.walk(tree) if isinstance(node, (ast.Import, ast.ImportFrom))
             for n in imported(node, "attclf.clf.layer", is_package=False)]
    assert sorted(found) == ["attclf.qp", "attclf.report"]
