"""The bench-driving functions, judged by the emulator's truth in about a second each.

``calibrate()``, ``find_resonance()``, ``run_steps()`` and ``move()`` drive the bench; their
end-to-end tests (test_calibrate.py, test_truth_closed_loop.py, the CLI tests) take seconds
to a minute, too slow to run once per mutant. These run the same functions on small frozen-
idle emulated benches (in-process, a pty) with short settings and check what the bench did:
the true waves after re-driving the stored path, the true modal frequencies, the true angle
after the loop ended. They are part of ``make test`` and of ``make mutate``'s selection
(docs/testing.md).
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import asdict
from pathlib import Path

import h5py
import numpy as np
import pytest

from drivers.bench import SerialBench
from labctl.cli.benchctx import emulated_or_real
from labctl.core.config import parse_bench
from labctl.core.store.writer import RunStore
from procedures.calibrate import STAGES, CalibrateParams, calibrate, check_targets
from procedures.capture import capture_current, energise
from procedures.influence import ideal_twr

#: gains, lags, a split and an orientation the search must undo; default noise
PLANTED = """
[emulator]
seed = 11
[emulator.actuators]
gains = [1.0, 0.85, 0.7]
phase_lags_deg = [0.0, 25.0, -30.0]
[emulator.ring]
freq_offset_Hz = 0.0
split_Hz = 12.0
orientation_deg = 3.0
"""
FREQ = 28000.0
TRUTH_SETTLE_S = 0.05


@contextlib.contextmanager
def bench_of(text: str):
    loaded = parse_bench(text, "mutants.toml")
    with emulated_or_real(loaded, quiet=True) as (url, _amp, handle), \
            SerialBench(loaded.config, fpga_url=url, handle_signals=False) as bench:
        yield bench, handle


def true_waves(bench, handle, u: float) -> tuple[float, float]:
    """The true TWR and RMS wave amplitude (m) with the loaded path driven at u."""
    bench.fpga.ramp_to_u(u)
    capture_current(bench, 11, settle_s=TRUTH_SETTLE_S)     # device-timed settling
    t = handle.truth()
    fa, fb = abs(t["A_f"]), abs(t["A_b"])
    return min(fa, fb) / max(fa, fb), math.sqrt((fa * fa + fb * fb) / 2)


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """One calibration (with the Eq. 27 sweep before), its run file, and the truth along
    the stored path: u, true TWR, true RMS amplitude."""
    out = tmp_path_factory.mktemp("cal")
    with bench_of(PLANTED) as (bench, handle):
        # what a resonance run would have measured (test_resonance_... checks that it does)
        f1, f2 = sorted(handle.truth()["modal_freqs_hz"])
        q = 0.5 / handle.truth()["params"]["zeta"]
        params = CalibrateParams(freq_hz=FREQ, verify_points=5, settle_s=0.05,
                                 doublet=((f1, q), (f2, q)))
        run = RunStore(out).create("calibrate", params={}, bench={}, bench_id=bench.bench_id)
        with run:
            res = calibrate(bench, run, params)
        bench.fpga.load_calibration(res.calibration_entry())
        bench.fpga.frequency_hz = FREQ
        energise(bench)
        us = np.linspace(-1, 1, 9)
        truth = np.array([true_waves(bench, handle, float(u)) for u in us])
        bench.fpga.ramp_to_zero()
    return res, params, run.path, us, truth


def test_calibration_ends_and_path_are_true_travelling_waves(calibrated) -> None:
    res, params, _, us, truth = calibrated
    twr = truth[:, 0]
    # ends: measured 0.0010 / 0.0012 on this bench
    assert twr[0] <= 0.003 and twr[-1] <= 0.003, twr
    # the remap makes the path follow Eq. 28's TWR(u) (measured max error 0.0025)
    assert np.max(np.abs(twr - ideal_twr(us))) <= 0.006, twr - ideal_twr(us)
    # the standing wave in the middle, and the direction of travel changes sign with u
    assert twr[4] >= 0.95
    # levelled: the true RMS amplitude constant along the path (measured within 0.6 %)
    rms = truth[:, 1]
    assert np.ptp(rms) / np.mean(rms) <= 0.02, rms
    # the level is sqrt(|A_f|^2 + |A_b|^2), the RMS over the ring of the wave's amplitude
    assert res.level_rms_m == pytest.approx(math.sqrt(2) * np.mean(rms), rel=0.03)


def test_calibration_reports_what_the_truth_shows(calibrated) -> None:
    res, params, _, us, truth = calibrated
    est = res.twr_at()
    # the sensors here are exact: the estimate is the truth within the noise floor
    assert abs(est["-1"] - truth[0, 0]) <= 0.002 and abs(est["1"] - truth[-1, 0]) <= 0.002
    bound = res.twr_bound_at()
    assert bound is not None
    assert truth[0, 0] <= bound["-1"] <= 0.05 and truth[-1, 0] <= bound["1"] <= 0.05
    assert res.max_twr_error() <= 0.006
    assert check_targets(res, params) == []
    # a target it cannot meet is reported, with the number that misses
    tight = CalibrateParams(freq_hz=FREQ, target_twr_ends=1e-6, target_twr_bound=1e-6)
    missed = check_targets(res, tight)
    assert missed and any("1e-06" in m for m in missed), missed


def test_calibration_counts_and_records_every_capture(calibrated) -> None:
    res, params, path, _, _ = calibrated
    assert res.measurements <= 8 and res.measurements >= 6
    assert res.verification_captures == 2 * params.verify_points
    with h5py.File(path, "r") as f:
        cap = f["entry/captures"]
        n = int(cap.attrs["points"])
        stages = cap["stage"][:n]
    counts = {name: int(np.sum(stages == code)) for name, code in STAGES.items()}
    assert counts["identify"] == 3 and counts["line"] == 1
    assert counts["refine+"] >= 1 and counts["refine-"] >= 1
    assert counts["identify"] + counts["refine+"] + counts["refine-"] + counts["line"] \
        == res.measurements
    assert counts["verify-before"] == params.verify_points
    assert counts["verify-after"] == params.verify_points
    # the verification before is the paper's Eq. 27 line: far from travelling at the ends
    assert max(res.before["twr"][0], res.before["twr"][-1]) > 0.02
    assert list(res.after["u"]) == pytest.approx(list(np.linspace(-1, 1, 5)))


def test_resonance_finds_the_planted_doublet(tmp_path: Path) -> None:
    from procedures.resonance import ResonanceParams, find_resonance

    with bench_of(PLANTED) as (bench, handle):
        run = RunStore(tmp_path).create("resonance", params={}, bench={},
                                        bench_id=bench.bench_id)
        params = ResonanceParams(coarse_points=15, fine_points=15)
        with run:
            res = find_resonance(bench, run, params)
        truth = handle.truth()
        f_true = sorted(truth["modal_freqs_hz"])
        q_true = truth["params"]["zeta"]
        on = bench.fpga.frequency_hz
    fit = res.fit
    f_fit = sorted(fit.freqs_hz)
    assert abs(f_fit[0] - f_true[0]) <= 0.5 and abs(f_fit[1] - f_true[1]) <= 0.5, f_fit
    assert abs((f_fit[1] - f_fit[0]) - (f_true[1] - f_true[0])) <= 1.0
    for z in fit.zetas:
        assert z == pytest.approx(q_true, rel=0.1)
    assert on == pytest.approx(fit.operating_hz)
    assert f_true[0] < fit.operating_hz < f_true[1]
    assert res.captures == 2 * (params.coarse_points + params.fine_points)
    assert np.all(np.diff(res.freqs_hz) >= 0) and res.responses.shape[0] == res.freqs_hz.size
    with h5py.File(run.path, "r") as f:
        assert int(f["entry/captures"].attrs["points"]) == res.captures


@pytest.fixture(scope="module")
def closed_loop(calibrated, tmp_path_factory):
    """A step test and a move on the calibrated bench with the hand-tuned PID, each read
    against the true angle after the loop has ended and the outputs are off."""
    from procedures.move import MoveParams, move
    from procedures.steptest import StepParams, run_steps
    from procedures.tune import TuneParams
    from procedures.tuning import baseline_loop

    res = calibrated[0]
    out = tmp_path_factory.mktemp("loop")
    # a plain PID (no friction compensation: it need not land well, only be reported right)
    loop = baseline_loop((0.8, 0.1, 0.8), TuneParams())
    with bench_of(PLANTED) as (bench, handle):
        bench.fpga.load_calibration(res.calibration_entry())
        bench.fpga.frequency_hz = FREQ
        energise(bench)
        cpr = bench.fpga.encoder_cpr
        run = RunStore(out).create("step-test", params={}, bench={}, bench_id=bench.bench_id)
        sp = StepParams(steps_rad=(math.radians(20.0), math.radians(-10.0)), pre_s=0.2,
                        hold_s=4.0, loop=loop)
        with run:
            steps = run_steps(bench, run, sp)
        step_truth = handle.truth()["angle_rad"]
        energise(bench)
        run = RunStore(out).create("move", params={}, bench={}, bench_id=bench.bench_id)
        mp = MoveParams(value_rad=math.radians(15.0), mode="by", timeout_s=8.0,
                        tolerance_rad=math.radians(0.2))
        with run:
            mv = move(bench, run, loop, mp)
        move_truth = handle.truth()["angle_rad"]
    return steps, sp, step_truth, mv, mp, move_truth, cpr


def _true_error_counts(target_counts: int, angle_rad: float, cpr: int) -> float:
    return target_counts - angle_rad * cpr / (2 * math.pi)


def test_step_test_reports_where_the_rotor_ended(closed_loop) -> None:
    steps, sp, angle, _, _, _, cpr = closed_loop
    true_err = _true_error_counts(steps.target_counts, angle, cpr)
    lo, hi = steps.final_error_range_counts
    assert lo < true_err <= hi, (lo, true_err, hi)
    assert len(steps.metrics) == 2 and len(steps.loop_errors_counts) == 2
    assert steps.step_times == pytest.approx([0.2, 4.2])
    assert len(steps.metric_ranges) == 2
    for m, r in zip(steps.metrics, steps.metric_ranges, strict=True):
        assert 0.5 < m.rise_time_s < 3.0 and 5 < m.overshoot_pct < 30   # measured 1.5 s, 11-14 %
        lo_r, hi_r = r["rise_time_range_s"]
        assert lo_r <= m.rise_time_s <= hi_r
        assert m.steady_state_error_counts == pytest.approx(
            m.steady_state_error_rad * cpr / (2 * math.pi))
        assert 0.1 < m.peak_abs_u <= sp.loop["u_max"] + 1e-9
    # the reference went up by the first step and down by the second (in whole counts)
    count = 2 * math.pi / cpr
    assert steps.ref[-1] == pytest.approx(sum(sp.steps_rad), abs=count)
    assert np.max(steps.ref) == pytest.approx(sp.steps_rad[0], abs=count)
    assert steps.pre_swing_counts <= 2
    # the loop's own last error and the lasting one agree within a few counts here
    assert abs(steps.loop_error_counts - steps.final_error_counts) <= 5


def test_move_reports_where_the_rotor_ended(closed_loop) -> None:
    _, _, _, mv, mp, angle, cpr = closed_loop
    true_err = _true_error_counts(mv.target_counts, angle, cpr)
    lo, hi = mv.final_error_range_counts
    assert lo < true_err <= hi, (lo, true_err, hi)
    assert mv.target_rad == pytest.approx(mv.start_rad + mp.value_rad)
    assert mv.target_counts == round(mv.target_rad * cpr / (2 * math.pi))
    # the verdict holds for every true error the reading allows (here: not within 0.2 deg)
    assert mv.within(mp.tolerance_rad) == (max(abs(lo), abs(hi)) * 2 * math.pi / cpr
                                           <= mp.tolerance_rad)
    assert not mv.within(mp.tolerance_rad) and mv.within(math.pi)
    assert 0 < mv.loop_time_s <= mp.timeout_s + 0.1
    assert asdict(mv.final)["counts"] == mv.final.counts
