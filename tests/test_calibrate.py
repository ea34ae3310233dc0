"""Calibration on the emulator, through the drivers only; judged by the emulator's ground truth.

The procedure sees a Bench (drivers over a pty); the test alone reads ``handle.truth()``, the
true A_f, A_b of the k = 11 wave, which the three sensors can only alias-estimate.
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

import numpy as np
import pytest

from drivers.bench import SerialBench
from labctl.cli.benchctx import emulated_or_real
from labctl.core.benchstate import BenchState
from labctl.core.config import parse_bench
from labctl.core.errors import HardwareError
from labctl.core.store.reader import open_run
from labctl.core.store.writer import RunStore
from labctl.core.wavemap import ideal_twr
from procedures.calibrate import CalibrateParams, calibrate, check_targets
from procedures.capture import capture_current
from procedures.resonance import ResonanceParams, find_resonance, settle_time
from tests.helpers.children import default_signals

from .conftest import run_labctl

IDEAL_RING = """
[emulator]
seed = 2
[emulator.actuators]
gains = [1.0, 0.8, 0.6]
phase_lags_deg = [0.0, 0.0, 0.0]
[emulator.ring]
freq_offset_Hz = 0.0
split_Hz = 0.0
orientation_deg = 0.0
contamination = [0.0, 0.0]
[emulator.sensors]
gain_error = 0.0
"""

HARD_RING = """
[emulator]
seed = 5
[emulator.actuators]
gains = [1.0, 0.8, 0.6]
phase_lags_deg = [0.0, 30.0, -40.0]
[emulator.ring]
freq_offset_Hz = 35.0
split_Hz = 20.0
orientation_deg = 2.0
contamination = [0.01, -0.01]
[emulator.sensors]
gain_error = 0.01
"""


@contextlib.contextmanager
def emulated(text: str, out: Path):
    loaded = parse_bench(text, "test-bench.toml")
    with emulated_or_real(loaded, quiet=True) as (url, _amp, handle), \
            SerialBench(loaded.config, fpga_url=url, handle_signals=False) as bench:
        yield bench, handle


def true_twr(bench, handle, u: float, settle_s: float) -> float:
    """Drive u through the FPGA's control path, let the ring settle, read the truth."""
    bench.fpga.ramp_to_u(u)
    capture_current(bench, 11, settle_s=settle_s)  # device-timed settling
    t = handle.truth()
    fa, fb = abs(t["A_f"]), abs(t["A_b"])
    return min(fa, fb) / max(fa, fb)


def run_calibration(bench, out: Path, freq: float, settle: float):
    run = RunStore(out).create("calibrate", params={}, bench={}, bench_id=bench.bench_id)
    with run:
        params = CalibrateParams(freq_hz=freq, settle_s=settle, verify_points=11)
        result = calibrate(bench, run, params)
    return result, params


def test_ideal_ring_detuned_gains(tmp_path: Path) -> None:
    with emulated(IDEAL_RING, tmp_path) as (bench, handle):
        result, params = run_calibration(bench, tmp_path, 28000.0, 0.05)
        # before: Eq. 27 misses TWR = 0 by the paper's 0.14 (Fig. 9)
        assert result.before["twr"][0] == pytest.approx(0.144, abs=0.01)
        assert result.before["twr"][-1] == pytest.approx(0.144, abs=0.01)
        assert check_targets(result, params) == []
        assert result.measurements <= 6            # a clean bench: 6 captures suffice
        # the truth at the tightness reached (measured: ends 0.0010 / 0.0008, along the path
        # 0.0010 at most); without the remap of u the path error is 0.007
        for u in (-1.0, 1.0):
            assert true_twr(bench, handle, u, 0.05) <= 0.005
        us = np.linspace(-1, 1, 9)
        err = [abs(true_twr(bench, handle, u, 0.05) - ideal_twr(u)) for u in us]
        assert max(err) <= 0.003, err
        # u = +1 commands the wave toward +theta (sign convention of docs/waves.md)
        bench.fpga.ramp_to_u(1.0)
        capture_current(bench, 11, settle_s=0.05)
        t = handle.truth()
        assert abs(t["A_f"]) > 10 * abs(t["A_b"])


