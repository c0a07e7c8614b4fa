"""The package's import graph: no cycles, every import points down the layers (README "Design").

The graph is built with ``ast`` from the source files, so imports inside functions count as
much as module-level ones (a function-local import that only hides a cycle still closes it
here). Layers, top to bottom; a module may import its own layer and the layers below:

1. ``safeplatoon.__main__``, ``safeplatoon.cli`` (click wiring only)
2. ``safeplatoon.commands`` (one module per command)
3. ``safeplatoon.report`` (the sections of ``reproduce``'s report, its job runner and formatting)
4. ``safeplatoon.evaluation``
5. ``safeplatoon.marl``
6. ``safeplatoon.conformal``
7. ``safeplatoon.safety``
8. core: the package itself and its top-level modules (methods, presets, plotting) and
   ``safeplatoon.backends`` (the SUMO simulator beside the native one)
9. ``safeplatoon.rl`` (the RL environment over the platoon)
10. ``safeplatoon.loop`` (the closed loop: view, V2V filter, prediction, controllers, rollout, metrics)
11. ``safeplatoon.platoon`` (the platoon model: simulator, car-following models, scenarios, drivers)
12. ``safeplatoon.runtime`` (files, threads, progress, seeds, Ray; knows nothing of platoons)
13. ``safeplatoon.config`` (the one config and its sections)
14. ``safeplatoon.qp`` (the QP solver knows nothing of cars)

A new sub-package must be placed in :data:`LAYERS` (the test refuses an unplaced one).
Function-local imports of package modules are allowed only where they defer a heavy import
(:data:`DEFERRABLE`: matplotlib through ``plotting``, each command's stack from ``cli``, the
MAPPO stack and the numba QP solver for commands that do not need them).
"""

from __future__ import annotations

import ast
from collections.abc import Mapping
from pathlib import Path
from typing import NamedTuple

import pytest

PKG = "safeplatoon"
SRC = Path(__file__).resolve().parents[1] / "src" / PKG

# Top to bottom; a module's layer is the first entry whose prefix matches (core is the default
# for the package itself and its top-level modules).
LAYERS: tuple[tuple[str, ...], ...] = (
    ("safeplatoon.__main__", "safeplatoon.cli"),
    ("safeplatoon.commands",),
    ("safeplatoon.report",),
    ("safeplatoon.evaluation",),
    ("safeplatoon.marl",),
    ("safeplatoon.conformal",),
    ("safeplatoon.safety",),
    ("<core>", "safeplatoon.backends"),  # backends: the SUMO simulator beside the native one
    ("safeplatoon.rl",),
    ("safeplatoon.loop",),
    ("safeplatoon.platoon",),
    ("safeplatoon.runtime",),
    ("safeplatoon.config",),
    ("safeplatoon.qp",),
)
CORE = next(i for i, layer in enumerate(LAYERS) if "<core>" in layer)
# (importer prefix, imported prefix) pairs allowed inside a function: deferred heavy imports.
DEFERRABLE: tuple[tuple[str, str], ...] = (
    ("safeplatoon", "safeplatoon.plotting"),  # matplotlib only when a figure is drawn
    ("safeplatoon.cli", "safeplatoon.commands"),  # torch/numba/matplotlib only for the command run
    # the MAPPO stack and the numba QP solver only when a learned method or a layer is asked for
    ("safeplatoon.evaluation.controllers", "safeplatoon.marl"),
    ("safeplatoon.evaluation.controllers", "safeplatoon.safety"),
    ("safeplatoon.commands.simulate", "safeplatoon.safety"),
)


class Edge(NamedTuple):
    target: str
    local: bool  # inside a function body
    line: int


