"""`labctl runs list` and `labctl runs show`: tables on stderr, --json on stdout, exit codes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from labctl.cli.commands.runs import app
from labctl.core.store.writer import RunStore
from tests.helpers.children import default_signals

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def runs(tmp_path: Path) -> dict[str, Path]:
    """A run directory with a success, a failed and an incomplete (never closed) run."""
    store = RunStore(tmp_path / "runs")
    with store.create("map", params={"k": 11}, seed=5, command_line=["labctl", "map"]) as ok:
        s = ok.stream("captures", {"u": "1", "twr": "1"}, signal="twr", axes=["u"])
        s.append_many(u=np.linspace(-1, 1, 5), twr=np.linspace(0, 1, 5))
        ok.write_nxdata("twr_map", signal=("twr", np.zeros((3, 4)), "1"),
                        axes=[("phi2", np.arange(3.0), "rad"), ("phi3", np.arange(4.0), "rad")],
                        default=True)
        ok.set_results({"twr_min": 0.0123, "minima": [[1, 2]], "label": "[red]x[/]"},
                       key=["twr_min"])
    bad = store.create("calibrate")
    with pytest.raises(RuntimeError), bad:
        raise RuntimeError("capture timeout on sensor 2")
    yield {"dir": tmp_path / "runs", "ok": ok.path, "bad": bad.path,
           "killed": _killed_run(tmp_path / "runs", 3)}


def _killed_run(out: Path, points: int) -> Path:
    """Run tests/helpers/kill_writer.py, let it flush ``points`` points, then kill -9 it."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, str(ROOT / "tests" / "helpers" / "kill_writer.py"),
                             str(out)], env=env, stdout=subprocess.PIPE, text=True,
                            preexec_fn=default_signals)
    path = Path(proc.stdout.readline().split()[1])
    for _ in range(points):
        proc.stdout.readline()
    proc.kill()
    proc.wait(timeout=10)
    proc.stdout.close()
    return path


