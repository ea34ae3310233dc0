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
from pathlib import Path

import h5py
import numpy as np
import pytest

from labctl.core.config import parse_bench
from labctl.core.store.writer import RunStore
from procedures.calibrate import STAGES, CalibrateParams, calibrate, check_targets
from procedures.capture import capture_current, energise
from procedures.influence import ideal_twr
from tests.helpers.benches import bench_of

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
#: equal actuators, no lags: the paper's Eq. 27 line is a good path there (closed-loop tests)
IDEAL = """
[emulator]
seed = 12
[emulator.actuators]
gains = [1.0, 1.0, 1.0]
phase_lags_deg = [0.0, 0.0, 0.0]
[emulator.ring]
freq_offset_Hz = 0.0
split_Hz = 0.0
[emulator.rotor]
initial_angle_rad = 0.7
"""
#: the planted bench with little noise: its floor (2 sigma / |A|) is far below what the
#: predicted point reaches, so the refinement takes Newton steps
NEWTON = PLANTED + "[emulator.sensors]\nnoise_m = 2e-10\n"
FREQ = 28000.0
TRUTH_SETTLE_S = 0.05


def true_waves(bench, handle, u: float) -> tuple[float, float]:
    """The true TWR and RMS wave amplitude (m) with the loaded path driven at u."""
    bench.fpga.ramp_to_u(u)
    capture_current(bench, 11, settle_s=TRUTH_SETTLE_S)     # device-timed settling
    t = handle.truth()
    fa, fb = abs(t["A_f"]), abs(t["A_b"])
    return min(fa, fb) / max(fa, fb), math.sqrt((fa * fa + fb * fb) / 2)


