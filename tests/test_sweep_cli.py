"""``labctl sweep`` on the command line: refusals, the --nominal run, its outputs, --resume."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from labctl.core.benchstate import BenchState
from labctl.core.config import parse_bench
from labctl.core.store.reader import open_run
from labctl.core.store.writer import RunStore
from labctl.core.wavemap import EQ27
from procedures.sweep import SweepParams, sweep

from .conftest import run_labctl
from .helpers.old_layout import to_schema_1
from .test_calibrate import emulated
from .test_sweep import BENCH, SETS

FAST = ["--points", "9", "--window", "0.5"]


def _bench(tmp_path: Path) -> Path:
    path = tmp_path / "b.toml"
    path.write_text(BENCH.format(**SETS["A"]))
    return path


def test_u_outside_range_is_refused_before_the_bench_opens(tmp_path: Path) -> None:
    res = run_labctl("sweep", "--bench", str(_bench(tmp_path)), "--out", str(tmp_path / "r"),
                     "--u-min", "-1.5", "--nominal")
    assert res.returncode == 2, res.stderr
    assert "--u-min -1.5 is outside [-1, 1]" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "r").exists()


def test_no_calibration_says_what_to_do(tmp_path: Path) -> None:
    out = tmp_path / "r"
    res = run_labctl("sweep", "--bench", str(_bench(tmp_path)), "--out", str(out), *FAST)
    assert res.returncode == 2, res.stderr
    assert "no calibration" in res.stderr
    assert "labctl calibrate" in res.stderr and "--nominal" in res.stderr
    assert not list(out.glob("*.h5"))            # refused before a run file was made


def test_nominal_sweep_outputs_and_bench_state(tmp_path: Path) -> None:
    bench = _bench(tmp_path)
    out = tmp_path / "r"
    res = run_labctl("sweep", "--bench", str(bench), "--out", str(out), "--nominal", "--json",
                     *FAST)
    assert res.returncode == 0, res.stderr
    data = json.loads(res.stdout)
    lo, hi = data["dead_zone_u"]
    assert lo < 0 < hi
    sign = {"+1": 1, "-1": -1}
    assert data["proxy_fit_constrained"] is True and "issue 15" in data["proxy_fit_note"]
    for d in ("+1", "-1"):
        fit = data["proxy"][d]
        assert {"alpha0", "alpha1", "alpha2", "alpha0_sigma", "alpha1_sigma",
                "alpha2_sigma", "at_bound"} <= set(fit)
        # physical signs (issue 15); the unconstrained fit only as the flagged diagnostic
        assert sign[d] * fit["alpha0"] >= 0 and fit["alpha1"] >= 0 and fit["alpha2"] >= 0
        diag = data["proxy_unconstrained"][d]
        assert diag["constrained"] is False and diag["sign_differs"] == bool(
            diag["unphysical"]) == (diag["alpha1"] < 0 or diag["alpha2"] < 0
                                    or sign[d] * diag["alpha0"] < 0)
    phys = data["physical"]
    assert {"c0_Nm", "c1_Nms", "c2_Nms2", "c0_sigma_Nm", "c1_sigma_Nms",
            "c2_sigma_Nms2"} <= set(phys)
    assert data["points"] == 9 and data["calibration"].startswith("Eq. 27")
    assert all(Path(f).exists() for f in data["figures"])
    # the friction model is where a controller design reads it, naming this run
    bench_id = parse_bench(bench.read_text(), "b").emulator.bench_id
    entry = BenchState(out, bench_id).get("friction")
    assert entry["c1"] == phys["c1_Nms"] and entry["dead_zone_u"] == [lo, hi]
    assert entry["proxy_fit_constrained"] is True and entry["proxy"] == data["proxy"]
    assert Path(entry["source"]).name == Path(data["run_file"]).name
    # raw encoder logs in the run file, every point
    with h5py.File(data["run_file"], "r") as f:
        enc = f["entry/encoder"]
        assert set(np.unique(enc["point"][:])) == set(range(9))
        assert enc["counts"].attrs["units"] == b"1"
        assert f["entry/points"].attrs["points"] == 9
    again = run_labctl("sweep", "--bench", str(bench), "--out", str(out),
                       "--resume", data["run_file"])
    assert again.returncode == 2 and "nothing to resume" in again.stderr


@pytest.mark.parametrize(("done", "old"), [(3, True), (7, False)])
def test_cli_resumes_an_aborted_sweep(tmp_path: Path, done: int, old: bool) -> None:
    """Resumed after 3 of 7 points, or after all 7 (killed before the fits: issue 14); the
    first from a file of the previous run-file schema (plain parameters: issue 15)."""
    bench = _bench(tmp_path)
    out = tmp_path / "r"
    params = SweepParams(points=7, freq_hz=28000.0, window_s=0.5)
    with emulated(bench.read_text(), out) as (b, _h):
        b.fpga.load_calibration({"line": {"s2": EQ27.s2, "c2": EQ27.c2, "s3": EQ27.s3,
                                          "c3": EQ27.c3}})
        run = RunStore(out).create("sweep", params={**params.as_dict(), "nominal": True},
                                   bench={}, bench_id=b.bench_id)
        n = [0]

        def fault(_msg: str) -> None:
            n[0] += 1
            if n[0] == done:
                raise KeyboardInterrupt

        try:
            with run:
                sweep(b, run, params, progress=fault)
        except KeyboardInterrupt:
            pass
    assert open_run(run.path).status == "aborted"
    if old:
        to_schema_1(run.path)
        assert open_run(run.path).schema_version == 1
    res = run_labctl("sweep", "--bench", str(bench), "--out", str(out), "--resume",
                     str(run.path), "--json")
    assert res.returncode == 0, res.stderr
    data = json.loads(res.stdout)
    assert data["points"] == 7 and data["resumed_points"] == done
    assert all(Path(f).exists() for f in data["figures"]) and data["friction_stored"]
    bench_id = parse_bench(bench.read_text(), "b").emulator.bench_id
    entry = BenchState(out, bench_id).get("friction")
    assert entry is not None and Path(entry["source"]).name == Path(data["run_file"]).name
    rec = open_run(data["run_file"])
    assert rec.links["resumed_from"].name == run.path.name
    pts = rec.data("points")
    assert np.allclose(pts["u"], np.linspace(-1, 1, 7))


def test_a_sweep_run_from_before_the_constrained_proxy_still_shows(tmp_path: Path) -> None:
    """Run files written before issue 15 have no proxy_fit_constrained / proxy_unconstrained
    (their "proxy" is the unconstrained fit): `runs show` and `report` read them as before."""
    from typer.testing import CliRunner

    from labctl.cli.app import app

    old_proxy = {"alpha0": 0.2187, "alpha1": -0.4759, "alpha2": 0.5230, "alpha0_sigma": 0.13,
                 "alpha1_sigma": 0.28, "alpha2_sigma": 0.14, "points": 10, "rms": 0.063,
                 "speed_range_rad_s": [0.27, 1.66]}
    run = RunStore(tmp_path / "runs").create("sweep", params={}, bench={}, bench_id="emu-x")
    with run:
        run.set_results({"dead_zone_u": [-0.15, 0.15], "proxy": {"+1": old_proxy,
                                                                 "-1": None},
                         "physical": {"c0_Nm": 3.06e-6, "c0_sigma_Nm": 4e-8,
                                      "c1_Nms": 1.53e-5, "c1_sigma_Nms": 1e-7,
                                      "c2_Nms2": 5.09e-6, "c2_sigma_Nms2": 5e-8},
                         "points": 21, "notes": []},
                        key=["physical.c0_Nm", "physical.c1_Nms", "physical.c2_Nms2", "points"])
    rec = open_run(run.path)
    assert "proxy_fit_constrained" not in rec.results and rec.status == "success"
    shown = CliRunner().invoke(app, ["runs", "show", str(run.path), "--json"])
    assert shown.exit_code == 0, shown.output
    assert json.loads(shown.stdout)["results"]["proxy"]["+1"]["alpha1"] == -0.4759
    page = tmp_path / "r.html"
    rep = CliRunner().invoke(app, ["report", str(run.path), "--output", str(page)])
    assert rep.exit_code == 0, rep.output
    assert "1.53e-05" in page.read_text() or "15.3" in page.read_text()