def _match(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def layer_of(module: str, layers: tuple[tuple[str, ...], ...] = LAYERS, core: int = CORE) -> int:
    for i, prefixes in enumerate(layers):
        if any(_match(module, p) for p in prefixes if p != "<core>"):
            return i
    if module.count(".") <= 1:  # the package itself and its top-level modules
        return core
    raise LookupError(f"{module} is in no layer: add its package to LAYERS")


def module_files(src: Path = SRC) -> dict[str, Path]:
    out = {}
    for f in sorted(src.rglob("*.py")):
        parts = (PKG, *f.relative_to(src).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = f
    return out


def import_graph(files: Mapping[str, Path]) -> dict[str, list[Edge]]:
    """Every import of a package module by each module, resolved to a module name
    (``from . import fused`` -> ``pkg.safety.fused``), with whether it sits in a function."""
    graph: dict[str, list[Edge]] = {}
    for mod, path in files.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        in_func = {
            id(sub)
            for node in ast.walk(tree)
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda)
            for sub in ast.walk(node)
        }
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        edges = []
        for node in ast.walk(tree):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base_name = ".".join([*base, *([node.module] if node.module else [])])
                else:
                    base_name = node.module or ""
                targets = [
                    f"{base_name}.{a.name}" if f"{base_name}.{a.name}" in files else base_name
                    for a in node.names
                ]
            for t in targets:
                if _match(t, PKG):
                    edges.append(Edge(t, id(node) in in_func, node.lineno))
        graph[mod] = edges
    return graph


def violations(
    graph: Mapping[str, list[Edge]],
    layers: tuple[tuple[str, ...], ...] = LAYERS,
    core: int = CORE,
    deferrable: tuple[tuple[str, str], ...] = DEFERRABLE,
) -> list[str]:
    """Upward imports, undeclared function-local imports and cycles, one line each."""
    out = []
    for mod, edges in graph.items():
        for e in edges:
            if e.target == mod:
                continue
            if layer_of(e.target, layers, core) < layer_of(mod, layers, core):
                out.append(f"{mod}:{e.line} imports {e.target} from a higher layer")
            if e.local and not any(_match(mod, a) and _match(e.target, b) for a, b in deferrable):
                out.append(f"{mod}:{e.line} imports {e.target} inside a function (not a declared deferral)")
    # cycles (depth-first search with colours; edges inside functions included)
    colour: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        colour[m] = 1
        stack.append(m)
        for e in graph.get(m, []):
            t = e.target
            if t == m or t not in graph:
                continue
            if colour.get(t) == 1:
                out.append("cycle: " + " -> ".join([*stack[stack.index(t):], t]))
            elif t not in colour:
                visit(t)
        stack.pop()
        colour[m] = 2

    for m in sorted(graph):
        if m not in colour:
            visit(m)
    return out


def test_every_module_has_a_layer() -> None:
    for mod in module_files():
        layer_of(mod)


def test_package_imports_point_down_without_cycles() -> None:
    graph = import_graph(module_files())
    assert len(graph) > 40 and sum(map(len, graph.values())) > 150  # the walk found the package
    assert violations(graph) == []


def test_report_layer_sits_between_commands_and_evaluation() -> None:
    graph = import_graph(module_files())
    assert layer_of("safeplatoon.commands.reproduce") < layer_of("safeplatoon.report.section") < layer_of(
        "safeplatoon.evaluation.claims")
    # reproduce reaches the evaluation through the report layer only
    reached = {e.target.split(".")[1] for e in graph["safeplatoon.commands.reproduce"]}
    assert reached & {"report", "evaluation"} == {"report"}
    assert not [m for m, es in graph.items() if _match(m, "safeplatoon.evaluation")
                for e in es if _match(e.target, "safeplatoon.report")]


def test_no_library_module_imports_cli_or_commands() -> None:
    graph = import_graph(module_files())
    bad = [
        (m, e.target)
        for m, edges in graph.items()
        if layer_of(m) > 1
        for e in edges
        if _match(e.target, "safeplatoon.cli") or _match(e.target, "safeplatoon.commands")
    ]
    assert bad == []


# ---- the checker itself, on tiny synthetic graphs and files
TOY = (("p.cli",), ("p.cmd",), ("<core>",), ("p.qp",))


def _toy(edges: dict[str, list[tuple[str, bool]]]) -> dict[str, list[Edge]]:
    return {m: [Edge(t, loc, 1) for t, loc in es] for m, es in edges.items()}


def test_checker_accepts_a_downward_graph() -> None:
    g = _toy({"p.cli": [("p.cmd.run", True)], "p.cmd.run": [("p.config", False)],
              "p.config": [("p.qp", False)], "p.qp": []})
    assert violations(g, TOY, 2, (("p.cli", "p.cmd"),)) == []


@pytest.mark.parametrize(
    ("edges", "needle"),
    [
        ({"p.config": [("p.cmd.run", False)], "p.cmd.run": []}, "from a higher layer"),
        ({"p.qp": [("p.config", False)], "p.config": []}, "from a higher layer"),
        ({"p.config": [("p.sim", False)], "p.sim": [("p.config", False)]},
         "cycle: p.config -> p.sim -> p.config"),
        ({"p.cmd.run": [("p.config", True)], "p.config": []}, "inside a function"),
    ],
)
def test_checker_refuses_a_violation(edges: dict[str, list[tuple[str, bool]]], needle: str) -> None:
    found = violations(_toy(edges), TOY, 2, (("p.cli", "p.cmd"),))
    assert any(needle in v for v in found), found


def test_graph_builder_sees_function_local_and_relative_imports(tmp_path: Path) -> None:
    (tmp_path / "sub").mkdir()
    (tmp_path / "__init__.py").write_text("")
    (tmp_path / "sub" / "__init__.py").write_text("from . import leaf\n")
    (tmp_path / "sub" / "leaf.py").write_text("def f():\n    from ..cli import main\n    return main\n")
    (tmp_path / "cli.py").write_text("from .sub.leaf import f\n")
    files = {
        PKG: tmp_path / "__init__.py",
        f"{PKG}.sub": tmp_path / "sub" / "__init__.py",
        f"{PKG}.sub.leaf": tmp_path / "sub" / "leaf.py",
        f"{PKG}.cli": tmp_path / "cli.py",
    }
    g = import_graph(files)
    assert g[f"{PKG}.sub"] == [Edge(f"{PKG}.sub.leaf", False, 1)]
    assert g[f"{PKG}.sub.leaf"] == [Edge(f"{PKG}.cli", True, 2)]
    found = violations(g, ((f"{PKG}.cli",), ("<core>",), (f"{PKG}.sub",)), 1)
    assert any("cycle" in v for v in found) and any("higher layer" in v for v in found), found