def test_calibration_on_a_planted_bench_is_what_the_truth_shows(tmp_path: Path) -> None:
    """One calibration (the Eq. 27 sweep before it included), judged along the stored path
    by the true waves; its estimate, bound, targets and every capture by stage. (One test,
    not a shared fixture: mutation testing runs for a mutant only the tests that called the
    mutated function, and a module fixture's calls count for its first test alone.)"""
    with bench_of(PLANTED) as (bench, handle):
        # what a resonance run would have measured (test_resonance_... checks that it does)
        f1, f2 = sorted(handle.truth()["modal_freqs_hz"])
        q = 0.5 / handle.truth()["params"]["zeta"]
        params = CalibrateParams(freq_hz=FREQ, verify_points=5, settle_s=0.05,
                                 doublet=((f1, q), (f2, q)))
        run = RunStore(tmp_path).create("calibrate", params={}, bench={},
                                        bench_id=bench.bench_id)
        said: list[str] = []
        with run:
            res = calibrate(bench, run, params, progress=said.append)
        bench.fpga.load_calibration(res.calibration_entry())
        bench.fpga.frequency_hz = FREQ
        energise(bench)
        us = np.linspace(-1, 1, 9)
        truth = np.array([true_waves(bench, handle, float(u)) for u in us])
        bench.fpga.ramp_to_zero()
    twr, rms = truth[:, 0], truth[:, 1]
    # ends: measured 0.0010 / 0.0012 on this bench
    assert twr[0] <= 0.003 and twr[-1] <= 0.003, twr
    # the remap makes the path follow Eq. 28's TWR(u) (measured max error 0.0025)
    assert np.max(np.abs(twr - ideal_twr(us))) <= 0.006, twr - ideal_twr(us)
    assert twr[4] >= 0.95                    # the standing wave in the middle
    # levelled: the true RMS amplitude constant along the path (measured within 0.6 %); the
    # level is sqrt(|A_f|^2 + |A_b|^2)
    assert np.ptp(rms) / np.mean(rms) <= 0.02, rms
    assert res.level_rms_m == pytest.approx(math.sqrt(2) * np.mean(rms), rel=0.03)
    # the report: the sensors here are exact, so the estimate is the truth within the noise
    est = res.twr_at()
    assert abs(est["-1"] - twr[0]) <= 0.002 and abs(est["1"] - twr[-1]) <= 0.002
    bound = res.twr_bound_at()
    assert bound is not None, res.no_bound
    assert twr[0] <= bound["-1"] <= 0.05 and twr[-1] <= bound["1"] <= 0.05
    along = res.twr_bound_along()
    assert along is not None and len(along) == params.verify_points
    assert res.max_twr_error() <= 0.006
    assert check_targets(res, params) == []
    tight = CalibrateParams(freq_hz=FREQ, target_twr_ends=1e-6, target_twr_bound=1e-6)
    missed = check_targets(res, tight)
    assert missed and any("1e-06" in m for m in missed), missed
    # the stored path is the one verified: its table spans u in [-1, 1]
    entry = res.calibration_entry()
    assert len(entry["table"]["amplitudes"]) == len(res.amplitudes) == params.path_points
    assert entry["remap"]["u"][0] == -1.0 and entry["remap"]["u"][-1] == 1.0
    # every capture counted, by stage, and on disk
    assert 6 <= res.measurements <= 8
    assert res.verification_captures == 2 * params.verify_points
    with h5py.File(run.path, "r") as f:
        cap = f["entry/captures"]
        n = int(cap.attrs["points"])
        stages = cap["stage"][:n]
        assert np.all(np.isfinite(cap["twr"][:n]))
    counts = {name: int(np.sum(stages == code)) for name, code in STAGES.items()}
    assert counts["identify"] == 3 and counts["line"] == 1
    assert counts["refine+"] >= 1 and counts["refine-"] >= 1
    assert counts["identify"] + counts["refine+"] + counts["refine-"] + counts["line"] \
        == res.measurements
    assert counts["verify-before"] == counts["verify-after"] == params.verify_points
    assert n == res.measurements + res.verification_captures
    # the verification before is the paper's Eq. 27 line: far from travelling at the ends
    assert max(res.before["twr"][0], res.before["twr"][-1]) > 0.02
    assert list(res.after["u"]) == pytest.approx(list(np.linspace(-1, 1, 5)))
    assert np.all(res.after["twr"] <= np.asarray(along) + 1e-12)
    # one progress line per capture, naming its stage
    assert len(said) == n and sum(m.startswith("identify:") for m in said) == 3
    # the identification drives one actuator at a time at the drive level, phase 0
    ident = stages == STAGES["identify"]
    with h5py.File(run.path, "r") as f:
        cap_amp, cap_ph = f["entry/captures/amplitude"][:n], f["entry/captures/phase"][:n]
        amp, ph = cap_amp[ident], cap_ph[ident]
        units = {k: f["entry/captures"][k].attrs["units"]
                 for k in ("stage", "amplitude", "phase", "A_f", "u")}
        u_cap = f["entry/captures/u"][:n]
    assert np.allclose(amp, params.drive * np.eye(3)) and np.allclose(ph, 0.0)
    # the line is checked in its middle (one check), at the drive the line gives there
    line_amp, line_ph = res.control.drive(np.array([0.0]))
    assert np.allclose(cap_amp[stages == STAGES["line"]], line_amp)
    assert np.allclose(cap_ph[stages == STAGES["line"]], line_ph)
    # each refinement capture records the drive it was taken at: the point as reported
    for end, stage in (("+1", "refine+"), ("-1", "refine-")):
        pt = res.points[end]
        assert np.allclose(cap_amp[stages == STAGES[stage]][-1], [pt["a1"], pt["a2"], pt["a3"]])
        assert np.allclose(cap_ph[stages == STAGES[stage]][-1][1:], [pt["phi2"], pt["phi3"]])
    assert {k: (v.decode() if isinstance(v, bytes) else v) for k, v in units.items()} == \
        {"stage": "1", "amplitude": "1", "phase": "rad", "A_f": "m", "u": "1"}
    # each verification capture records the u it was driven at; the others have none
    for stage in ("verify-before", "verify-after"):
        assert list(u_cap[stages == STAGES[stage]]) == pytest.approx(list(res.after["u"]))
    assert np.all(np.isnan(u_cap[stages <= STAGES["line"]]))
    # the verification sweeps: every column, finite, the sensors' RMS the truth's here
    for sweep in (res.before, res.after):
        for key in ("u", "twr", "swr_inv", "rms", "A_f", "A_b", "sigma", "dof"):
            assert len(sweep[key]) == params.verify_points, key
        assert np.all(np.isfinite(sweep["rms"])) and np.all(sweep["sigma"] > 0)
        assert np.all(np.asarray(sweep["dof"]) > 0) and sweep["dof"].dtype.kind == "i"
    rms_true = np.interp(res.after["u"], us, rms)
    assert np.allclose(res.after["rms"], math.sqrt(2) * rms_true, rtol=0.03)
    assert res.after["swr_inv"][0] < -0.9 and res.after["swr_inv"][-1] > 0.9
    assert abs(res.after["swr_inv"][2]) < 0.1
    # the travelling-wave points as found, with their uncertainties and captures
    for end, stage in (("+1", "refine+"), ("-1", "refine-")):
        pt = res.points[end]
        assert pt["captures"] == counts[stage]
        assert 0 <= pt["twr"] <= 0.003
        assert all(0 < pt[k] <= 1 for k in ("a1", "a2", "a3"))
        assert all(-math.pi <= pt[k] <= 2 * math.pi for k in ("phi2", "phi3"))
        assert all(0 < pt[k] < 0.1 for k in ("phi2_sigma", "phi3_sigma", "a2_sigma",
                                              "a3_sigma"))
    assert res.points["+1"]["phi2"] != res.points["-1"]["phi2"]
    assert 0 < res.twr_floor < 0.003
    assert all(0 < v < 0.01 for v in res.line_sigma.values())
    # the line's coefficients (units of 2 pi) from both points' phase uncertainties
    sig = {c: math.hypot(res.points["+1"][f"phi{c}_sigma"], res.points["-1"][f"phi{c}_sigma"])
           / (2 * math.pi) for c in "23"}
    assert res.line_sigma == pytest.approx({"s2": sig["2"], "c2": sig["2"], "s3": sig["3"],
                                            "c3": sig["3"]})
    # levelling changed the path's RMS amplitude by a finite amount (the unlevelled path's
    # spread; measured ~10 %)
    assert 0 < abs(res.rms_change_pct) < 50
    # what the bench state stores: the verified waves, the level
    from procedures.calibrate import stored_entry

    st = stored_entry(res, params)
    w = st["waves"]
    assert w["u"] == pytest.approx(list(res.after["u"]))
    assert w["af_m"] == pytest.approx(list(np.abs(res.after["A_f"])))
    assert w["ab_m"] == pytest.approx(list(np.abs(res.after["A_b"])))
    assert w["sigma_m"] == pytest.approx(list(res.after["sigma"]))
    assert w["dof"] == [int(d) for d in res.after["dof"]]
    assert st["level"]["rms_m"] == pytest.approx(res.level_rms_m)
    assert st["level"]["gap_request_m"] is None and st["level"]["gap_at_m"] is None
    assert st["tracking"] is None                   # no mode shapes: no tracking reference
    # with the modes' shape directions (labctl resonance), the calibration's reference
    from dataclasses import replace

    from procedures.tracking import reference

    shaped = replace(params, orientation=(0.05, 0.05 + math.pi / 2))
    tracking = stored_entry(res, shaped)["tracking"]
    assert tracking is not None and tracking["ref_hz"] == FREQ
    assert tracking == reference(res.influence, FREQ, params.doublet, shaped.orientation, 11)


