"""Issue 15: every option's resolved value is in the run file's ``parameters`` as
``{"name": {"value": ..., "units": ...}}`` (schema 2), with provenance; files of schema 1
(plain values) still read; units are spelled "N m"; refused starts leave no run file."""

from __future__ import annotations

import json
import math
from pathlib import Path

import h5py
import pytest
import typer

from labctl.cli.app import app
from labctl.cli.commands.common import option_params, parse_floats
from labctl.core.errors import InputError
from labctl.core.store.hdf5 import SCHEMA_VERSION, check_units
from labctl.core.store.reader import open_run
from labctl.core.store.writer import RunStore

from .conftest import run_labctl
from .helpers.old_layout import to_schema_1


def _stored(path: Path) -> dict:
    with h5py.File(path, "r") as f:
        return json.loads(f["entry/parameters/json"].asstr()[()])


def _commands(group: object, prefix: str = "") -> dict[str, object]:
    out = {}
    for name, cmd in getattr(group, "commands", {}).items():
        if hasattr(cmd, "commands"):  # a group (typer's click, whichever it is)
            out.update(_commands(cmd, f"{prefix}{name} "))
        else:
            out[prefix + name] = cmd
    return out


def test_every_option_of_every_command_gets_si_units_or_none() -> None:
    """The units table covers the options: a number without a unit suffix or a table
    entry would be stored as "1" silently, so every numeric default is checked to be SI
    (degrees and % converted) and text/flags/paths to have no units."""
    commands = _commands(typer.main.get_command(app))
    assert {"calibrate", "step-test", "move", "sweep", "sim solve"} <= set(commands)
    for cli_name, cmd in commands.items():
        options = {p.name: p.default for p in cmd.params
                   if p.name and not callable(p.default)}
        stored = option_params(options)
        for name, entry in stored.items():
            units = entry["units"]
            if units is not None:
                check_units(units, f"{cli_name} {name}")   # raises on deg, %, um, ...
        names = {n.removesuffix("_rad").removesuffix("_fraction").removesuffix("_m")
                 for n in stored}
        for name in options:
            assert name in stored or name.removesuffix("_deg").removesuffix("_pct") \
                .removesuffix("_um") in names


def test_degrees_and_percent_are_stored_in_si() -> None:
    got = option_params({"step_deg": "90,-45", "hold_s": 10.0, "max_overshoot": 10.0,
                         "kp": None, "out": Path("runs"), "json_out": False})
    assert got["step_rad"]["units"] == "rad"
    assert got["step_rad"]["value"] == pytest.approx([math.pi / 2, -math.pi / 4])
    assert got["hold_s"] == {"value": 10.0, "units": "s"}
    assert got["max_overshoot_fraction"] == {"value": pytest.approx(0.1), "units": "1"}
    assert got["out"] == {"value": "runs", "units": None}
    assert got["json_out"] == {"value": False, "units": None}
    assert got["kp"] == {"value": None, "units": None}


