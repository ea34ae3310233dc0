"""The layers of the project and the absence of import cycles, from an AST import graph.

Every import counts, at any nesting level: module top level, function bodies and
``if TYPE_CHECKING:`` blocks alike (a function-level import still couples the layers, and
still closes a cycle the day it runs). ``from pkg import name`` is an import of the module
``pkg.name`` when that is a module or subpackage of the project, else of ``pkg``; relative
imports are resolved against the importing module. Only the project packages are in the
graph (benchmarks and tests may import anything).

Layers (issue 11): core (``labctl.core`` and ``labctl/__init__.py``) <- drivers <- procedures,
and sim beside the drivers; the CLI (``labctl.cli``) on top.
"""

from __future__ import annotations

import ast
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("labctl", "drivers", "procedures", "sim")
#: The only drivers modules the simulator may use: the wire format and the FPGA's loop law.
SIM_DRIVERS = frozenset({"drivers.protocol", "drivers.codec", "drivers.framing",
                         "drivers.looplaw"})


@dataclass(frozen=True)
class Edge:
    """One import: ``source`` imports ``target`` at ``path:line``."""

    source: str
    target: str
    path: str
    line: int

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: {self.source} imports {self.target}"


def project_modules(root: Path) -> dict[str, Path]:
    """Dotted module name -> file, for every module of the project packages under ``root``."""
    modules: dict[str, Path] = {}
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join(parts)] = path
    return modules


def _is_project(name: str) -> bool:
    return name.split(".", 1)[0] in PACKAGES


def _base(node: ast.ImportFrom, module: str, is_package: bool) -> str:
    """The absolute module an ``ImportFrom`` names (relative imports resolved)."""
    if node.level == 0:
        return node.module or ""
    package = module if is_package else module.rpartition(".")[0]
    for _ in range(node.level - 1):
        package = package.rpartition(".")[0]
    return f"{package}.{node.module}" if node.module else package