def test_calibration_newton_steps_and_the_gap_level(tmp_path: Path) -> None:
    """Refinement asked for a TWR below any floor stops at the floor or the Newton limit and
    lands on true travelling waves; and ``gap_m`` levels the path so that the true gap is
    the one asked for (the film model's lift balance)."""
    from labctl.cli.gapmodel import film_table, gap_model

    loaded = parse_bench(NEWTON, "mutants.toml")
    model = gap_model(film_table(dict(loaded.config.stator), None),
                      float(loaded.config.rotor["mass_kg"]), FREQ)
    with bench_of(NEWTON) as (bench, handle):
        # --periods 32 in 4 windows (not the defaults): what each capture asks the device for
        params = CalibrateParams(freq_hz=FREQ, verify_points=3, settle_s=0.05,
                                 verify_before=False, refine_twr=1e-7, max_newton=3,
                                 gap_m=80e-6, n_periods=32, capture_windows=4,
                                 line_checks=2)
        asked: list[int] = []
        capture_sensors = bench.fpga.capture_sensors

        def recorded(periods: int, windows: int):
            asked.append(periods)
            return capture_sensors(periods, windows)

        bench.fpga.capture_sensors = recorded
        run = RunStore(tmp_path).create("calibrate", params={}, bench={},
                                        bench_id=bench.bench_id)
        with run:
            res = calibrate(bench, run, params, gap_model=model)
        bench.fpga.capture_sensors = capture_sensors
        bench.fpga.load_calibration(res.calibration_entry())
        bench.fpga.frequency_hz = FREQ
        energise(bench)
        ends = [true_waves(bench, handle, u)[0] for u in (-1.0, 1.0)]
        bench.fpga.ramp_to_u(0.0)
        capture_current(bench, 11, settle_s=TRUTH_SETTLE_S)
        gap = handle.truth()["gap_m"]
        bench.fpga.ramp_to_zero()
    assert max(ends) <= 0.003, ends
    with h5py.File(run.path, "r") as f:
        n = int(f["entry/captures"].attrs["points"])
        stages = f["entry/captures/stage"][:n]
        twr = f["entry/captures/twr"][:n]
        line = stages == STAGES["line"]
        line_drive = f["entry/captures/amplitude"][:n][line], f["entry/captures/phase"][:n][line]
    steps = 0
    for stage in ("refine+", "refine-"):
        t = twr[stages == STAGES[stage]]
        # below refine_twr only the floor (2 sigma / |A|, sigma the influence fit's
        # residual) or the Newton limit stops it; on the emulator the predicted point is
        # already within the floor, so a correction is rare (docs/testing.md)
        assert 1 <= len(t) <= params.max_newton + 1, t
        assert np.all(t[1:] <= max(t[0], 0.003)), t
        assert t[-1] <= 2.5 * res.twr_floor or len(t) == params.max_newton + 1, t
        # and here it is the floor (2 sigma / |A| of the capture) that stops it
        assert len(t) < params.max_newton + 1, t
        steps += len(t)
    assert res.measurements == 3 + steps + 2
    # two line checks: at v = -0.5 and +0.5 along the line
    want = res.control.drive(np.array([-0.5, 0.5]))
    assert np.allclose(line_drive[0], want[0]) and np.allclose(line_drive[1], want[1])
    assert res.verification_captures == params.verify_points      # no verification before
    # every capture integrated windows of 32 / 4 drive periods (4 kept, after the settle)
    assert len(asked) == res.measurements + res.verification_captures
    assert set(asked) == {8}
    assert list(res.after["dof"]) == [4 * (4 - 1)] * params.verify_points
    from procedures.calibrate import stored_entry

    level = stored_entry(res, params)["level"]
    assert level["gap_request_m"] == 80e-6 and level["gap_at_m"] == res.gap.gap_at()
    assert gap == pytest.approx(80e-6, rel=0.05)
    assert res.gap is not None and res.gap.gap_at()["0"] == pytest.approx(80e-6, rel=0.02)


