"""The layers' imports point one way and form no cycle (ARCHITECTURE.md, "Layers").

The graph is read from the source with ``ast`` (every ``import``, at module level or inside a
function, i.e. the "lazy" imports too), not from ``sys.modules``, so a test run's import order cannot
hide an edge.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE_DIRS = {"capo_rl": ROOT / "capo_rl", "capo_rl.envs": ROOT / "envs", "capo_rl.algos": ROOT / "algos",
                "capo_rl.benchmarks": ROOT / "benchmarks"}
"""setup.cfg's package_dir: envs/, algos/ and benchmarks/ install as capo_rl.envs, .algos, .benchmarks."""
CORE = ("capo_rl.optim", "capo_rl.objectives", "capo_rl.modules")
FORBIDDEN = {
    **{core: ("capo_rl.algos", "capo_rl.envs", "capo_rl.benchmarks") for core in CORE},
    "capo_rl.envs": ("capo_rl.algos", "capo_rl.benchmarks", *CORE),
    "capo_rl.algos": ("capo_rl.benchmarks",),
}
"""Layer -> the layers it must not import (benchmarks -> algos -> {core, envs}; the core and envs never meet)."""


def _module_files() -> dict[str, Path]:
    modules = {}
    for package, folder in PACKAGE_DIRS.items():
        for path in folder.rglob("*.py"):
            rel = path.relative_to(folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            if package == "capo_rl" and parts and parts[0] in ("envs", "algos", "benchmarks"):
                continue  # not part of the mapped tree
            modules[".".join([package, *parts])] = path
    return modules


MODULES = _module_files()


def _resolve(name: str) -> str | None:
    """The capo_rl module an import names (its longest prefix that is a module), else None."""
    while name:
        if name in MODULES:
            return name
        name = name.rpartition(".")[0]
    return None


def imports_of(module: str) -> set[str]:
    """The capo_rl modules ``module`` imports, anywhere in its source."""
    path = MODULES[module]
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{anchor}.{base}" if base else anchor
            names = [f"{base}.{alias.name}" for alias in node.names] + [base]
        for name in names:
            target = _resolve(name) if name.startswith("capo_rl") else None
            if target is not None and target != module:
                found.add(target)
    return found


GRAPH = {module: imports_of(module) for module in MODULES}


def _layer(module: str, layers) -> str | None:
    return next((layer for layer in layers if module == layer or module.startswith(layer + ".")), None)


def test_the_tree_is_read_whole():
    assert {"capo_rl.optim.interior_point", "capo_rl.envs.task", "capo_rl.algos.trainer",
            "capo_rl.benchmarks.paper.pipeline"} <= set(MODULES)
    assert "capo_rl.objectives.base" in GRAPH["capo_rl.objectives.capo"]  # the walker sees real edges


@pytest.mark.parametrize("layer", sorted(FORBIDDEN))
def test_no_layer_imports_upward(layer):
    bad = sorted(f"{m} -> {t}" for m, targets in GRAPH.items() if _layer(m, [layer])
                 for t in targets if _layer(t, FORBIDDEN[layer]))
    assert not bad, f"{layer} must not import {FORBIDDEN[layer]}: {bad}"


def _cycles() -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in GRAPH[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                components.append(sorted(component))

    for v in sorted(GRAPH):
        if v not in index:
            visit(v)
    return components


def test_no_two_modules_import_each_other():
    assert _cycles() == []


def test_the_cycle_finder_finds_a_cycle():
    """The oracle itself: a planted two-module cycle is found (then removed)."""
    GRAPH["capo_rl.optim.cg"].add("capo_rl.optim.interior_point")
    try:
        (component,) = _cycles()
        assert {"capo_rl.optim.cg", "capo_rl.optim.interior_point"} <= set(component)
    finally:
        GRAPH["capo_rl.optim.cg"].discard("capo_rl.optim.interior_point")