def test_list_json(runs: dict[str, Path]) -> None:
    res = CliRunner().invoke(app, ["list", str(runs["dir"]), "--json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert data["count"] == 3
    assert [r["name"] for r in data["runs"]] == sorted(r["name"] for r in data["runs"])
    by_proc = {r["procedure"]: r for r in data["runs"]}
    assert by_proc["map"]["status"] == "success"
    assert by_proc["map"]["key_results"] == {"twr_min": 0.0123}
    assert by_proc["map"]["duration_s"] >= 0 and by_proc["map"]["seed"] == 5
    assert by_proc["calibrate"]["status"] == "failed"
    assert "capture timeout" in by_proc["calibrate"]["message"]
    assert by_proc["killtest"]["status"] == "incomplete"
    assert by_proc["killtest"]["end_utc"] is None


def test_list_table_on_stderr(runs: dict[str, Path]) -> None:
    res = CliRunner().invoke(app, ["list", str(runs["dir"])], env={"COLUMNS": "160"})
    assert res.exit_code == 0
    assert res.stdout == ""  # human output goes to stderr
    for text in ("map", "calibrate", "success", "failed", "twr_min=0.0123", runs["ok"].name):
        assert text in res.stderr, text


def test_list_bad_and_default_dirs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    res = CliRunner().invoke(app, ["list", str(tmp_path / "nope")])
    assert res.exit_code == 2 and str(tmp_path / "nope") in res.stderr
    monkeypatch.chdir(tmp_path)  # no ./runs yet: an empty list, not an error
    res = CliRunner().invoke(app, ["list", "--json"])
    assert res.exit_code == 0 and json.loads(res.stdout)["count"] == 0


def test_show_json_success(runs: dict[str, Path]) -> None:
    res = CliRunner().invoke(app, ["show", str(runs["ok"]), "--json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert data["status"] == "success" and data["incomplete"] is False
    assert data["procedure"] == "map" and data["params"] == {"k": 11}
    assert data["command_line"] == ["labctl", "map"]
    assert data["default"] == "twr_map"
    cap = data["nxdata"]["captures"]
    assert cap["points"] == 5 and cap["datasets"]["u"]["units"] == "1"
    assert data["nxdata"]["twr_map"]["datasets"]["phi2"] == {"shape": [3], "dtype": "float64",
                                                            "units": "rad"}


def test_show_incomplete_flagged(runs: dict[str, Path]) -> None:
    with h5py.File(runs["killed"], "r") as f:  # what a killed run leaves: status attr "running"
        assert f["entry"].attrs["status"] == b"running"
    res = CliRunner().invoke(app, ["show", str(runs["killed"]), "--json"])
    data = json.loads(res.stdout)
    assert data["status"] == "incomplete" and data["incomplete"] is True
    assert data["nxdata"]["captures"]["points"] >= 3
    res = CliRunner().invoke(app, ["show", str(runs["killed"])], env={"COLUMNS": "160"})
    assert res.exit_code == 0 and "INCOMPLETE" in res.stderr and "did not finish" in res.stderr


def test_show_human(runs: dict[str, Path]) -> None:
    res = CliRunner().invoke(app, ["show", str(runs["ok"])], env={"COLUMNS": "160"})
    assert res.exit_code == 0 and res.stdout == ""
    for text in ("procedure", "map", "success", "twr_map", "phi2", "rad", "twr_min", "seed",
                 "[red]x[/]"):  # data text is shown literally, not as markup
        assert text in res.stderr, text
    res = CliRunner().invoke(app, ["show", str(runs["bad"])], env={"COLUMNS": "160"})
    assert res.exit_code == 0 and "FAILED" in res.stderr and "capture timeout" in res.stderr


def test_show_bad_paths_exit_2(tmp_path: Path) -> None:
    missing = tmp_path / "missing.h5"
    res = CliRunner().invoke(app, ["show", str(missing)])
    assert res.exit_code == 2 and str(missing) in res.stderr
    junk = tmp_path / "junk.h5"
    junk.write_text("hello")
    res = CliRunner().invoke(app, ["show", str(junk), "--json"])
    assert res.exit_code == 2 and "not an HDF5 file" in res.stderr and res.stdout == ""


def test_killed_run_through_real_cli(tmp_path: Path) -> None:
    """End to end: a kill -9'd writer, then `python -m labctl runs show/list` in a subprocess."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    path = _killed_run(tmp_path, 5)
    show = subprocess.run([sys.executable, "-m", "labctl", "runs", "show", str(path), "--json"],
                          env=env, capture_output=True, text=True, timeout=60)
    assert show.returncode == 0, show.stderr
    data = json.loads(show.stdout)
    assert data["status"] == "incomplete" and data["incomplete"] is True
    assert data["nxdata"]["captures"]["points"] >= 5
    listing = subprocess.run([sys.executable, "-m", "labctl", "runs", "list", str(tmp_path)],
                             env=env, capture_output=True, text=True, timeout=60)
    assert listing.returncode == 0 and "incomplete" in listing.stderr
    bad = subprocess.run([sys.executable, "-m", "labctl", "runs", "show",
                          str(tmp_path / "x.h5")], env=env, capture_output=True, text=True,
                         timeout=60)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert str(tmp_path / "x.h5") in bad.stderr


def test_runs_module_imports_no_heavy_modules() -> None:
    code = ("import sys, labctl.cli.commands.runs; "
            "print(','.join(m for m in ('numpy', 'h5py', 'scipy', 'matplotlib') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, check=True)
    assert out.stdout.strip() == ""


def test_list_at_80_columns_keeps_every_value_whole(tmp_path: Path) -> None:
    """Issue 15: at 80 columns (piped) `runs list` folded `operating_hz=28035` into
    `operating_hz=2` / `035,`. Every line fits 80 columns, and every file name and every
    key result appears whole on one line."""
    store = RunStore(tmp_path / "runs")
    values = {"operating_hz": 28035.0, "split_hz": 20.0267, "twr_at_minus_one": 0.14423,
              "swr_inverse_fit_residual": 0.000123456, "label": "a fairly long label text"}
    names = []
    for proc in ("resonance", "calibrate-check"):
        with store.create(proc, params={}) as run:
            run.set_results(values, key=list(values))
        names.append(run.path.name)
    for width in ("80", "200"):
        res = CliRunner().invoke(app, ["list", str(tmp_path / "runs")],
                                 env={"COLUMNS": width})
        assert res.exit_code == 0, res.output
        lines = res.stderr.splitlines()
        assert all(len(ln) <= int(width) for ln in lines), lines
        for text in names + ["operating_hz=28035", "split_hz=20.0267", "twr_at_minus_one=0.14423",
                             "swr_inverse_fit_residual=0.000123456",
                             "label=a fairly long label text"]:
            assert any(text in ln for ln in lines), (width, text, lines)
