"""Step metrics: analytic cases, and agreement with python-control's step_info."""

from __future__ import annotations

import math

import numpy as np
import pytest

from labctl.core.errors import InputError
from procedures.steptest import StepParams, reference, step_metrics


def second_order(t, zeta, wn):
    wd = wn * math.sqrt(1 - zeta**2)
    return 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2)
                                         * np.sin(wd * t))


def test_second_order_overshoot_matches_the_formula() -> None:
    t = np.linspace(0, 10, 20001)
    zeta = 0.3
    m = step_metrics(t, 2.0 * second_order(t, zeta, 4.0), 2.0)
    expected = 100 * math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2))
    assert m.overshoot_pct == pytest.approx(expected, rel=1e-3)
    assert m.peak_time_s == pytest.approx(math.pi / (4.0 * math.sqrt(1 - zeta**2)), rel=1e-3)
    assert abs(m.steady_state_error_rad) < 1e-3


def test_agrees_with_python_control_step_info_on_the_same_data() -> None:
    control = pytest.importorskip("control")
    rng = np.random.default_rng(0)
    t = np.linspace(0, 6, 6001)
    for zeta, wn, gain in ((0.3, 4.0, 1.0), (0.7, 2.0, 1.5), (1.2, 3.0, -0.8)):
        if zeta < 1:
            y = gain * second_order(t, zeta, wn)
        else:
            sys = control.tf([wn**2], [1, 2 * zeta * wn, wn**2])
            y = gain * control.step_response(sys, T=t).outputs
        y = y + 1e-4 * rng.normal(size=t.size)
        ref = control.step_info(y, T=t)
        mine = step_metrics(t, y, gain, final="last")
        assert mine.rise_time_s == pytest.approx(ref["RiseTime"], abs=1e-12)
        assert mine.settling_time_s == pytest.approx(ref["SettlingTime"], abs=1e-12)
        assert mine.overshoot_pct == pytest.approx(ref["Overshoot"], abs=1e-9)
        assert mine.peak_time_s == pytest.approx(ref["PeakTime"], abs=1e-12)


def test_steady_state_error_from_a_stuck_response() -> None:
    # friction stops the rotor 5 counts short: the commanded step is the reference
    t = np.linspace(0, 2, 2001)
    step = math.pi / 2
    short = 5 * 2 * math.pi / 16384
    y = (step - short) * (1 - np.exp(-t / 0.1))
    m = step_metrics(t, y, step)
    assert m.steady_state_error_counts == pytest.approx(5, abs=0.01)
    assert m.overshoot_pct == 0
    never = step_metrics(t, 0.5 * y, step)
    assert math.isnan(never.settling_time_s)


def test_reference_sequence_and_validation() -> None:
    p = StepParams(steps_rad=(1.0, -0.5), pre_s=0.2, hold_s=1.0)
    assert reference(p) == [(0.0, 0.0), (0.2, 0.0), (0.2, 1.0), (1.2, 1.0), (1.2, 0.5)]
    with pytest.raises(InputError):
        StepParams(steps_rad=(0.0,)).validate()
    with pytest.raises(InputError):
        step_metrics(np.arange(3.0), np.arange(3.0), 0.0)


