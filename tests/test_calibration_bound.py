"""The calibration's bound of the true TWR (procedures/twrbound.py), judged by the truth.

The numerics are checked against sampled sensor gains and the doublet's exact algebra; the
coverage test calibrates emulated benches with planted sensor gain error and k-1
contamination up to the stated tolerances and reads the true A_f, A_b from the emulator
after re-driving the stored path at u = +-1 (the procedure never sees the truth).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from labctl.core.store.writer import RunStore
from procedures.calibrate import (
    CalibrateParams,
    calibrate,
    check_bound,
    check_targets,
    stored_entry,
)
from procedures.capture import capture_current
from procedures.twrbound import (
    Tolerances,
    contamination_coupling,
    gain_variance,
    tail_radius2,
    twr_bound,
)

from .test_calibrate import emulated

#: The working doublet of these benches (the emulator's defaults: freq_offset 35 Hz, split
#: 20 Hz, Q 700) as `find_resonance` measured it on this ring (coarse 14 + fine 14 points):
#: measured once and reused, because a resonance run per seed would cost 11-17 s each.
DOUBLET = ((28025.06, 700.3), (28045.08, 697.3))
OPERATING_HZ = 28035.07
#: 6 time constants: with the raised slew limit below, the envelope's lag behind a ramp
#: (tau x slew, 16 % of the change) must decay to well below the TWR resolved (e^-6 of it)
SETTLE_S = 6 * 7.95e-3


def test_gain_term_covers_sampled_sensor_gains() -> None:
    """beta = |sum eps_r e^{-2ik theta_r}| / sum g_r for eps_r ~ N(0, e^2): the radius used
    at tail alpha must exceed beta in at least 1 - alpha of the draws (k = 11, n = 3)."""
    e, k = 0.02, 11
    rng = np.random.default_rng(3)
    eps = rng.standard_normal((200_000, 3)) * e
    th = 2 * np.pi * np.arange(3) / 3
    beta = np.abs(eps @ np.exp(-2j * k * th)) / np.sum(1 + eps, axis=1)
    for alpha in (0.1, 0.01, 0.002):
        radius = math.sqrt(tail_radius2(alpha, 0) * gain_variance(e, k))
        assert np.mean(beta > radius) <= alpha
        assert np.mean(beta > 0.9 * radius) > 0.5 * alpha  # and not far too wide
    assert gain_variance(e, k) == pytest.approx(e * e / 3, rel=0.1)


def test_noise_quantile_with_estimated_variance() -> None:
    """|n|^2 / s_hat^2 is F(2, dof) for a variance estimated with dof degrees of freedom."""
    rng = np.random.default_rng(4)
    m, trials, alpha = 8, 100_000, 0.01
    w = (rng.standard_normal((trials, m)) + 1j * rng.standard_normal((trials, m))) / math.sqrt(2)
    s_hat2 = np.sum(np.abs(w - w.mean(axis=1, keepdims=True)) ** 2, axis=1) / (m - 1)
    n = (rng.standard_normal(trials) + 1j * rng.standard_normal(trials)) / math.sqrt(2)
    q = tail_radius2(alpha, 2 * (m - 1))
    assert np.mean(np.abs(n) ** 2 > q * s_hat2) == pytest.approx(alpha, abs=0.002)
    assert tail_radius2(alpha, 0) == pytest.approx(math.log(100))


def test_contamination_coupling_is_the_doublet_algebra() -> None:
    # the split doublet driven midway couples the directions by about c/2 (docs/calibration.md)
    o = contamination_coupling(0.02, OPERATING_HZ, DOUBLET)
    assert 0.008 < o < 0.012
    # a degenerate doublet does not couple them; a zero tolerance needs no doublet
    assert contamination_coupling(0.05, 28000.0, ((28000.0, 700.0), (28000.0, 700.0))) == 0.0
    assert contamination_coupling(0.0, 28000.0, None) == 0.0
    assert math.isinf(contamination_coupling(0.01, 28000.0, None))


def test_bound_brackets_and_names_its_source() -> None:
    tol = Tolerances(gain=0.0, contamination=0.0)
    b = twr_bound(1e-6, 1e-9, 1e-10, 28, tol, 11, 0.0)
    assert b.estimate == pytest.approx(1e-3)
    assert b.lower <= b.estimate <= b.upper < 0.002
    assert b.dominant == "noise"
    b = twr_bound(1e-6, 1e-9, 1e-10, 28, Tolerances(0.02, 0.02), 11, 0.01)
    assert b.dominant == "sensor gains" and b.upper > 0.02 + 0.01
    # a standing wave: the bound of min/max cannot exceed 1
    assert twr_bound(1e-6, 0.99e-6, 1e-8, 28, Tolerances(), 11, 0.005).upper == 1.0


def test_report_says_no_bound_for_an_older_calibration() -> None:
    from labctl.cli.commands.report import calibrate_rows

    old = {"twr_at": {"-1": 0.001, "1": 0.002}}            # results of the previous version
    assert [v for _, v in calibrate_rows(old)] == ["0.001 / no bound", "0.002 / no bound"]
    new = {**old, "twr_bound_at": {"-1": 0.03, "1": 0.031},
           "bound_terms": {"-1": {"dominant": "sensor gains"}, "1": {"dominant": "noise"}}}
    assert calibrate_rows(new)[1][1] == "0.002 / 0.031 (dominant: noise)"


def _bench(seed: int, gain: float, c_minus: float, c_plus: float) -> str:
    # the slew limit is raised (default 5/s) so each bench's amplitude ramps cost little
    # emulated time; at 50/s the envelope's lag left 0.3 % after 5 time constants
    return f"""