def test_calibrate_and_check_record_every_option(tmp_path: Path) -> None:
    r = run_labctl("calibrate", "--verify-points", "5", "--drive", "0.45", "--out", "runs",
                   "--json", cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr
    cal = json.loads(r.stdout)["run_file"]
    # stderr is a pipe here: the progress is plain lines, not a silent live bar
    assert any(ln.startswith("calibrate: 0/") for ln in r.stderr.splitlines()), r.stderr
    params = _stored(Path(tmp_path / "runs" / Path(cal).name))
    assert params["drive"] == {"value": 0.45, "units": "1"}
    assert params["verify_points"] == {"value": 5, "units": "1"}
    assert params["level"] == {"value": True, "units": None}
    # resolved once the bench was open: the nominal frequency, the settle time
    assert params["freq_hz"] == {"value": 28000.0, "units": "Hz"}
    assert params["settle_s"]["units"] == "s" and params["settle_s"]["value"] > 0
    r = run_labctl("calibrate", "--check", "--check-twr", "0.05", "--out", "runs", "--json",
                   cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr
    check = Path(json.loads(r.stdout)["run_file"])
    params = _stored(tmp_path / "runs" / check.name)
    assert params["check_twr"] == {"value": 0.05, "units": "1"}
    assert params["check_amplitude_fraction"] == {"value": pytest.approx(0.1), "units": "1"}
    rec = open_run(tmp_path / "runs" / check.name)
    assert rec.schema_version == SCHEMA_VERSION == 2
    assert rec.params["check_twr"] == 0.05 and rec.param_units["check_twr"] == "1"
    assert rec.default == "twr_check" and rec.nxdata["twr_check"].axes == ["u"]
    assert set(rec.software) == {"python", "numpy", "scipy"}
    assert rec.fpga["protocol"] and rec.fpga["firmware"] and rec.fpga["serial"]


def test_a_schema_1_file_still_shows_and_reports(tmp_path: Path) -> None:
    store = RunStore(tmp_path / "runs")
    with store.create("map", params={"k": 11, "span_hz": 1000.0}) as run:
        run.write_nxdata("torque", signal=("torque", [1.0, 2.0], "N*m"),
                         axes=[("u", [0.0, 1.0], "1")], default=True)
        run.set_results({"twr_min": 0.01}, key=["twr_min"])
    rec = open_run(run.path)
    assert rec.params == {"k": 11, "span_hz": 1000.0}
    assert rec.param_units == {"k": "1", "span_hz": "Hz"}
    assert rec.nxdata["torque"].units["torque"] == "N m"   # written as "N m"
    to_schema_1(run.path)
    with h5py.File(run.path, "r+") as f:   # as labctl 0.x wrote it
        f["entry/torque/torque"].attrs["units"] = "N*m"
    old = open_run(run.path)
    assert old.schema_version == 1 and old.params == {"k": 11, "span_hz": 1000.0}
    assert old.param_units == {} and old.nxdata["torque"].units["torque"] == "N m"
    r = run_labctl("runs", "show", str(run.path), "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["params"] == {"k": 11, "span_hz": 1000.0}
    r = run_labctl("runs", "show", str(run.path))
    assert r.returncode == 0 and "span_hz" in r.stderr, r.stderr
    html = tmp_path / "r.html"
    r = run_labctl("report", str(tmp_path / "runs"), "-o", str(html))
    assert r.returncode == 0, r.stderr
    assert run.path.name in html.read_text()


def test_step_test_without_a_calibration_says_where_and_leaves_no_file(tmp_path: Path
                                                                      ) -> None:
    from labctl.core.benchstate import BenchState
    from labctl.core.config import BUILTIN_BENCH, load_bench_file

    bench_id = load_bench_file(BUILTIN_BENCH).emulator.bench_id
    BenchState(tmp_path / "calibrated", bench_id).set(
        "calibration", {"line": {"s2": 0.3, "c2": 1.0, "s3": 0.3, "c3": 1.0}},
        source=tmp_path / "calibrated" / "c.h5")
    r = run_labctl("step-test", "--out", "elsewhere", cwd=tmp_path, timeout=60)
    assert r.returncode == 2, r.stderr
    assert "elsewhere/bench-state" in r.stderr and "--out calibrated" in r.stderr
    assert "Traceback" not in r.stderr
    assert not list(tmp_path.glob("elsewhere/*.h5"))


@pytest.mark.parametrize("option", ["--step-deg", "--gains", "--freqs", "--baseline"])
def test_a_bad_list_hints_a_value_of_its_own_option(option: str) -> None:
    with pytest.raises(InputError) as info:
        parse_floats("abc", option)
    hint = info.value.hint
    assert hint.startswith(f"e.g. {option} ")
    parse_floats(hint.split()[-1], option)      # the example itself is valid
    if option == "--step-deg":
        assert "1,0.8,0.6" not in hint          # not the gains' example (issue 15)


def test_plain_progress_speaks_at_least_every_period_in_one_long_step(capsys) -> None:
    """Issue 15: a long step (a resonance point, a sweep's wait) was 20-30 s of silence in
    a log: off a terminal the progress prints a line at least every period, also while one
    step runs."""
    import time

    from labctl.cli.commands.common import PlainProgress

    with PlainProgress(3, "sweep", every_s=0.1) as p:
        p.step("u = -1")
        time.sleep(0.45)            # one long step: no callback meanwhile
        p.step("u = 0")
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("sweep: ")]
    assert len(lines) >= 5, lines     # start, >= 3 ticks during the step, end
    assert lines[0].startswith("sweep: 0/3") and lines[-1].startswith("sweep: 2/3")
    assert any("(u = -1)" in ln and "ETA" in ln for ln in lines[1:-1])