def test_cli_step_test_and_move_on_the_emulator(tmp_path) -> None:
    import json
    from pathlib import Path

    from labctl.core.store.reader import open_run

    from .conftest import run_labctl
    from .test_calibrate import IDEAL_RING

    bench = tmp_path / "b.toml"
    bench.write_text(IDEAL_RING)
    out = tmp_path / "runs"
    res = run_labctl("step-test", "--bench", str(bench), "--out", str(out))
    assert res.returncode == 2 and "labctl calibrate" in res.stderr  # no calibration yet
    assert not list(out.glob("*.h5"))           # a refused start leaves no run file
    cal = run_labctl("calibrate", "--bench", str(bench), "--out", str(out), "--verify-points",
                     "5")
    assert cal.returncode == 0, cal.stderr
    res = run_labctl("step-test", "--bench", str(bench), "--out", str(out), "--json",
                     "--step-deg", "45", "--hold", "4", "--kp", "0.3")
    data = json.loads(res.stdout)               # printed whatever the verdict
    # a plain P controller stops short (friction): its dead band, u_c / kp, is ~150 counts
    # wide here (at kp 3 only ~15, and a lucky stop inside 2 counts happened): exit 4
    assert abs(data["final_error_counts"]) > 2 and not data["criteria"]["passed"]
    assert res.returncode == 4 and "counts from the target" in res.stderr
    res = run_labctl("step-test", "--bench", str(bench), "--out", str(out), "--json",
                     "--step-deg", "45", "--hold", "4", "--kp", "3",
                     "--max-error-counts", "100000", "--max-overshoot-pct", "1000")
    assert res.returncode == 0, res.stderr
    data = json.loads(res.stdout)
    assert data["criteria"]["passed"] and data["criteria"]["max_error_counts"] == 100000
    for key in ("rise_time_s", "overshoot_pct", "settling_time_s", "steady_state_error_rad"):
        assert key in data
    assert data["gains"]["kp"] == 3.0 and "kp from the command line" in data["gains_from"]
    rec = open_run(data["run_file"])
    log = rec.data("loop_log")
    assert {"t", "reference", "position", "u"} <= set(log)
    assert log["reference"][-1] == pytest.approx(math.radians(45), abs=1e-3)
    assert Path(data["figures"][0]).exists()
    # every option, resolved, with SI units (issue 15)
    assert rec.params["step_rad"] == pytest.approx(math.radians(45))
    assert rec.params["steps_rad"] == pytest.approx([math.radians(45)])
    assert rec.param_units["step_rad"] == "rad" and rec.param_units["hold_s"] == "s"
    assert rec.params["hold_s"] == 4.0 and rec.params["kp"] == 3.0
    assert rec.params["loop_kp"] == 3.0 and rec.param_units["loop_kp"] == "1/rad"
    assert rec.params["max_overshoot_fraction"] == pytest.approx(10.0)
    assert rec.fpga["protocol"] and rec.software["numpy"]
    mv = run_labctl("move", "--to-deg", "20", "--bench", str(bench), "--out", str(out),
                    "--json", "--tolerance-deg", "5")
    moved = json.loads(mv.stdout)
    # the bench file's hand-tuned PID stops where friction lets it (the truth suite judges
    # the tuned loop): what is judged here is that the verdict follows the reported error
    err_deg = math.degrees(moved["target_rad"] - moved["final_rad"])
    assert moved["final_error_deg"] == pytest.approx(err_deg, abs=0.03)
    assert mv.returncode == (0 if moved["within"] else 4), mv.stderr
    assert moved["within"] == (max(abs(e) for e in moved["final_error_range_counts"])
                               * 360 / 16384 <= 5.0)
    # the move's default plot is the position against time, not t against the index
    mrec = open_run(moved["run_file"])
    assert mrec.default == "loop_log"
    assert mrec.nxdata["loop_log"].signal == "position" and mrec.nxdata["loop_log"].axes == ["t"]
    # a controller stored by an earlier labctl (1.0 dead-zone inversion, no rest band): refused
    from labctl.core.benchstate import BenchState
    from labctl.core.store.writer import RunStore

    bench_id = next((out / "bench-state").glob("*.json")).stem
    old = RunStore(out).create("tune", params={}, bench={}, bench_id=bench_id)
    with old:
        old.provide("controller", {"rate_hz": 1000.0, "kp": 0.75, "ki": 0.0, "kd": 0.78,
                                   "d_filter_hz": 1.8, "deadzone": 0.054, "dz_band": 3e-4},
                    state=BenchState(out, bench_id))
    res = run_labctl("step-test", "--bench", str(bench), "--out", str(out), "--hold", "2")
    assert res.returncode == 2 and "re-run `labctl tune`" in res.stderr
    assert "re-run `labctl tune`" in run_labctl("move", "--by-deg", "5", "--bench", str(bench),
                                                "--out", str(out)).stderr


