"""The one seam: drivers and procedures never import the simulator; sim never imports procedures."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

FORBIDDEN = {
    "drivers": {"sim", "procedures", "labctl.cli.commands", "labctl.cli"},
    "procedures": {"sim", "labctl.cli.commands", "labctl.cli"},
    "sim": {"procedures"},
}


def imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def violations(package: str) -> list[str]:
    bad = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for name in imported_modules(path):
            for forbidden in FORBIDDEN[package]:
                if name == forbidden or name.startswith(forbidden + "."):
                    bad.append(f"{path.relative_to(ROOT)} imports {name}")
    return bad


def test_drivers_do_not_import_sim_or_procedures() -> None:
    assert violations("drivers") == []


def test_procedures_do_not_import_sim() -> None:
    assert violations("procedures") == []


def test_sim_does_not_import_procedures() -> None:
    assert violations("sim") == []


def test_checker_catches_a_violation(tmp_path: Path) -> None:
    f = tmp_path / "x.py"
    f.write_text("import os\nfrom sim.emulator import truth\nimport sim\n")
    assert {"sim.emulator", "sim", "os"} == imported_modules(f)
