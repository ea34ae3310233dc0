"""Issue 17, the levitation gap: estimated from what the sensors measured (the film table's
lift balance with the bench file's rotor mass), judged by the emulator's true gap.

The emulator computes its gap from the same film table, so the planted errors are what
keeps the check from being circular: actuator gains and phase lags (the drive that makes a
wave is unknown to the tool) and sensor gain errors within the bench file's stated
``[sensors] gain_tolerance`` (the measured amplitudes are off by them; the stated range of
the truth must hold them). The truth is read after the command ended, on a path driven
again, once the ring has settled.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from drivers.bench import SerialBench
from labctl.cli.benchctx import emulated_or_real
from labctl.cli.gapmodel import film_table, gap_model, tolerances
from labctl.core.benchstate import BenchState
from labctl.core.config import parse_bench
from labctl.core.errors import InputError
from labctl.core.store.writer import RunStore
from procedures.calibrate import CalibrateParams, calibrate
from procedures.capture import capture_current
from procedures.closedloop import energise_calibrated
from procedures.gap import LEVEL_RTOL, check_level

from .conftest import run_labctl

FREQ = 28000.0
#: realised sensor gains of seed 5 at gain_error 0.04: 1.0170, 0.9524, 0.9540 (rms error
#: 3.9 %, mean -2.6 %): inside the stated rms tolerance of 0.05
PLANTED = """
[emulator]
seed = 5
[emulator.actuators]
gains = [1.0, 0.8, 0.6]
phase_lags_deg = [0.0, 30.0, -40.0]
[emulator.ring]
freq_offset_Hz = 0.0
[emulator.sensors]
gain_error = 0.04
[emulator.rotor]
mass_kg = {mass}
"""
STATED = """
[stator]
k = 11
[rotor]
mass_kg = {mass}
[sensors]
gain_tolerance = 0.05
"""


def _true_gaps(bench, handle, us) -> list[float]:
    """Drive each u of the loaded path, let the ring settle (device-timed), read the truth."""
    out = []
    for u in us:
        bench.fpga.ramp_to_u(float(u))
        capture_current(bench, 11, settle_s=0.05)
        out.append(float(handle.truth()["gap_m"]))
    return out


@pytest.mark.parametrize("mass", [0.015, 0.03, 0.06])
def test_gap_estimate_within_5_percent_of_the_truth_over_the_drive_range(
        tmp_path: Path, mass: float) -> None:
    loaded = parse_bench(STATED.format(mass=mass) + PLANTED.format(mass=mass), "t.toml")
    table = film_table(dict(loaded.config.stator), None)
    model = gap_model(table, mass, FREQ)
    tol = tolerances(loaded, FREQ, None)
    with emulated_or_real(loaded, quiet=True) as (url, _amp, handle), \
            SerialBench(loaded.config, fpga_url=url, handle_signals=False) as bench:
        gains = np.asarray(handle.truth()["params"]["sensor_gains"])
        assert math.sqrt(np.mean((gains - 1) ** 2)) <= 0.05      # within the stated tolerance
        assert abs(gains.mean() - 1) > 0.02                        # and visibly off
        for drive in (0.25, 0.8):                                 # the drive range
            run = RunStore(tmp_path).create("calibrate", params={}, bench={},
                                            bench_id=bench.bench_id)
            with run:
                result = calibrate(bench, run, CalibrateParams(
                    freq_hz=FREQ, drive=drive, verify_points=3, verify_before=False),
                    gap_model=model, gap_tolerances=tol)
            est = result.gap
            assert est is not None and est.status == ["ok"] * 3
            truth = _true_gaps(bench, handle, est.u)
            for g, lo, hi, t in zip(est.gap_m, est.low_m, est.high_m, truth, strict=True):
                assert abs(g / t - 1) <= 0.05, (mass, drive, g, t)
                assert lo <= t <= hi, (mass, drive, lo, t, hi)   # the stated range holds it
            # measured (mass 0.03): drive 0.25 -1.6..-0.3 %, drive 0.8 -1.1..-0.2 %
            assert set(est.gap_at()) == {"-1", "0", "1"}


def test_gap_estimate_off_the_film_table_frequency(tmp_path: Path) -> None:
    """At a drive frequency other than the table's (the built-in bench runs at its measured
    resonance, not the nominal 28 kHz) the gap follows the table's similarity: judged by
    the truth on a ring resonant 300 Hz above the table's frequency (a mapping of the gap
    range the wrong way round once made every such gap a touch-down)."""
    freq = FREQ + 300.0
    text = (STATED.format(mass=0.03) + PLANTED.format(mass=0.03)).replace(
        "freq_offset_Hz = 0.0", "freq_offset_Hz = 300.0")
    loaded = parse_bench(text, "t.toml")
    model = gap_model(film_table(dict(loaded.config.stator), None), 0.03, freq)
    with emulated_or_real(loaded, quiet=True) as (url, _amp, handle), \
            SerialBench(loaded.config, fpga_url=url, handle_signals=False) as bench:
        run = RunStore(tmp_path).create("calibrate", params={}, bench={},
                                        bench_id=bench.bench_id)
        with run:
            result = calibrate(bench, run, CalibrateParams(
                freq_hz=freq, drive=0.5, verify_points=3, verify_before=False),
                gap_model=model, gap_tolerances=tolerances(loaded, freq, None))
        est = result.gap
        assert est is not None and est.status == ["ok"] * 3, est.status
        truth = _true_gaps(bench, handle, est.u)
        for g, lo, hi, t in zip(est.gap_m, est.low_m, est.high_m, truth, strict=True):
            assert abs(g / t - 1) <= 0.05 and lo <= t <= hi, (lo, g, t, hi)


class Served:
    """An emulated bench on TCP and a real-bench file naming its port (the CLI's view)."""

    def __init__(self, tmp: Path, mass: float) -> None:
        from sim.emulator import start_emulator

        loaded = parse_bench(STATED.format(mass=mass) + PLANTED.format(mass=mass), "s.toml")
        self.loaded = loaded
        self.handle = start_emulator(loaded.emulator, loaded.config.stator, port="tcp")
        self.file = tmp / "bench.toml"
        self.file.write_text('name = "served"\n' + STATED.format(mass=mass)
                             + f'[ports]\nfpga = "{self.handle.url}"\n')
        self.out = tmp / "runs"

    def labctl(self, *args: str):
        return run_labctl(*args, "--bench", str(self.file), "--out", str(self.out))


def test_calibrate_gap_um_puts_the_true_gap_within_5_percent(tmp_path: Path) -> None:
    s = Served(tmp_path, 0.03)
    try:
        first = s.labctl("bench", "info", "--json")
        assert first.returncode == 0, first.stderr
        state = BenchState(s.out, json.loads(first.stdout)["bench_id"])
        assert json.loads(first.stdout)["gap_at"] is None       # no calibration yet
        # refused before the bench opens: outside the film table's gaps, or not a gap
        for bad in ("400", "-5"):
            res = s.labctl("calibrate", "--gap-um", bad, "--freq", str(FREQ))
            assert res.returncode == 2, res.stderr
            assert "--gap-um" in res.stderr and "Traceback" not in res.stderr
        res = s.labctl("calibrate", "--gap-um", "60", "--no-level", "--freq", str(FREQ))
        assert res.returncode == 2 and "--no-level" in res.stderr
        # more than the drive can lift: refused with the largest gap it can reach
        res = s.labctl("calibrate", "--gap-um", "190", "--freq", str(FREQ),
                       "--verify-points", "3")
        assert res.returncode == 2 and "at most" in res.stderr, res.stderr
        assert state.get("calibration") is None                  # nothing stored
        res = s.labctl("calibrate", "--gap-um", "60", "--freq", str(FREQ), "--verify-points",
                       "3", "--json")
        assert res.returncode == 0, res.stderr[-2000:]
        summ = json.loads(res.stdout)
        assert summ["gap_request_m"] == pytest.approx(60e-6)
        for end in ("-1", "0", "1"):
            assert summ["gap_at"][end] == pytest.approx(60e-6, rel=0.01)
        # the run file's parameters carry the request in metres
        from labctl.core.store.reader import open_run
        assert open_run(summ["run_file"]).params["gap_m"] == pytest.approx(60e-6)
        # bench info: the same gap from the stored calibration, nothing driven
        info = s.labctl("bench", "info", "--json")
        assert info.returncode == 0, info.stderr
        data = json.loads(info.stdout)
        for end in ("-1", "0", "1"):
            assert data["gap_at"][end] == pytest.approx(summ["gap_at"][end], rel=1e-6)
        assert "levitation gap" in s.labctl("bench", "info").stderr
        # the truth, after the command ended: drive the stored path again
        cal = state.get("calibration")
        assert cal["level"]["gap_request_m"] == pytest.approx(60e-6)
        with SerialBench(s.loaded.config, fpga_url=s.handle.url, handle_signals=False) as b:
            b.load_calibration(cal)
            energise_calibrated(b, state)
            truth = _true_gaps(b, s.handle, (-1.0, 0.0, 1.0))
        for t in truth:
            assert abs(t / 60e-6 - 1) <= 0.05, truth    # measured: 60.26..61.16 um
        # a controller tuned at another level is refused by step-test (exit 2, with the fix)
        state.set("controller", {"kp": 1.0, "ki": 0.0, "kd": 0.5,
                                 "drive_level": {"rms_m": cal["level"]["rms_m"] * 1.5}},
                  source=summ["run_file"])
        res = s.labctl("step-test", "--hold", "0.5")
        assert res.returncode == 2, res.stderr[-2000:]
        assert "re-run `labctl tune`" in res.stderr and "Traceback" not in res.stderr
    finally:
        s.handle.stop()


def test_check_level_refuses_a_mismatch_warns_on_unknown_and_passes_a_match() -> None:
    cal = {"source": "cal.h5", "level": {"rms_m": 1.0e-6, "gap_request_m": 60e-6}}
    same = {"source": "sweep.h5", "drive_level": {"rms_m": 1.0e-6 * (1 + LEVEL_RTOL / 2)}}
    assert check_level(same, "friction", cal, "labctl sweep") is None
    other = {"source": "sweep.h5", "drive_level": {"rms_m": 1.2e-6}}
    with pytest.raises(InputError) as exc:
        check_level(other, "friction", cal, "labctl sweep")
    assert "sweep.h5" in exc.value.message and "labctl sweep" in exc.value.hint
    # stored by an earlier labctl (no level), or calibrated before levels existed: a warning
    assert "earlier labctl" in check_level({"source": "old.h5"}, "plant", cal, "labctl tf")
    assert "records no drive level" in check_level(same, "plant", {"source": "c"}, "labctl tf")
    assert check_level(None, "plant", cal, "labctl tf") is None


def test_a_run_that_used_a_calibration_records_its_level(tmp_path: Path) -> None:
    state = BenchState(tmp_path, "emu-0000000000")
    store = RunStore(tmp_path)
    src = store.create("calibrate", params={}, bench={}, bench_id="emu-0000000000")
    with src:
        src.provide("calibration", {"level": {"rms_m": 2e-6}}, state=state)
    run = store.create("sweep", params={}, bench={}, bench_id="emu-0000000000")
    with run:
        run.use("calibration", state, required=True)
        run.provide("friction", {"c0": 1.0}, state=state)
    assert state.get("friction")["drive_level"] == {"rms_m": 2e-6}
    plain = store.create("resonance", params={}, bench={}, bench_id="emu-0000000000")
    with plain:
        plain.provide("friction", {"c0": 1.0}, state=state)   # no calibration used: no key
    assert "drive_level" not in state.get("friction")


def test_another_stator_needs_its_own_film_table() -> None:
    with pytest.raises(InputError) as exc:
        film_table({"r_in_m": 0.04, "r_out_m": 0.075, "k": 11}, None)
    assert "--film-table" in exc.value.hint and "labctl sim table" in exc.value.hint


def test_the_report_row_names_the_gap_of_a_calibration_and_of_a_sweep() -> None:
    from labctl.cli.commands.report import gap_text

    cal = {"gap_at": {"-1": 61e-6, "0": 60e-6, "1": None},
           "gap_range_at": {"-1": [59e-6, 63e-6], "0": [58e-6, 62e-6], "1": None}}
    assert gap_text(cal) == ("u = -1: 61.0 um (59.0..63.0), u = 0: 60.0 um (58.0..62.0), "
                             "u = 1: unknown")
    assert gap_text({"gap_range_m": [61.2e-6, 63.04e-6]}) == "61.2..63.0 um along the swept u"
    assert gap_text({"twr_at": {}}) is None          # a run from before the gap: no row