def test_steady_state_error_is_the_tail_mean_not_the_last_sample() -> None:
    t = np.linspace(0.0, 10.0, 1001)
    y = np.where(t < 9.0, 1.0, 0.9)          # the last 10 % averages 0.9..., the end 0.9
    y[-1] = 0.5                              # a last sample unlike the tail
    m = step_metrics(t, y, 1.0)
    tail = y[-int(0.1 * t.size):]
    assert m.steady_state_error_rad == pytest.approx(1.0 - tail.mean())
    assert m.steady_state_error_rad != pytest.approx(0.5)


def _result(final_error: int):
    from procedures.closedloop import Lasting
    from procedures.steptest import StepResult

    m = step_metrics(np.linspace(0, 1, 11), np.linspace(0, 1, 11), 1.0)
    return StepResult(t=np.zeros(3), ref=np.zeros(3), theta=np.zeros(3), u=np.zeros(3),
                      metrics=[m], step_times=[0.0], loop_errors_counts=[0.0],
                      target_counts=100, final=Lasting(100 - final_error, 0.0, True, 0.5))


@pytest.mark.parametrize("e, passed", [(-2, False), (-1, True), (0, True), (2, True),
                                       (3, False)])
def test_the_verdict_judges_every_true_error_the_count_allows(e: int, passed: bool) -> None:
    """The count floors the angle: an encoder error e is a true error in (e - 1, e], so -2
    counts may be a true -2.9 (fails a 2-count limit) and +2 at most a true 2 (passes)."""
    from procedures.steptest import StepCriteria

    res = _result(e)
    assert res.final_error_range_counts == (e - 1, e)
    v = res.verdict(StepCriteria(max_error_counts=2.0, max_overshoot_pct=10.0))
    assert v["passed"] is passed
    assert (not passed) == any("counts from the target" in f for f in v["failures"])
    assert not _result(0).verdict(StepCriteria(max_error_counts=2.0,
                                               max_overshoot_pct=-1.0))["passed"]


def test_step_title_names_files_not_absolute_paths() -> None:
    """Issue 15: the step-test figure's title carried an absolute path and was clipped."""
    from labctl.cli.commands.control import step_title

    title = step_title("kp from the command line, the rest from the controller section of "
                       "/home/lab/benches/bench-a.toml")
    assert "/home" not in title and "bench-a.toml" in title
    assert step_title("controller from /r/runs/20261216T1-tune-abc.h5") == (
        "Closed-loop step response (controller from 20261216T1-tune-abc.h5)")


@pytest.mark.parametrize("kw, ok", [
    ({"steps_rad": ()}, False), ({"pre_s": 0.0}, True), ({"pre_s": 0.5}, True),
    ({"pre_s": -0.1}, False), ({"hold_s": 0.0}, False), ({"hold_s": 0.5}, True),
    ({"pre_s": 0.0, "hold_s": 1800.0, "steps_rad": (1.0, 1.0)}, True),        # 3600 s
    ({"pre_s": 0.5, "hold_s": 1800.0, "steps_rad": (1.0, 1.0)}, False),       # 3600.5 s
    ({"pre_s": 100.0, "hold_s": 1800.0, "steps_rad": (1.0, 1.0)}, False),
    ({"pre_s": 0.0, "hold_s": 1000.0, "steps_rad": (1.0,) * 4}, False),
])
def test_step_params_ranges(kw: dict, ok: bool) -> None:
    """--pre >= 0, --hold > 0, and the whole test (pre + hold per step) within 3600 s."""
    params = StepParams(**kw)
    if ok:
        params.validate()
    else:
        with pytest.raises(InputError):
            params.validate()


def test_the_verdict_names_the_overshooting_step_and_keeps_its_limits() -> None:
    from procedures.steptest import StepCriteria

    res = _result(0)
    over = res.metrics[0].overshoot_pct
    on_limit = res.verdict(StepCriteria(max_error_counts=2.0, max_overshoot_pct=over))
    assert on_limit["passed"]
    v = res.verdict(StepCriteria(max_error_counts=2.0, max_overshoot_pct=over - 1.0))
    assert v["max_error_counts"] == 2.0 and v["max_overshoot_pct"] == over - 1.0
    assert len(v["failures"]) == 1 and v["failures"][0].startswith("step 1 overshot")


