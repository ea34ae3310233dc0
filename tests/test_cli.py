"""The CLI conventions: exit codes, --json on stdout only, clear errors, fast start-up."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from labctl.core.config import BUILTIN_BENCH

from .conftest import ROOT, run_labctl


def test_startup_imports_no_heavy_modules() -> None:
    # the whole app built (every command module imported, as `labctl --help` does)
    code = ("import sys, labctl.cli.app; labctl.cli.app.app; "
            "print(','.join(m for m in ('numpy', 'scipy', 'h5py', 'matplotlib', 'serial', "
            "'typer.rich_utils', 'rich.markdown') if m in sys.modules and "
            "type(sys.modules[m]).__name__ != '_LazyModule'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, check=True)
    assert out.stdout.strip() == ""


def test_a_command_imports_only_its_own_command_module() -> None:
    from labctl.cli.app import COMMANDS, command_of

    assert command_of(["--debug", "--wire-log", "w.log", "tune", "--verify"]) == "tune"
    assert command_of(["--wire-log=w.log", "runs", "list"]) == "runs"
    for argv in ([], ["--help"], ["-h", "tune"], ["--version"], ["tunee"]):
        assert command_of(argv) is None          # the whole app answers (help, suggestions)
    code = ("import json, sys; sys.argv = ['labctl', 'runs', 'list', '--help']\n"
            "from labctl.cli.app import main\n"
            "try:\n    main()\nexcept SystemExit:\n    pass\n"
            "print(json.dumps([m.rsplit('.', 1)[1] for m in sys.modules "
            "if m.startswith('labctl.cli.commands.')]), file=sys.stderr)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, check=True)
    loaded = set(json.loads(out.stderr.strip().splitlines()[-1]))
    assert "runs" in loaded and "list" in out.stdout
    assert not loaded & (set(COMMANDS.values()) - {"runs"})


def test_help_and_version() -> None:
    res = run_labctl("--help")
    assert res.returncode == 0
    for cmd in ("map", "path", "runs", "bench"):
        assert cmd in res.stdout
    res = run_labctl("--version")
    assert res.returncode == 0 and res.stdout.startswith("labctl ")


def test_bench_check_builtin_json() -> None:
    res = run_labctl("bench", "check", str(BUILTIN_BENCH), "--json")
    assert res.returncode == 0, res.stderr
    data = json.loads(res.stdout)
    assert data["valid"] and data["kind"] == "emulated"
    keys = {r["key"] for r in data["keys"]}
    assert "emulator.actuators.gains" in keys and "limits.max_drive" in keys


def test_bench_check_bad_file_exits_2_without_traceback(tmp_path: Path) -> None:
    f = tmp_path / "b.toml"
    f.write_text("[emulator]\nseed = -1\n")
    res = run_labctl("bench", "check", str(f))
    assert res.returncode == 2
    assert "emulator.seed" in res.stderr and str(f) in res.stderr
    assert "Traceback" not in res.stderr


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["map", "--k", "12"], "k"),
        (["map", "--gains", "1,0.8"], "--gains"),
        (["map", "--gains", "1,x,0.6"], "--gains"),
        (["map", "--resolution", "3"], "resolution"),
        (["map", "--figure-format", "bmp"], "--figure-format"),
        (["path", "--line", "1,2,3"], "line"),
        (["path", "--k", "abc"], "--k"),
        (["map", "--n", "4", "--k", "11"], "--n"),
    ],
)
def test_bad_option_values_exit_2(args: list[str], fragment: str, tmp_path: Path) -> None:
    res = run_labctl(*args, "--out", str(tmp_path))
    assert res.returncode == 2, res.stderr
    assert fragment in res.stderr
    assert "Traceback" not in res.stderr
    assert list(tmp_path.glob("*.h5")) == []  # nothing half-made for a refused input


def test_map_json_fields(tmp_path: Path) -> None:
    res = run_labctl("map", "--k", "11", "--gains", "1,0.8,0.6", "--resolution", "61",
                     "--out", str(tmp_path), "--json")
    assert res.returncode == 0, res.stderr
    data = json.loads(res.stdout)  # stdout holds the JSON and nothing else
    assert len(data["minima"]) == 4
    for m in data["minima"]:
        assert set(m) >= {"phi2", "phi3", "twr", "direction", "amplitude"}
        assert m["direction"] in (1, -1)
        assert 0 <= m["phi2"] < 2 * 3.1416 and m["twr"] < 1e-8
    strong = [m for m in data["minima"] if m["strong"]]
    assert sorted(m["direction"] for m in strong) == [-1, 1]
    assert Path(data["run_file"]).exists()
    assert str(tmp_path) in res.stderr  # the run file's path is printed on stderr too
    for f in data["figures"]:
        assert Path(f).exists() and Path(f).stat().st_size > 0
    assert data["line_twr_at"]["1"] == pytest.approx(0.144, abs=0.002)


def test_path_json_fields(tmp_path: Path) -> None:
    res = run_labctl("path", "--k", "11", "--out", str(tmp_path), "--json",
                     "--figure-format", "svg")
    assert res.returncode == 0, res.stderr
    data = json.loads(res.stdout)
    assert data["twr_at"]["1"] == pytest.approx(0, abs=1e-9)
    assert data["twr_at"]["-1"] == pytest.approx(0, abs=1e-9)
    assert data["twr_at"]["0"] == pytest.approx(1, abs=1e-9)
    # docs/waves.md: peak amplitude falls from 1.633 to 1.225 (-25%) along Eq. 27; RMS ~6%.
    assert data["peak_change_pct"]["min"] == pytest.approx(-25.0, abs=0.1)
    assert abs(data["rms_change_pct"]["min"]) < 10
    assert all(f.endswith((".svg", ".csv")) for f in data["figures"])


def test_error_messages_keep_square_brackets(tmp_path: Path) -> None:
    f = tmp_path / "b.toml"
    f.write_text("name = 'nothing'\n")
    res = run_labctl("bench", "check", str(f))
    assert res.returncode == 2
    # rich must not eat "[ports]" and "[emulator]" as markup
    assert "no [ports]" in res.stderr and "no [emulator] section" in res.stderr