def imports_of(path: Path, module: str, modules: dict[str, Path]) -> Iterator[tuple[str, int]]:
    """(imported project module, line) for every import statement in the file."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    is_package = path.name == "__init__.py"
    for node in ast.walk(tree):  # every nesting level: functions, TYPE_CHECKING, try blocks
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            base = _base(node, module, is_package)
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                yield (sub if sub in modules else base), node.lineno


def import_graph(root: Path) -> list[Edge]:
    """Every import of a project module by a project module under ``root``."""
    modules = project_modules(root)
    edges = []
    for module, path in modules.items():
        rel = path.relative_to(root).as_posix()
        for target, line in imports_of(path, module, modules):
            if _is_project(target) and target != module:
                edges.append(Edge(module, target, rel, line))
    return edges


def _under(name: str, *prefixes: str) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def _is_core(name: str) -> bool:
    return name == "labctl" or _under(name, "labctl.core")


#: Rule name -> (the modules it constrains, the imports it allows them).
RULES: dict[str, tuple[Callable[[str], bool], Callable[[str], bool]]] = {
    "core imports no cli, drivers, procedures or sim": (
        _is_core, lambda t: not _under(t, "labctl.cli", "drivers", "procedures", "sim")),
    "core does not import the users' re-export labctl.store": (
        _is_core, lambda t: not _under(t, "labctl.store")),
    "drivers import only core and drivers": (
        lambda s: _under(s, "drivers"), lambda t: _is_core(t) or _under(t, "drivers")),
    "procedures import core, the drivers' public names and procedures": (
        lambda s: _under(s, "procedures"),
        lambda t: _is_core(t) or t == "drivers" or _under(t, "procedures")),
    "sim imports core, sim and only the drivers' wire format and loop law": (
        lambda s: _under(s, "sim"),
        lambda t: _is_core(t) or _under(t, "sim") or t in SIM_DRIVERS),
}


def violations(rule: str, edges: list[Edge]) -> list[str]:
    constrained, allowed = RULES[rule]
    return [str(e) for e in edges if constrained(e.source) and not allowed(e.target)]


def cycles(edges: list[Edge]) -> list[list[str]]:
    """The import cycles: strongly connected components of more than one module (Tarjan)."""
    graph: dict[str, set[str]] = {}
    for e in edges:
        graph.setdefault(e.source, set()).add(e.target)
        graph.setdefault(e.target, set())
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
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
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(found)


@pytest.fixture(scope="module")
def project_edges() -> list[Edge]:
    return import_graph(ROOT)


@pytest.mark.parametrize("rule", list(RULES))
def test_layer_rule(rule: str, project_edges: list[Edge]) -> None:
    assert violations(rule, project_edges) == []


def test_no_import_cycles(project_edges: list[Edge]) -> None:
    assert cycles(project_edges) == []


# -- the checks themselves, on a planted tree -----------------------------------------------------
def plant(root: Path, files: dict[str, str]) -> list[Edge]:
    """A fake project under ``root`` (every package gets an ``__init__.py``); its graph."""
    for package in PACKAGES:
        (root / package).mkdir(exist_ok=True)
        (root / package / "__init__.py").touch()
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        for parent in path.relative_to(root).parents:
            if parent != Path("."):
                (root / parent / "__init__.py").touch()
        path.write_text(text)
    return import_graph(root)


CLEAN = {
    "labctl/core/errors.py": "import os\n",
    "labctl/core/store/reader.py": "from labctl.core.errors import InputError\n",
    "labctl/store.py": "from labctl.core.store.reader import open_run\n",
    "labctl/cli/app.py": "import procedures.sweep\nimport sim.device\nimport drivers.bench\n",
    "drivers/__init__.py": "from drivers.bench import Bench\n",
    "drivers/bench.py": "from labctl.core.errors import InputError\nfrom . import protocol\n",
    "drivers/protocol.py": "import struct\n",
    "procedures/sweep.py": "from drivers import Bench\nimport drivers\n"
                           "from labctl.core import errors\n",
    "sim/device.py": "from drivers.protocol import X\nfrom drivers import framing\n"
                     "import sim.plant\n",
    "sim/plant.py": "from labctl.core.errors import InputError\n",
    "drivers/framing.py": "",
}


def test_the_planted_clean_tree_passes(tmp_path: Path) -> None:
    edges = plant(tmp_path, CLEAN)
    assert {rule: violations(rule, edges) for rule in RULES} == {rule: [] for rule in RULES}
    assert cycles(edges) == []


def test_imports_are_resolved_at_every_level(tmp_path: Path) -> None:
    edges = plant(tmp_path, {
        "drivers/bench.py": "",
        "drivers/fpga.py": "",
        "procedures/x.py": (
            "from typing import TYPE_CHECKING\n"
            "if TYPE_CHECKING:\n    from drivers import bench\n"
            "def f():\n    from drivers import Bench\n"
            "class C:\n    def g(self):\n        import drivers.fpga\n"
            "from . import y\nfrom .y import z\n"),
        "procedures/y.py": "",
        "procedures/sub/__init__.py": "from .. import y\nfrom . import w\n",
        "procedures/sub/w.py": "from ..y import z\n",
    })
    got = {(e.source, e.target, e.line) for e in edges if e.source.startswith("procedures.")}
    assert got == {("procedures.x", "drivers.bench", 3), ("procedures.x", "drivers", 5),
                   ("procedures.x", "drivers.fpga", 8), ("procedures.x", "procedures.y", 9),
                   ("procedures.x", "procedures.y", 10), ("procedures.sub", "procedures.y", 1),
                   ("procedures.sub", "procedures.sub.w", 2),
                   ("procedures.sub.w", "procedures.y", 1)}


PLANTED = {
    "core imports no cli, drivers, procedures or sim": {
        "labctl/core/config.py": "def f():\n    from sim.emulator import truth\n"},
    "core does not import the users' re-export labctl.store": {
        "labctl/core/waves.py": "from typing import TYPE_CHECKING\n"
                                "if TYPE_CHECKING:\n    from labctl.store import RunRecord\n"},
    "drivers import only core and drivers": {
        "drivers/fpga.py": "def f():\n    import procedures.sweep\n"},
    "procedures import core, the drivers' public names and procedures": {
        "drivers/bench.py": "", "procedures/tf.py": "from drivers import bench\n"},
    "sim imports core, sim and only the drivers' wire format and loop law": {
        "sim/emulator.py": "from drivers.bench import SerialBench\n"},
}


@pytest.mark.parametrize("rule", list(RULES))
def test_each_rule_catches_a_planted_violation(rule: str, tmp_path: Path) -> None:
    edges = plant(tmp_path, {**CLEAN, **PLANTED[rule]})
    bad = violations(rule, edges)
    assert len(bad) == 1
    others = [r for r in RULES if r != rule and violations(r, edges)]
    assert others == []  # each planted violation breaks its own rule only


def test_the_cycle_detector_catches_a_function_level_cycle(tmp_path: Path) -> None:
    edges = plant(tmp_path, {
        **CLEAN,
        "labctl/core/store/writer.py": "from labctl.core.benchstate import BenchState\n",
        "labctl/core/benchstate.py": "def f():\n    from labctl.core.store import writer\n",
        "labctl/core/a.py": "import labctl.core.b\n",
        "labctl/core/b.py": "import labctl.core.c\n",
        "labctl/core/c.py": "from . import a\n",
    })
    assert cycles(edges) == [["labctl.core.a", "labctl.core.b", "labctl.core.c"],
                             ["labctl.core.benchstate", "labctl.core.store.writer"]]
