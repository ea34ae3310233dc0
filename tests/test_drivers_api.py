"""The drivers' public names: listed in drivers/__init__.py, resolved lazily, the only ones
procedures import."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import drivers

from .conftest import ROOT


def test_every_public_name_resolves() -> None:
    assert sorted(drivers.__all__) == sorted(drivers._HOME)
    for name in drivers.__all__:
        assert getattr(drivers, name) is not None
    assert set(drivers.__all__) <= set(dir(drivers))


def test_importing_drivers_stays_light() -> None:
    code = ("import sys, drivers; from drivers import protocol; "
            "print(','.join(m for m in ('drivers.bench', 'drivers.transport', 'drivers.fpga', "
            "'serial', 'threading') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, check=True)
    assert out.stdout.strip() == ""


def private_driver_imports(path: Path) -> list[str]:
    """Imports of ``path`` that reach past the drivers' public names."""
    bad = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            bad += [a.name for a in node.names if a.name.startswith("drivers.")]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module.startswith("drivers."):
                bad.append(node.module)
            elif node.module == "drivers":
                bad += [f"drivers.{a.name}" for a in node.names
                        if a.name not in drivers.__all__]
    return bad


def test_procedures_import_only_the_public_names() -> None:
    bad = {str(p.relative_to(ROOT)): private_driver_imports(p)
           for p in sorted((ROOT / "procedures").glob("*.py"))}
    assert {k: v for k, v in bad.items() if v} == {}


def test_the_checker_sees_a_private_import(tmp_path: Path) -> None:
    f = tmp_path / "p.py"
    f.write_text("from drivers import LoopSettings, protocol\nfrom drivers.fpga import Fpga\n"
                 "import drivers.limits\n")
    assert sorted(private_driver_imports(f)) == ["drivers.fpga", "drivers.limits",
                                                 "drivers.protocol"]


def mypy(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mypy", "--follow-imports=silent", str(path)],
                          capture_output=True, text=True, cwd=ROOT, timeout=600)


def test_a_fake_bench_is_a_bench_to_the_type_checker(tmp_path: Path) -> None:
    fake = ROOT / "tests" / "helpers" / "fake_bench.py"
    r = mypy(fake)
    assert r.returncode == 0, r.stdout + r.stderr
    bad = tmp_path / "fake_bench_without_enable.py"
    bad.write_text(fake.read_text().replace("    def enable(self)", "    def enable_all(self)"))
    r = mypy(bad)
    assert r.returncode == 1 and 'amplifiers: expected "BenchAmplifiers"' in r.stdout, r.stdout


def test_a_fake_bench_drives_a_procedure() -> None:
    from procedures.capture import energise

    from .helpers.fake_bench import FakeBench

    bench = FakeBench()
    energise(bench)
    assert bench.amplifiers.enabled and bench.fpga.outputs