def test_hard_ring_with_lags_split_noise_contamination(tmp_path: Path) -> None:
    with emulated(HARD_RING, tmp_path) as (bench, handle):
        run = RunStore(tmp_path).create("resonance", params={}, bench={})
        with run:
            res = find_resonance(bench, run, ResonanceParams(coarse_points=14, fine_points=14))
        # the doublet against the planted modes, at the tightness reached (measured: within
        # 0.08 Hz, <= 2.2 sigma; a sweep without settling is off by 1.5-7 Hz)
        true_f = np.asarray(handle.truth()["modal_freqs_hz"])
        fit_f, sigma = np.asarray(res.fit.freqs_hz), np.asarray(res.fit.freqs_sigma_hz)
        assert np.all(np.abs(fit_f - true_f) <= 0.2), (fit_f, true_f)
        assert np.all(np.abs(fit_f - true_f) <= 4 * sigma), (fit_f, true_f, sigma)
        assert abs(res.fit.split_hz - (true_f[1] - true_f[0])) <= 0.3
        # and what it quotes for the split, the operating frequency and Q holds the truth
        # (measured: 1.2, 0.1 and 0.8 / 0.5 standard errors off)
        f = res.fit
        assert abs(f.split_hz - (true_f[1] - true_f[0])) <= 4 * f.split_sigma_hz
        assert abs(f.operating_hz - true_f.mean()) <= 4 * f.operating_sigma_hz
        true_q = 0.5 / handle.truth()["params"]["zeta"]
        assert all(abs(q - true_q) <= 4 * dq for q, dq in zip(f.q_factors, f.q_factors_sigma,
                                                                strict=True))
        settle = settle_time(res.entry())
        result, params = run_calibration(bench, tmp_path, res.fit.operating_hz, settle)
        assert check_targets(result, params) == []
        assert result.measurements <= 40
        truths = {u: true_twr(bench, handle, u, settle) for u in np.linspace(-1, 1, 9)}
        assert truths[-1.0] <= 0.02 and truths[1.0] <= 0.02, truths
        assert max(abs(t - ideal_twr(u)) for u, t in truths.items()) <= 0.05, truths


def test_dead_amplifier_channel_is_a_bench_fault(tmp_path: Path) -> None:
    text = IDEAL_RING + "[emulator.faults]\ndead_channel = 3\n"
    with emulated(text, tmp_path) as (bench, _handle):
        with pytest.raises(HardwareError, match="channel 3"):
            run_calibration(bench, tmp_path, 28000.0, 0.05)


def test_dead_actuator_seen_by_its_influence(tmp_path: Path) -> None:
    # the amplifier reports nothing wrong, but actuator 2 barely moves the ring
    text = IDEAL_RING.replace("gains = [1.0, 0.8, 0.6]", "gains = [1.0, 0.02, 0.6]")
    with emulated(text, tmp_path) as (bench, _handle):
        with pytest.raises(HardwareError, match="actuator 2"):
            run_calibration(bench, tmp_path, 28000.0, 0.05)


def test_cli_calibrate_stores_and_checks(tmp_path: Path) -> None:
    bench = tmp_path / "b.toml"
    # no k-1 contamination planted, and the bench file states none: the bound needs no doublet
    bench.write_text("[stator]\ncontamination_tolerance = 0.0\n" + IDEAL_RING)
    out = tmp_path / "runs"
    wire = tmp_path / "wire.log"
    res = run_labctl("--wire-log", str(wire), "calibrate", "--bench", str(bench), "--out",
                     str(out), "--json", "--verify-points", "11")
    assert res.returncode == 0, res.stderr
    data = json.loads(res.stdout)
    # the frame log is kept with the run
    assert wire.stat().st_size > 0
    rec = open_run(data["run_file"])
    assert any(f.role == "wire-log" and f.path.name == "wire.log" for f in rec.files)
    # the bench time is the device's: its settles and captures (32 x >= 50 ms settle)
    assert rec.bench_time_s is not None and 1.6 < rec.bench_time_s < 60
    assert set(data["line"]) == {"s2", "c2", "s3", "c3"}
    assert set(data["symmetric"]) >= {"s", "c"}
    assert data["twr_at"]["-1"] <= 0.02 and data["twr_at"]["1"] <= 0.02
    assert data["max_twr_error"] <= 0.05
    assert data["measurements"] <= 6 and data["verification_captures"] == 22
    assert Path(data["calibration"]).exists()
    # estimate and bound: the bound is above the estimate, met, and says what dominates
    assert data["targets_met"] is True and data["bound_met"] is True
    for end in ("-1", "1"):
        assert data["twr_at"][end] < data["twr_bound_at"][end] <= 0.05
        assert data["bound_terms"][end]["dominant"] == "sensor gains"
    assert len(data["twr_bound_along"]) == len(data["twr_bound_u"]) == 11
    state_file = next((out / "bench-state").glob("*.json"))
    state = json.loads(state_file.read_text())
    assert Path(state["entries"]["calibration"]["source"]).name == Path(data["run_file"]).name
    assert state["entries"]["calibration"]["twr_bound_at"] == data["twr_bound_at"]
    chk = run_labctl("calibrate", "--check", "--bench", str(bench), "--out", str(out), "--json")
    assert chk.returncode == 0, chk.stderr
    report = json.loads(chk.stdout)
    assert report["drifted"] is False
    assert abs(report["drift"]["1"]["amplitude_change_pct"]) < 2
    assert report["drift"]["-1"]["twr_then"] == pytest.approx(data["twr_at"]["-1"])
    assert report["drift"]["1"]["bound_then"] == pytest.approx(data["twr_bound_at"]["1"])
    # a calibration stored by the previous version has no bound: "no bound", not a failure
    del state["entries"]["calibration"]["twr_bound_at"]
    state_file.write_text(json.dumps(state))
    chk = run_labctl("calibrate", "--check", "--bench", str(bench), "--out", str(out))
    assert chk.returncode == 0, chk.stderr
    assert "no bound" in chk.stderr and "Traceback" not in chk.stderr
    # the ring's resonance moved by 10 Hz (thermal drift): the same calibration no longer holds
    moved = tmp_path / "moved.toml"
    moved.write_text(IDEAL_RING.replace("freq_offset_Hz = 0.0", "freq_offset_Hz = 10.0"))
    chk = run_labctl("calibrate", "--check", "--bench", str(moved), "--out", str(out),
                     "--calibration", data["run_file"], "--json")
    assert chk.returncode == 4, chk.stderr
    assert json.loads(chk.stdout)["drifted"] is True and "drifted" in chk.stderr