# A hand-worked step of 2 rad sampled every 0.5 s: exactly 10 % of it at t = 0.5 and 90 % at
# t = 1.5, a 10 % overshoot at t = 2, in the 2 % band (|y - 2| < 0.04) from t = 3 on.
T_HAND = 0.5 * np.arange(11)
Y_HAND = np.array([0.0, 0.2, 1.0, 1.8, 2.2, 2.1, 1.98, 2.0, 2.02, 1.99, 1.98])
U_HAND = np.array([0.1, -0.7, 0.3, 0.2, 0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0])


def test_every_metric_of_a_hand_worked_step() -> None:
    m = step_metrics(T_HAND, Y_HAND, 2.0, u=U_HAND)
    assert m.rise_time_s == pytest.approx(1.0)       # 10 % and 90 % samples count as reached
    assert m.overshoot_pct == pytest.approx(10.0)
    assert m.peak_time_s == pytest.approx(2.0)
    assert m.settling_time_s == pytest.approx(3.0)
    # default tail: the last 10 % of 11 samples is the last sample alone
    assert m.steady_state_error_rad == pytest.approx(0.02)
    assert m.steady_state_error_counts == pytest.approx(0.02 * 16384 / (2 * math.pi))
    # trapezoid of |2 - y| (by hand: 0.5 * (sum - (first + last) / 2) = 0.5 * 4.36)
    assert m.iae_rad_s == pytest.approx(2.18)
    assert m.peak_abs_u == pytest.approx(0.7)


def test_a_tail_in_seconds_averages_the_samples_within_it() -> None:
    # tail_s = 1 s: t >= 4.0, the last three samples 2.02, 1.99, 1.98
    m = step_metrics(T_HAND, Y_HAND, 2.0, tail_s=1.0)
    assert m.steady_state_error_rad == pytest.approx(2.0 - (2.02 + 1.99 + 1.98) / 3)
    # a tail shorter than the sampling still holds the last sample
    assert step_metrics(T_HAND, Y_HAND, 2.0, tail_s=0.1).steady_state_error_rad == \
        pytest.approx(0.02)


def test_without_a_loop_output_its_peak_is_undefined() -> None:
    assert math.isnan(step_metrics(T_HAND, Y_HAND, 2.0).peak_abs_u)
    assert math.isnan(step_metrics(T_HAND, Y_HAND, 2.0, u=np.array([])).peak_abs_u)


def test_a_response_always_in_the_band_settles_at_once() -> None:
    t = np.array([0.0, 0.5, 1.0, 1.5])
    m = step_metrics(t, np.full(4, 1.01), 1.0)
    assert m.settling_time_s == 0.0
    # on the band's edge is outside it (0.25 and 1.25 are exact in binary)
    edge = step_metrics(t, np.array([1.0, 1.25, 1.0, 1.0]), 1.0, settle_band=0.25)
    assert edge.settling_time_s == 1.0


def test_a_last_sample_of_zero_leaves_every_metric_undefined() -> None:
    m = step_metrics(T_HAND, np.concatenate([Y_HAND[:-1], [0.0]]), 2.0, final="last")
    for name, value in vars(m).items():
        assert isinstance(value, float) and math.isnan(value), name


def test_three_samples_are_enough_and_the_arrays_must_match() -> None:
    step_metrics(np.array([0.0, 1.0, 2.0]), np.array([0.0, 1.0, 1.0]), 1.0)
    for t, y in [(np.arange(2.0), np.arange(2.0)), (np.arange(4.0), np.arange(5.0)),
                 (np.arange(3.0), np.arange(4.0))]:
        with pytest.raises(InputError, match="matching time and response"):
            step_metrics(t, y, 1.0)