def test_resonance_finds_the_planted_doublet(tmp_path: Path) -> None:
    from procedures.resonance import ResonanceParams, find_resonance

    with bench_of(PLANTED) as (bench, handle):
        run = RunStore(tmp_path).create("resonance", params={}, bench={},
                                        bench_id=bench.bench_id)
        # a band narrow enough that the fine band's width is the doublet's (split plus 6
        # half-power widths, 132 Hz), not 4 coarse steps (114 Hz)
        params = ResonanceParams(span_hz=400.0, coarse_points=15, fine_points=15)
        with run:
            res = find_resonance(bench, run, params)
        truth = handle.truth()
        handle_modal_gain = truth["params"]["modal_gain"]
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
    assert res.freqs_hz.size == params.coarse_points + params.fine_points
    assert res.responses.shape[1] == 4          # C, S for each of the two drive patterns
    assert np.all(np.diff(res.freqs_hz) >= 0) and res.responses.shape[0] == res.freqs_hz.size
    with h5py.File(run.path, "r") as f:
        cap = f["entry/captures"]
        assert int(cap.attrs["points"]) == res.captures
        freq = cap["freq"][: res.captures]       # in measuring order
        pattern = cap["pattern"][: res.captures]
        units = (cap["freq"].attrs["units"], cap["pattern"].attrs["units"])
        t_cap = cap["t"][: res.captures]
    assert units == (b"Hz", b"1")
    # the coarse grid: the band, as asked, each frequency twice (two drive patterns)
    coarse = np.linspace(params.centre_hz - params.span_hz / 2,
                         params.centre_hz + params.span_hz / 2, params.coarse_points)
    n_c = 2 * params.coarse_points
    for p in (0, 1):
        assert np.allclose(np.sort(freq[:n_c][pattern[:n_c] == p]), coarse)
    # the fine band: centred on the doublet, its split plus 3 half-power widths either side
    fine = np.unique(freq[n_c:])
    width = max((f_true[1] - f_true[0]) + 6 * max(f_true) * q_true,
                4 * params.span_hz / (params.coarse_points - 1))
    assert np.mean([fine.min(), fine.max()]) == pytest.approx(fit.operating_hz, abs=2.0)
    assert np.ptp(fine) == pytest.approx(width, rel=0.1)
    # each capture is its step's transient and then one window: the coarse ones 10 ms (5
    # windows of 64 periods, then the kept one), the fine ones 2 time constants of the ring
    # (16 ms: 7 windows + 1, or 8 + 1 as the coarse fit's time constant rounds), of the
    # slower mode as the coarse fit found it; with frozen idle nothing else passes between
    # two captures' ends within a sweep
    tau = 1.0 / (q_true * 2 * np.pi * f_true[0])
    window = 64 / freq
    per = np.diff(t_cap) / window[1:]
    coarse_w = per[: params.coarse_points - 1]                 # pattern 1's coarse sweep
    fine_w = per[n_c: n_c + params.fine_points - 1]             # pattern 2's fine sweep
    assert np.allclose(coarse_w, 6, atol=0.02), coarse_w
    want = math.ceil(params.fine_settle_tc * tau / float(window[n_c:].min()) - 1e-9) + 1
    assert want == 8 and np.allclose(fine_w, np.round(fine_w), atol=0.02), fine_w
    assert np.all((np.round(fine_w) >= want) & (np.round(fine_w) <= want + 1)), (fine_w, want)
    assert np.ptp(np.round(fine_w)) == 0, fine_w            # one settle for the whole sweep
    # the patterns: coarse 1 up then 2 down, fine 2 up then 1 down (one ramp fewer)
    assert list(pattern[[0, n_c - 1, n_c, -1]]) == [0, 1, 1, 0]
    assert np.all(np.diff(freq[:params.coarse_points]) > 0)
    assert np.all(np.diff(freq[params.coarse_points:n_c]) < 0)
    assert np.all(np.diff(freq[n_c:n_c + params.fine_points]) > 0)
    assert np.all(np.diff(freq[n_c + params.fine_points:]) < 0)
    # responses per unit drive: the peaks are of the ring's modal gain (the two modes 12 Hz
    # apart share the pattern: measured 0.76 of it)
    for j in (0, 2):
        peak = np.max(np.abs(res.responses[:, j:j + 2]))
        assert 0.5 * handle_modal_gain < peak < 1.2 * handle_modal_gain, (j, peak)