def test_cli_dead_channel_exits_3_and_stores_nothing(tmp_path: Path) -> None:
    bench = tmp_path / "b.toml"
    bench.write_text(IDEAL_RING + "[emulator.faults]\ndead_channel = 2\n")
    out = tmp_path / "runs"
    res = run_labctl("calibrate", "--bench", str(bench), "--out", str(out))
    assert res.returncode == 3, res.stderr
    assert "channel 2" in res.stderr and "Traceback" not in res.stderr
    loaded = parse_bench(bench.read_text(), "b")
    assert BenchState(out, loaded.emulator.bench_id).get("calibration") is None


def test_ctrl_c_during_calibration_keeps_the_points_and_stores_nothing(tmp_path: Path) -> None:
    import os
    import signal
    import subprocess
    import sys
    import time

    from .conftest import ROOT

    bench = tmp_path / "b.toml"
    bench.write_text(IDEAL_RING)
    out = tmp_path / "runs"
    proc = subprocess.Popen([sys.executable, "-m", "labctl", "calibrate", "--bench", str(bench),
                             "--out", str(out)], cwd=tmp_path, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONPATH": str(ROOT)},
                            preexec_fn=default_signals)
    deadline = time.monotonic() + 60
    points = 0
    while time.monotonic() < deadline and points < 3:  # wait for a few captures on disk
        time.sleep(0.2)
        runs = list(out.glob("*-calibrate-*.h5"))
        if runs:
            try:
                points = open_run(runs[0]).points("captures")
            except Exception:
                points = 0
    assert points >= 3, "the calibration never started"
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    rec = open_run(next(out.glob("*-calibrate-*.h5")))
    assert rec.status == "aborted"
    assert rec.points("captures") >= points  # every completed capture is on disk
    loaded = parse_bench(IDEAL_RING, "b")
    assert BenchState(out, loaded.emulator.bench_id).get("calibration") is None


def test_check_of_a_refined_calibration_judges_the_sensors_against_their_own_reading() -> None:
    """After a vibrometer refinement the sensors read the TWR their errors make (0.04 on a
    4 %/4 % bench while the truth is ~0.001): --check adds its tolerance to that reading,
    and judges an unrefined calibration against the tolerance alone."""
    from procedures.drift import compare

    rows = {"-1": {"twr": 0.045, "swr_inv": 0.9, "rms_m": 1e-6},
            "1": {"twr": 0.046, "swr_inv": -0.9, "rms_m": 1e-6}}
    refined = {"twr_at": {"-1": 0.001, "1": 0.001}, "sensor_twr_at": {"-1": 0.040, "1": 0.041}}
    assert not compare(rows, refined, 0.03, 10.0).drifted
    plain = {"twr_at": {"-1": 0.001, "1": 0.001}}
    res = compare(rows, plain, 0.03, 10.0)
    assert res.drifted and "u = -1 exceeds 0.0300" in res.missed[0]
    rows["1"]["twr"] = 0.075
    res = compare(rows, refined, 0.03, 10.0)
    assert res.drifted and len(res.missed) == 1
    assert "0.0710 (the sensors read 0.0410" in res.missed[0]
