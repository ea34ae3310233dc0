"""Frequency tracking (issue 17) on the emulator, judged by its truth.

Resonance and calibration on a ring that does not drift; then the test plants a drift of
0.5 Hz/s on every natural frequency (from the present modes on, so the calibration is where
it was made) and holds the calibrated path for 60 s of bench time at u = +1, at u = -1 and
stepping between them: once at the fixed calibrated frequency, once with the FPGA's tracker
configured from the calibration's stored reference. The procedures see sensor phasors
only; the test alone reads the true waves, frequencies and modes.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from pathlib import Path

import pytest

from drivers.bench import SerialBench
from labctl.cli.benchctx import emulated_or_real
from labctl.core.config import parse_bench
from labctl.core.errors import HardwareError
from labctl.core.store.writer import RunStore
from procedures import tracking
from procedures.calibrate import CalibrateParams, calibrate, stored_entry
from procedures.capture import capture_current
from procedures.resonance import ResonanceParams, find_resonance

DRIFT_HZ_S = 0.5
#: the built-in bench; a second one with other gains, lags, split and orientation
BENCHES = {
    "built-in": "[emulator]\n",
    "second": """
[emulator]
seed = 11
[emulator.actuators]
gains = [0.7, 1.0, 0.85]
phase_lags_deg = [10.0, -25.0, 15.0]
[emulator.ring]
freq_offset_Hz = 20.0
split_Hz = 14.0
orientation_deg = 7.0
contamination = [0.005, -0.005]
""",
}


@contextlib.contextmanager
def calibrated(text: str, out: Path):
    """An emulated bench with a resonance and a calibration (entry with its reference)."""
    loaded = parse_bench(text, "test-bench.toml")
    with emulated_or_real(loaded, quiet=True) as (url, _amp, handle), \
            SerialBench(loaded.config, fpga_url=url, handle_signals=False) as bench:
        with RunStore(out).create("resonance", params={}, bench={}) as run:
            res = find_resonance(bench, run, ResonanceParams(coarse_points=14, fine_points=14))
        e = res.entry()
        params = CalibrateParams(freq_hz=e["operating_hz"], settle_s=5 * e["time_constant_s"],
                                 verify_points=5, verify_before=False,
                                 doublet=tuple(zip(e["modal_freqs_hz"], e["q_factors"],
                                                   strict=True)),  # type: ignore[arg-type]
                                 orientation=tuple(e["orientation_rad"]))  # type: ignore[arg-type]
        with RunStore(out).create("calibrate", params={}, bench={}) as run:
            result = calibrate(bench, run, params)
        yield bench, handle, stored_entry(result, params), params


def plant_drift(handle, rate: float) -> None:
    """From now on every natural frequency of the ring drifts at ``rate`` Hz/s, starting
    from where it was planted (the calibration's ring; test-only: the planted parameters)."""
    def go(dev) -> None:
        p = dev.plant
        base = getattr(dev, "_undrifted", p.prm)
        dev._undrifted = base
        s = -rate * p.t
        new = dataclasses.replace(base, drift=rate, f1=base.f1 + s, f2=base.f2 + s,
                                  fu=base.fu + s)
        p.prm = dev.prm = new
        p._kfreq, p._coef_key = math.nan, None
    handle.call(go)


def plant_shift(handle, hz: float) -> None:
    """Every natural frequency of the ring ``hz`` above the calibration's, no drift."""
    def go(dev) -> None:
        p = dev.plant
        base = getattr(dev, "_undrifted", p.prm)
        dev._undrifted = base
        new = dataclasses.replace(base, f1=base.f1 + hz, f2=base.f2 + hz, fu=base.fu + hz)
        p.prm = dev.prm = new
        p._kfreq, p._coef_key = math.nan, None
    handle.call(go)


class _Use:
    """The one RunSink member ``check_calibration`` uses: the calibration to check."""

    def __init__(self, cal: dict) -> None:
        self.cal = cal

    def use(self, role, state, path, required=False):
        return self.cal


def true_wave(handle) -> tuple[float, float, dict]:
    t = handle.truth()
    fa, fb = abs(t["A_f"]), abs(t["A_b"])
    return min(fa, fb) / max(fa, fb), math.hypot(fa, fb), t


#: 60 s: u = +1 for 20 s, -1 for 20 s, then a step every 2 s
SCHEDULE = [1.0] * 10 + [-1.0] * 10 + [1.0, -1.0] * 5


def hold_under_drift(bench, handle, params, cal, track: bool) -> dict:
    """Hold the calibrated path for 60 s of drift (2 s per entry of SCHEDULE); the worst
    true TWR, RMS change and frequency error, each read at the end of every 2 s."""
    plant_drift(handle, 0.0)              # the calibration's ring
    bench.fpga.frequency_hz = params.freq_hz
    rms_cal = {}
    for u in (-1.0, 1.0):
        bench.fpga.ramp_to_u(u)
        capture_current(bench, 11, settle_s=params.settle_s)
        rms_cal[u] = true_wave(handle)[1]
    choice = tracking.Tracking(track, ref_hz=params.freq_hz)
    tracking.start(bench, cal, choice)
    modes0 = handle.truth()["modal_freqs_hz"][0]
    plant_drift(handle, DRIFT_HZ_S)
    worst = {"twr": 0.0, "rms_pct": 0.0, "freq_err_hz": 0.0}
    for u in SCHEDULE:
        bench.fpga.ramp_to_u(u)
        handle.settle(2.0)
        twr, rms, t = true_wave(handle)
        shift = t["modal_freqs_hz"][0] - modes0
        worst["twr"] = max(worst["twr"], twr)
        worst["rms_pct"] = max(worst["rms_pct"], abs(100 * (rms / rms_cal[u] - 1)))
        worst["freq_err_hz"] = max(worst["freq_err_hz"],
                                   abs(t["freq_hz"] - (params.freq_hz + shift)))
    worst["drift_hz"] = shift
    tracking.stop(bench, choice)
    return worst


@pytest.mark.parametrize("name", list(BENCHES))
def test_tracking_holds_the_calibration_while_the_ring_drifts(name: str, tmp_path: Path
                                                              ) -> None:
    with calibrated(BENCHES[name], tmp_path) as (bench, handle, cal, params):
        assert cal["tracking"] is not None
        fixed = hold_under_drift(bench, handle, params, cal, track=False)
        tracked = hold_under_drift(bench, handle, params, cal, track=True)
        # measured (built-in / second): untracked, worst true TWR 0.388 / 0.281 and RMS
        # amplitude -34 % / -39 %; tracked, TWR 0.0030 / 0.0026, RMS within 0.30 % / 0.16 %,
        # frequency within 0.027 / 0.018 Hz of the calibrated point + the drift
        print(f"\n{name}: untracked {fixed}\n{name}: tracked {tracked}")   # pytest -s
        assert fixed["drift_hz"] == pytest.approx(30.0, abs=0.5)   # + the ramps
        assert fixed["twr"] > 0.2 and fixed["rms_pct"] > 10, fixed
        assert tracked["twr"] <= 0.02, tracked
        assert tracked["rms_pct"] <= 2.0, tracked
        assert tracked["freq_err_hz"] <= 0.5, tracked
        if name != "second":
            check_drift(bench, handle, cal, params)
            return
        # loss of lock: a lock range of 1 Hz, the ring drifting on: exit 3, outputs off
        from drivers import TrackingSettings

        plant_drift(handle, 0.0)
        bench.fpga.frequency_hz = params.freq_hz
        bench.fpga.ramp_to_u(1.0)
        bench.fpga.configure_tracking(TrackingSettings.from_reference(cal["tracking"],
                                                                      range_hz=1.0))
        plant_drift(handle, DRIFT_HZ_S)
        with pytest.raises(HardwareError, match="lost lock") as exc:
            for _ in range(10):
                capture_current(bench, 11, settle_s=0.5)
        assert exc.value.exit_code == 3
        handle.settle(0.1)                  # the ring rings down (time constant 8 ms)
        t = handle.truth()
        assert not t["outputs_enabled"] and abs(t["A_f"]) + abs(t["A_b"]) < 1e-7
        st = bench.fpga.track_status()
        assert st is not None and st.lost and st.reason == "range"
        assert abs(st.freq_hz - params.freq_hz) <= 1.0


def check_drift(bench, handle, cal, params) -> None:
    """`calibrate --check` on a ring 12 Hz warmer: the drift estimated within 0.5 Hz,
    drifted at the fixed frequency but no re-calibration advised (tracking covers it); 70 Hz:
    beyond the lock range (50 Hz), re-calibration advised."""
    from procedures.drift import check_calibration

    entry = {**cal, "source": "cal.h5"}
    for shift, advised in ((12.0, False), (70.0, True)):
        plant_shift(handle, shift)
        res = check_calibration(bench, _Use(entry), None, twr_tol=0.03)  # type: ignore[arg-type]
        print(f"check, {shift:g} Hz planted: drift_hz {res.drift_hz:.3f}, tracked TWR "
              f"{res.tracked_twr}, advised {res.recalibrate_advised}")
        # inside the lock range the detector is linearised well (0.05 Hz off at 12 Hz);
        # beyond it, its one-mode phase law is off by a model error (0.7 Hz at 70 Hz on the
        # built-in ring, the two ends agreeing to 0.15 Hz): there only "beyond" is the claim
        assert res.drift_hz == pytest.approx(shift, abs=0.5 if shift < 50 else 2.0), res
        assert res.drifted and res.recalibrate_advised is advised, res.advice
        if not advised:
            assert res.tracked_twr is not None and max(res.tracked_twr.values()) <= 0.02
    bench.safe_off()
    plant_shift(handle, 0.0)


def test_a_firmware_without_the_tracker(tmp_path: Path) -> None:
    from drivers import DeviceError

    loaded = parse_bench("[emulator]\n[emulator.firmware]\ntrack = false\n", "b.toml")
    with emulated_or_real(loaded, quiet=True) as (url, _amp, handle), \
            SerialBench(loaded.config, fpga_url=url, handle_signals=False) as bench:
        assert not bench.fpga.has_tracking
        assert bench.fpga.track_status() is None
        choice = tracking.track_choice(None, {"tracking": {"ref_hz": 28035.0}}, bench)
        assert not choice.on and "no frequency tracker" in choice.note
        with pytest.raises(DeviceError, match="UNKNOWN_COMMAND"):
            bench.fpga.transport.request("track_status")


def test_the_commands_track_by_default_and_say_why_not(tmp_path: Path) -> None:
    """resonance + calibrate store a reference; `calibrate --hold-at` then tracks by default
    (run parameter, ``freq_hz`` column); a calibration stored without a
    reference (an earlier labctl) holds the fixed frequency, with a note; --track
    outside --hold-at is refused (exit 2)."""
    import json

    from labctl.core.benchstate import BenchState
    from labctl.core.config import resolve_bench
    from labctl.core.store.reader import open_run

    from .conftest import run_labctl

    out = tmp_path / "runs"
    common = ["--out", str(out)]
    # the built-in bench's resonance as `labctl resonance` measures it (saves its run)
    state = BenchState(out, resolve_bench(None).emulator.bench_id)
    state.set("resonance", {"operating_hz": 28035.0, "modal_freqs_hz": [28025.0, 28045.0],
                            "q_factors": [700.0, 700.0], "split_hz": 20.0,
                            "time_constant_s": 7.96e-3, "orientation_rad": [0.382, 1.955]},
              source=tmp_path / "resonance.h5")
    r = run_labctl("calibrate", *common, "--verify-points", "3", "--json")
    assert r.returncode == 0, r.stderr
    cal_run = json.loads(r.stdout)["calibration"]
    r = run_labctl("calibrate", *common, "--hold-at", "1", "--hold-s", "1", "--json")
    assert r.returncode == 0, r.stderr
    hold = json.loads(r.stdout)
    assert hold["tracked"] is True and "note" not in r.stderr
    rec = open_run(hold["run_file"])
    f = rec.data("hold")["freq_hz"]
    assert len(f) == hold["captures"] and all(abs(x - 28035.0) < 1.0 for x in f)
    assert "track" in rec.params
    # a calibration entry of an earlier labctl: no reference
    entry = {k: v for k, v in (state.get("calibration") or {}).items()
             if k not in ("tracking", "source", "source_relative", "time")}
    state.set("calibration", entry, source=cal_run)
    r = run_labctl("calibrate", *common, "--hold-at", "1", "--hold-s", "0.5", "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["tracked"] is False, r.stderr
    assert "without a tracking reference" in r.stderr
    r = run_labctl("calibrate", *common, "--track", "--check")
    assert r.returncode == 2 and "--hold-at" in r.stderr and "Traceback" not in r.stderr


def test_a_sweep_and_a_tf_run_under_drift(tmp_path: Path) -> None:
    """Friction (Eq. 29) and the torsional plant measured while the ring drifts 0.5 Hz/s,
    tracked: c0, c1, c2 within 10 % and the pole and zero pairs within 3 % of the planted
    values (as without drift, tests/test_sweep.py and tests/test_tf.py)."""
    from procedures.friction import fit_sweep
    from procedures.sweep import SweepParams, sweep
    from procedures.tf import TfParams, measure_tf
    from tests.test_sweep import BENCH, SETS, _film

    s = SETS["A"]
    text = BENCH.format(**s) + "[emulator.sensors]\nencoder_bits = 20\n"
    with calibrated(text, tmp_path) as (bench, handle, cal, params):
        plant_drift(handle, DRIFT_HZ_S)
        t0 = handle.truth()["time_s"]
        sp = SweepParams(points=15, freq_hz=params.freq_hz, window_s=0.5, track=True)
        with RunStore(tmp_path).create("sweep", params=sp.as_dict(), bench={}) as run:
            data = sweep(bench, run, sp, calibration=cal)
        # measured: 45 s of drift (22 Hz), c0 -0.7 %, c1 -1.0 %, c2 -0.6 %
        assert handle.truth()["time_s"] - t0 > 30
        assert data["freq_hz"][-1] - data["freq_hz"][0] > 10          # it followed
        f = fit_sweep(data, sp.stop_speed_rad_s, film=_film(bench, params.freq_hz),
                      mass_kg=s["mass"]).physical
        assert f is not None
        print(f"\nsweep under drift, tracked: c0 {f.c0 / s['c0'] - 1:+.2%}, c1 "
              f"{f.c1 / s['c1'] - 1:+.2%}, c2 {f.c2 / s['c2'] - 1:+.2%}")
        for got, want in ((f.c0, s["c0"]), (f.c1, s["c1"]), (f.c2, s["c2"])):
            assert abs(got / want - 1) < 0.10, (got, want)
        plant_drift(handle, DRIFT_HZ_S)        # from the calibration's ring again
        bench.fpga.frequency_hz = params.freq_hz
        with RunStore(tmp_path).create("tf", params={}, bench={}) as run:
            res = measure_tf(bench, run, TfParams(points=6, settle_tc=4.0, min_window_s=2.0,
                                                  track=True), calibration=cal)
        truth = handle.truth()
        # measured: 90 s of drift (45 Hz), pole -0.08 %, zero -0.17 %
        assert truth["modal_freqs_hz"][0] - cal["tracking"]["ref_hz"] > 20
        m = res.fit.model if res.fit is not None else None
        assert m is not None
        tp = truth["params"]
        print(f"tf under drift, tracked: pole {m.pole_freq_hz / tp['pole_freq'] - 1:+.2%}, "
              f"zero {m.zero_freq_hz / tp['zero_freq'] - 1:+.2%}")
        assert m.pole_freq_hz == pytest.approx(truth["params"]["pole_freq"], rel=0.03)
        assert m.zero_freq_hz == pytest.approx(truth["params"]["zero_freq"], rel=0.03)