@contextlib.contextmanager
def _on_eq27_path(extra: str = ""):
    """The ideal bench (plus ``extra`` bench text) energised on the paper's Eq. 27 path (no
    calibrate() call: the closed-loop tests must not depend on it; on the ideal bench it is
    a good path), and a plain PID that need not land well, only be reported right:
    (bench, handle, loop, cpr)."""
    from procedures.identify import NOMINAL_CALIBRATION
    from procedures.tune import TuneParams
    from procedures.tuning import baseline_loop

    with bench_of(IDEAL + extra) as (bench, handle):
        bench.fpga.load_calibration(NOMINAL_CALIBRATION)
        bench.fpga.frequency_hz = FREQ
        energise(bench)
        yield bench, handle, baseline_loop((0.8, 0.1, 0.8), TuneParams()), \
            bench.fpga.encoder_cpr


def _true_error_counts(target_counts: int, angle_rad: float, cpr: int) -> float:
    return target_counts - angle_rad * cpr / (2 * math.pi)


def test_step_test_reports_where_the_rotor_ended(tmp_path: Path) -> None:
    from procedures.steptest import StepParams, run_steps

    # an encoder of 8192 counts, not the default 16384: the counts are the bench's
    with _on_eq27_path("[emulator.sensors]\nencoder_bits = 13\n") as (bench, handle, loop,
                                                                       cpr):
        assert cpr == 8192
        run = RunStore(tmp_path).create("step-test", params={}, bench={},
                                        bench_id=bench.bench_id)
        sp = StepParams(steps_rad=(math.radians(20.0), math.radians(-10.0)), pre_s=0.2,
                        hold_s=4.0, loop=loop)
        with run:
            steps = run_steps(bench, run, sp)
        angle = handle.truth()["angle_rad"]
        off = not any(handle.truth()["actuator_inputs"])
    assert off                                   # the outputs are off afterwards
    true_err = _true_error_counts(steps.target_counts, angle, cpr)
    lo, hi = steps.final_error_range_counts
    assert lo < true_err <= hi, (lo, true_err, hi)
    assert steps.final.settled
    assert len(steps.metrics) == 2 and len(steps.loop_errors_counts) == 2
    assert steps.step_times == pytest.approx([0.2, 4.2])
    assert len(steps.metric_ranges) == 2
    for m, r in zip(steps.metrics, steps.metric_ranges, strict=True):
        assert 0.5 < m.rise_time_s < 3.0 and 2 < m.overshoot_pct < 40
        lo_r, hi_r = r["rise_time_range_s"]
        assert lo_r <= m.rise_time_s <= hi_r
        assert m.steady_state_error_counts == pytest.approx(
            m.steady_state_error_rad * cpr / (2 * math.pi))
        assert 0.1 < m.peak_abs_u <= sp.loop["u_max"] + 1e-9
    # the reference went up by the first step and down by the second (in whole counts)
    count = 2 * math.pi / cpr
    assert steps.ref[-1] == pytest.approx(sum(sp.steps_rad), abs=count)
    assert np.max(steps.ref) == pytest.approx(sp.steps_rad[0], abs=count)
    assert steps.theta[0] == 0.0 and steps.t[0] == 0.0
    assert steps.t[-1] == pytest.approx(sp.pre_s + 2 * sp.hold_s, abs=0.01)
    assert steps.pre_swing_counts <= 2
    # the loop log's own error at the end of each step, from its counts
    assert abs(steps.loop_error_counts - steps.final_error_counts) <= 10
    assert steps.u.shape == steps.t.shape and isinstance(steps.notes, tuple)
    for i, (m, r) in enumerate(zip(steps.metrics, steps.metric_ranges, strict=True)):
        # times from each step's own start; ranges a few samples and +-1 count wide
        assert 0 < m.peak_time_s < sp.hold_s, (i, m.peak_time_s)
        lo_r, hi_r = r["rise_time_range_s"]
        assert hi_r - lo_r <= 0.05
        lo_e, hi_e = r["steady_state_error_range_counts"]
        assert hi_e - lo_e == pytest.approx(2.0)
        # +-1 count of this encoder; the settling range in the step's own time (this PID
        # does not settle into 2 %: open above, from the step's last sample outside)
        lo_r, hi_r = r["steady_state_error_range_rad"]
        assert hi_r - lo_r == pytest.approx(2 * count)
        lo_s, hi_s = r["settling_time_range_s"]
        assert 0 <= lo_s < sp.hold_s and (math.isnan(m.settling_time_s)
                                          or lo_s <= m.settling_time_s <= hi_s), (i, lo_s)
    with h5py.File(run.path, "r") as f:
        log = f["entry/loop_log"]
        n = int(log.attrs["points"])
        assert n == steps.t.size
        assert np.allclose(log["position"][:n], steps.theta)
        assert {k: log[k].attrs["units"] for k in log} == \
            {"t": b"s", "reference": b"rad", "position": b"rad", "u": b"1", "freq_hz": b"Hz"}
        pre = log["t"][:n] < sp.pre_s
        counts = np.round(log["position"][:n][pre] * cpr / (2 * math.pi))
    assert steps.pre_swing_counts == pytest.approx(float(np.ptp(counts)), abs=1.0)