@pytest.mark.parametrize("zeta, wn, counts", [(0.3, 4.0, 40), (0.7, 3.0, 60), (0.95, 2.0, 25),
                                              (0.15, 6.0, 200)])
def test_metric_ranges_hold_the_true_figures_of_an_encoded_response(zeta, wn, counts) -> None:
    """A continuous response, read by an encoder (counts floored, at 1 kHz, from a random
    phase of the count grid): the figures of the continuous true response (1 us grid) lie
    in the ranges computed from the readings, for every offset; the ranges are tight (a
    few samples, a count)."""
    from procedures.steptest import metric_ranges

    q = 2 * math.pi / 16384
    step = counts * q
    fine = np.linspace(0.0, 6.0, 6_000_001)
    truth = step_metrics(fine, step * second_order(fine, zeta, wn), step)
    t = fine[::1000]
    rng = np.random.default_rng(counts)
    widths = []
    for offset in rng.uniform(0, q, 25):
        theta = offset + step * second_order(t, zeta, wn)
        y = (np.floor(theta / q) - np.floor(offset / q)) * q
        m = step_metrics(t, y, step)
        r = metric_ranges(t, y, step, quantum=q)
        for name, true, seen in (("rise_time_range_s", truth.rise_time_s, m.rise_time_s),
                                 ("settling_time_range_s", truth.settling_time_s,
                                  m.settling_time_s),
                                 ("overshoot_range_pct", truth.overshoot_pct,
                                  m.overshoot_pct)):
            lo, hi = r[name]
            assert lo <= true <= hi, (name, lo, true, hi)
            assert lo <= seen <= hi, (name, lo, seen, hi)
        ss_true = step - (offset + step * second_order(t[-600:], zeta, wn)
                          - offset).mean()
        lo, hi = r["steady_state_error_range_rad"]
        assert lo <= ss_true <= hi
        assert r["steady_state_error_range_counts"] == pytest.approx((lo / q, hi / q))
        widths.append(r["overshoot_range_pct"][1] - r["overshoot_range_pct"][0])
    assert max(widths) <= 200 / counts + 1e-9       # +-1 count of the step, at most


def test_metric_ranges_open_when_the_log_ends_outside_the_band() -> None:
    from procedures.steptest import metric_ranges

    t = np.linspace(0, 1, 1001)
    r = metric_ranges(t, 0.5 * t, 1.0, quantum=1e-3)
    assert r["settling_time_range_s"][1] == math.inf
    assert r["rise_time_range_s"][1] == math.inf      # never surely at 90 %


@pytest.mark.parametrize("sign, scale", [(1.0, 1.0), (-1.0, 1.0), (1.0, 0.5)])
def test_metric_ranges_by_hand(sign: float, scale: float) -> None:
    """A 12-sample step of 100 counts, worked out by hand: rise thresholds 10 / 90 counts,
    band 98..102, peak 104 (each reading within one count of the truth, one sample of 1 s
    between crossings). Mirrored for a negative step; the same in half-size counts."""
    from procedures.steptest import metric_ranges

    t = np.arange(12.0)
    y = np.array([0, 5, 30, 60, 90, 100, 104, 101, 100, 99, 100, 100.0]) * sign * scale
    step, q = 100.0 * sign * scale, scale
    r = metric_ranges(t, y, step, quantum=q)
    # 10 %: could be crossed by sample 2 (t 1..2), must be; 90 %: could at 4, must at 5
    assert r["rise_time_range_s"] == pytest.approx((1.0, 4.0))
    # last surely outside the band: sample 6 (104); last possibly: 6 as well -> t[7]
    assert r["settling_time_range_s"] == pytest.approx((6.0, 7.0))
    assert r["overshoot_range_pct"] == pytest.approx((3.0, 5.0))
    # the tail: the last 10 % (one sample, 100): error 0 +- 1 count
    assert r["steady_state_error_range_rad"] == pytest.approx((-q, q))
    assert r["steady_state_error_range_counts"] == pytest.approx((-1.0, 1.0))
    m = step_metrics(t, y, step)
    assert 1.0 <= m.rise_time_s <= 4.0 and 6.0 <= m.settling_time_s <= 7.0
    # the last 3 s (samples 8..11, mean 99.75): 0.25 counts short
    r3 = metric_ranges(t, y, step, quantum=q, tail_s=3.0)
    assert r3["steady_state_error_range_counts"] == pytest.approx(
        (0.25 * sign - 1.0, 0.25 * sign + 1.0))
    # never surely at 90 %, never settled: open upper bounds
    flat = np.where(t < 4, y, 0.8 * step)
    r_open = metric_ranges(t, flat, step, quantum=q)
    assert r_open["rise_time_range_s"][1] == math.inf
    assert r_open["settling_time_range_s"] == (pytest.approx(11.0), math.inf)
    # inside the band from the first sample: settled at t[0] either way
    still = np.full(t.size, step)
    assert metric_ranges(t, still, step, quantum=q)["settling_time_range_s"] == (0.0, 0.0)