[limits]
max_slew_per_s = 20.0
[emulator]
seed = {seed}
[emulator.actuators]
gains = [1.0, 0.8, 0.6]
phase_lags_deg = [0.0, 30.0, -40.0]
[emulator.ring]
contamination = [{c_minus}, {c_plus}]
[emulator.sensors]
gain_error = {gain}
"""


#: 20 benches: planted sensor gain error (rms of the per-sensor draw) and k-1 contamination
#: up to the stated 2 % / 2 %, size and sign varied (k+1 too, which costs nothing); two clean
CASES = [(100 + i, g, c, -0.5 * c if i % 3 else 0.02) for i, (g, c) in enumerate([
    (0.02, 0.02), (0.02, -0.02), (0.01, 0.02), (0.02, -0.01), (0.015, 0.015),
    (0.005, -0.02), (0.02, 0.005), (0.01, -0.01), (0.02, 0.0), (0.0, 0.02),
    (0.015, -0.015), (0.02, 0.01), (0.005, 0.005), (0.01, -0.02), (0.02, -0.005),
    (0.015, 0.02), (0.02, 0.02), (0.01, 0.0), (0.0, 0.0), (0.0, 0.0)])]


def _true_twr(bench, handle, u: float) -> float:
    bench.fpga.ramp_to_u(u)
    capture_current(bench, 11, settle_s=SETTLE_S)  # device-timed settling
    t = handle.truth()
    fa, fb = abs(t["A_f"]), abs(t["A_b"])
    return min(fa, fb) / max(fa, fb)


@pytest.mark.slow
def test_bound_covers_the_truth_on_20_benches(tmp_path: Path) -> None:
    rows, misses = [], []
    for seed, gain, cm, cp in CASES:
        with emulated(_bench(seed, gain, cm, cp), tmp_path) as (bench, handle):
            run = RunStore(tmp_path).create("calibrate", params={}, bench={},
                                            bench_id=bench.bench_id)
            params = CalibrateParams(freq_hz=OPERATING_HZ, settle_s=SETTLE_S, verify_points=3,
                                     verify_before=False, gain_tolerance=0.02,
                                     contamination_tolerance=0.02, doublet=DOUBLET)
            with run:
                result = calibrate(bench, run, params)
            assert check_targets(result, params) == []
            assert check_bound(result, params) == []
            # re-drive the *stored* path, as a later command would load it
            bench.fpga.load_calibration(stored_entry(result, params), source=str(run.path))
            bound = result.twr_bound_at()
            assert bound is not None
            for end in ("-1", "1"):
                truth = _true_twr(bench, handle, float(end))
                rows.append((seed, gain, cm, end, result.twr_at()[end], bound[end], truth))
                if not truth <= bound[end]:
                    misses.append(rows[-1])
                assert bound[end] <= 0.05, rows[-1]          # useful at 2 % / 2 %
            if gain == 0.0 and cm == 0.0:                      # a clean bench
                assert result.measurements <= 6
                assert max(r[-1] for r in rows[-2:]) <= 0.01
    table = "\n".join(f"seed {r[0]} gain {r[1]:.3f} k-1 {r[2]:+.3f} u={r[3]:>2}: estimate "
                      f"{r[4]:.4f} bound {r[5]:.4f} truth {r[6]:.4f}" for r in rows)
    print(table)  # shown with pytest -s: the table of docs/calibration.md
    assert len(misses) <= 0.05 * len(rows), f"misses: {misses}\n{table}"
    # the planted errors are seen by the truth, not by the sensors: without the bound the
    # estimate would have been taken for the truth
    assert sum(r[6] > 3 * r[4] + 0.005 for r in rows) >= 10, table


def test_verified_bounds_fall_back_or_say_why_there_is_none() -> None:
    from procedures.calibrate import verified_bounds

    sweep = {"A_f": np.array([1e-6, 0.5e-6, 1e-9]), "A_b": np.array([1e-9, 0.5e-6, 1e-6]),
             "sigma": np.array([2e-9, math.nan, 2e-9]), "dof": np.array([28, 0, 28])}
    params = CalibrateParams(freq_hz=OPERATING_HZ, doublet=DOUBLET)
    bounds, why = verified_bounds(sweep, params, (2e-9, 12))
    assert bounds is not None and why == ""
    assert bounds[0].upper == pytest.approx(bounds[2].upper) and bounds[1].upper == 1.0
    # single-window captures and no residual: no noise estimate, so no bound
    assert verified_bounds(sweep, params)[0] is None
    # no resonance known: the k-1 term cannot be sized
    bounds, why = verified_bounds(sweep, CalibrateParams(freq_hz=OPERATING_HZ), (2e-9, 12))
    assert bounds is None and "labctl resonance" in why
    # ... unless the bench file states no k-1 contamination
    free = CalibrateParams(freq_hz=OPERATING_HZ, contamination_tolerance=0.0)
    assert verified_bounds(sweep, free, (2e-9, 12))[0] is not None