def test_move_reports_where_the_rotor_ended(tmp_path: Path, monkeypatch) -> None:
    import procedures.move as pm
    from procedures.move import MoveParams, move

    waits: list[dict] = []
    monkeypatch.setattr(pm, "wait_still_held", lambda _bench, **kw: waits.append(kw))
    with _on_eq27_path() as (bench, handle, loop, cpr):
        bench.fpga.wait_device(0.3)      # the device's clock is not 0 when the move starts
        start = handle.truth()["angle_rad"]
        run = RunStore(tmp_path).create("move", params={}, bench={}, bench_id=bench.bench_id)
        mp = MoveParams(value_rad=math.radians(15.0), mode="by", timeout_s=8.0,
                        tolerance_rad=math.radians(0.2))
        with run:
            mv = move(bench, run, loop, mp)
        angle = handle.truth()["angle_rad"]
        off = not any(handle.truth()["actuator_inputs"])
    assert off
    true_err = _true_error_counts(mv.target_counts, angle, cpr)
    lo, hi = mv.final_error_range_counts
    assert lo < true_err <= hi, (lo, true_err, hi)
    assert mv.start_rad == pytest.approx(start, abs=2 * math.pi / cpr)
    assert mv.target_rad == pytest.approx(mv.start_rad + mp.value_rad)
    assert mv.target_counts == round(mv.target_rad * cpr / (2 * math.pi))
    assert mv.cpr == cpr and mv.final.settled
    # the verdict holds for every true error the reading allows (here: not within 0.2 deg)
    assert mv.within(mp.tolerance_rad) == (max(abs(lo), abs(hi)) * 2 * math.pi / cpr
                                           <= mp.tolerance_rad)
    assert not mv.within(mp.tolerance_rad) and mv.within(math.pi)
    # it ran to --timeout (the loop never settled into the band): the whole log, on disk,
    # time from 0 and the position against it (the default plot)
    assert mv.loop_time_s == pytest.approx(mp.timeout_s, abs=0.01)
    assert waits == []            # ended by --timeout: landed without waiting held
    assert abs(mv.loop_error_counts) < 200
    with h5py.File(run.path, "r") as f:
        log = f["entry/loop_log"]
        n = int(log.attrs["points"])
        t = log["t"][:n]
        assert t[0] == 0.0 and t[-1] == pytest.approx(mv.loop_time_s, abs=1e-6)
        assert np.all(np.diff(t) > 0)
        assert log["reference"][0] == pytest.approx(mv.target_rad, abs=2 * math.pi / cpr)
        assert f["entry"].attrs.get("default") in (b"loop_log", "loop_log")
        assert {k: log[k].attrs["units"] for k in log} == \
            {"t": b"s", "reference": b"rad", "position": b"rad", "u": b"1", "freq_hz": b"Hz"}
        assert log.attrs["signal"] in (b"position", "position")
        assert [a.decode() if isinstance(a, bytes) else a for a in log.attrs["axes"]] == ["t"]
    # the target is absolute (the rotor started at 0.7 rad): by 15 deg from there
    assert mv.start_rad == pytest.approx(0.7, abs=0.01)
    assert isinstance(mv.notes, tuple)