def test_metric_ranges_at_exact_thresholds_on_short_and_long_logs() -> None:
    """Readings exactly one count from a threshold (integer counts against thresholds of a
    100-count step land there often) count as possibly and surely across it; one-, two-
    and three-sample logs; the tail's sample count from the log's length. Worked by hand."""
    from procedures.steptest import metric_ranges

    t = np.arange(12.0)
    # 9 + 1 = 10 (may be at 10 %), 11 - 1 = 10 (must be), 89 + 1 = 90, 91 - 1 = 90; 103 - 1
    # = 102 (surely above the band) is the last reading outside it; the last reading 99
    a = np.array([0, 9, 11, 50, 89, 91, 97, 103, 101, 100, 100, 99.0])
    r = metric_ranges(t, a, 100.0, quantum=1.0)
    # 10 %: could at t 1 (minus a sample), must at 2; 90 %: could at 4 - 1, must at 5
    assert r["rise_time_range_s"] == pytest.approx((1.0, 5.0))
    assert r["settling_time_range_s"] == pytest.approx((7.0, 8.0))
    assert r["overshoot_range_pct"] == pytest.approx((2.0, 4.0))
    # the tail is one sample (10 % of 12): 99, one count short
    assert r["steady_state_error_range_counts"] == pytest.approx((0.0, 2.0))
    # a tail of 0.5 s holds one sample as well
    assert metric_ranges(t, a, 100.0, quantum=1.0, tail_s=0.5)[
        "steady_state_error_range_counts"] == pytest.approx((0.0, 2.0))
    # 97 + 1 = 98 (surely below the band) as the last reading outside it
    b = np.array([0, 9, 11, 50, 89, 91, 103, 97, 99, 100, 100, 100.0])
    assert metric_ranges(t, b, 100.0, quantum=1.0)["settling_time_range_s"] == \
        pytest.approx((7.0, 8.0))
    # 20 samples: the tail is the last two (100, 99): 0.5 counts short
    c = np.concatenate([a[:9], np.full(9, 100.0), [100.0, 99.0]])
    assert metric_ranges(np.arange(20.0), c, 100.0, quantum=1.0)[
        "steady_state_error_range_counts"] == pytest.approx((-0.5, 1.5))
    # one sample: no sample interval to widen by
    one = metric_ranges(np.array([0.0]), np.array([100.0]), 100.0, quantum=1.0)
    assert one["rise_time_range_s"] == (0.0, 0.0)
    # two samples, 1 s apart: the crossings lie somewhere in that second
    two = metric_ranges(np.array([0.0, 1.0]), np.array([0.0, 100.0]), 100.0, quantum=1.0)
    assert two["rise_time_range_s"] == pytest.approx((0.0, 1.0))
    # three: only the last reading is surely at 90 %
    three = metric_ranges(np.arange(3.0), np.array([0.0, 50.0, 100.0]), 100.0, quantum=1.0)
    assert three["rise_time_range_s"] == pytest.approx((0.0, 2.0))
    assert three["steady_state_error_range_counts"] == pytest.approx((-1.0, 1.0))