def _resting(loop: dict, cpr: int, band_counts: float) -> dict:
    """``loop`` with a rest band: the device ends the loop once the rotor has rested in it."""
    q = 2 * math.pi / cpr
    return {**loop, "rest_band": band_counts * q, "rest_exit": 3 * band_counts * q,
            "rest_still": 50}


def test_move_that_settles_before_the_timeout_waits_held(tmp_path: Path,
                                                         monkeypatch) -> None:
    """A loop that comes to rest (here in a wide band: this PID stops ~60 counts short)
    ends before --timeout; the device then keeps it closed until the count stands still,
    and only then lands it. The move's log is the run's default plot even after another."""
    import procedures.move as pm
    from procedures.closedloop import wait_still_held

    waits: list[dict] = []

    def recorded(bench, **kw):
        waits.append(kw)
        # frozen idle: the count cannot change between requests, so a short still time
        # gives the same answer as HELD_STILL_S at a fraction of its wall time
        return wait_still_held(bench, **{**kw, "still_s": 0.05})

    monkeypatch.setattr(pm, "wait_still_held", recorded)
    with _on_eq27_path() as (bench, handle, loop, cpr):
        run = RunStore(tmp_path).create("move", params={}, bench={}, bench_id=bench.bench_id)
        mp = pm.MoveParams(value_rad=math.radians(15.0), mode="by", timeout_s=8.0)
        with run:
            run.stream("before", {"x": "1"}).append_many({"x": np.zeros(2)})
            mv = pm.move(bench, run, _resting(loop, cpr, 80.0), mp)
        angle = handle.truth()["angle_rad"]
        off = not any(handle.truth()["actuator_inputs"])
    assert off and mv.final.settled
    lo, hi = mv.final_error_range_counts
    assert lo < _true_error_counts(mv.target_counts, angle, cpr) <= hi
    assert abs(mv.final_error_counts) <= 80 + 2          # rested in the band, landed there
    assert mv.loop_time_s < mp.timeout_s - 1.0            # measured 2.8 s
    assert waits == [{"still_s": pm.HELD_STILL_S, "timeout_s": pm.HELD_TIMEOUT_S}]
    with h5py.File(run.path, "r") as f:
        assert f["entry"].attrs.get("default") in (b"loop_log", "loop_log")


def test_move_hold_holds_until_interrupted(tmp_path: Path, monkeypatch) -> None:
    """``--hold``: the loop holds the target in consecutive operations (shortened here to
    4 s) without a settle end, the log continuous across them, until Ctrl-C; the device
    holds the rotor where the log says it is."""
    import procedures.move as pm

    monkeypatch.setattr(pm, "HOLD_CHUNK_S", 4.0)
    with _on_eq27_path() as (bench, handle, loop, cpr):
        bench.fpga.wait_device(0.3)      # the device's clock is not 0 when the move starts
        checks = 0
        check = bench.check

        def interrupt_third() -> None:     # Ctrl-C during the fourth operation
            nonlocal checks
            check()
            checks += 1
            if checks == 4:
                raise KeyboardInterrupt

        bench.check = interrupt_third
        run = RunStore(tmp_path).create("move", params={}, bench={}, bench_id=bench.bench_id)
        # a rest band the rotor reaches (see the test above) and a --timeout unlike the chunk
        mp = pm.MoveParams(value_rad=math.radians(15.0), mode="by", timeout_s=1.0, hold=True)
        with pytest.raises(KeyboardInterrupt), run:
            pm.move(bench, run, _resting(loop, cpr, 80.0), mp)
        angle = handle.truth()["angle_rad"]
        with h5py.File(run.path, "r") as f:
            log = f["entry/loop_log"]
            n = int(log.attrs["points"])
            t, pos = log["t"][:n], log["position"][:n]
            target = float(log["reference"][0])
        bench.check = check
        bench.fpga.ramp_to_zero()
    assert checks == 4
    # three whole operations on disk (the fourth was interrupted before it was stored), on
    # one time axis, the device's: strictly increasing across the joins (no repeated time)
    assert t[0] == 0.0 and np.all(np.diff(t) > 0)
    assert t[-1] == pytest.approx(3 * 4.0, abs=0.01)
    # held: the rotor is where the loop last read it, near the target
    assert abs(angle - pos[-1]) <= 2 * 2 * math.pi / cpr
    assert abs(angle - target) <= 82 * 2 * math.pi / cpr

