"""Unit tests of the calibration's pure parts (no bench), written for ``make mutate``.

``tests/test_calibrate.py`` runs the whole calibration on the emulator (seconds per test);
these pin the helpers and the result's figures against hand-computed values, fast enough to
run once per mutant (docs/testing.md).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from labctl.core.errors import HardwareError, InputError
from labctl.core.wavemap import Line, ideal_twr
from procedures.calibrate import (
    CalibrateParams,
    CalibrationResult,
    _check_channels,
    _levelled_amplitudes,
    _noise,
    check_bound,
    check_targets,
    verified_bounds,
)
from procedures.influence import ControlLine, Influence
from procedures.twrbound import TwrBound


def _influence(strength: tuple[float, float, float] = (1.0, 1.0, 1.0),
               sigma: float = math.nan) -> Influence:
    s = np.asarray(strength)
    return Influence(bf=s * (1.0 + 0j), bb=s * 0.5j, sigma=sigma, captures=3)


def _result(u: np.ndarray, twr: np.ndarray, bounds: list[TwrBound] | None = None
            ) -> CalibrationResult:
    line = Line(0.5, 1.0, 0.5, 1.0)
    n = u.size
    return CalibrationResult(
        line=line, control=ControlLine(line, (0.5,) * 3, (0.5,) * 3),
        symmetric=(0.5, 1.0, 0.0), line_sigma={}, points={}, remap_u=u, remap_v=u,
        amplitudes=np.full((n, 3), 0.5), path_phases=np.zeros((n, 3)),
        influence=_influence(), measurements=0, verification_captures=0,
        after={"u": u, "twr": twr, "rms": np.linspace(1.0, 2.0, n)}, bounds=bounds)


def test_validate_accepts_the_edges_of_every_range() -> None:
    CalibrateParams(drive=0.5, n_periods=64, capture_windows=8).validate(0.5)
    CalibrateParams(n_periods=1, capture_windows=1, settle_s=0.0, verify_points=3,
                    confidence=0.5).validate(1.0)
    # --no-level alone (no --gap-um) is valid; a gap of 1 nm is a gap
    CalibrateParams(level_amplitude=False).validate(0.5)
    CalibrateParams(gap_m=1e-9).validate(0.5)


@pytest.mark.parametrize("kw", [
    {"drive": 0.0}, {"drive": 0.51}, {"n_periods": 0, "capture_windows": 1},
    {"n_periods": 65, "capture_windows": 1}, {"settle_s": -1e-9}, {"settle_s": math.inf},
    {"verify_points": 2}, {"capture_windows": 0}, {"n_periods": 60, "capture_windows": 8},
    {"confidence": 0.0}, {"confidence": 1.0}, {"target_twr_bound": 0.0},
    {"gap_m": 0.0}, {"gap_m": math.inf}, {"gap_m": -1e-6},
    {"gap_m": 80e-6, "level_amplitude": False},
])
def test_validate_refuses_outside_every_range(kw: dict) -> None:
    with pytest.raises(InputError):
        CalibrateParams(**kw).validate(0.5)


def test_tolerances_are_the_stated_ones() -> None:
    tol = CalibrateParams(gain_tolerance=0.02, contamination_tolerance=0.03,
                          confidence=0.9).tolerances()
    assert (tol.gain, tol.contamination, tol.confidence) == (0.02, 0.03, 0.9)


def test_noise_is_the_fit_residual_else_the_rms_window_scatter() -> None:
    assert _noise(_influence(sigma=2e-9), [1.0]) == 2e-9
    # rms of 3 and 4 (the NaN scatter of a single-window capture is skipped): sqrt(12.5)
    assert _noise(_influence(), [3.0, math.nan, 4.0]) == pytest.approx(math.sqrt(12.5))
    assert math.isnan(_noise(_influence(), [math.nan]))


def test_a_channel_below_the_ratio_of_the_median_is_dead() -> None:
    _check_channels(_influence((1.0, 0.21, 1.0)), 0.2)
    with pytest.raises(HardwareError, match="actuator 2"):
        _check_channels(_influence((1.0, 0.19, 1.0)), 0.2)
    with pytest.raises(HardwareError, match="actuator 3"):
        _check_channels(_influence((1.0, 1.0, 0.0)), 0.2)


def test_result_reads_the_ends_by_u_not_by_position() -> None:
    u = np.array([1.0, 0.0, -1.0])        # descending: the ends are found by value
    twr = ideal_twr(u) + np.array([0.01, -0.03, 0.02])
    res = _result(u, twr)
    assert res.twr_at() == pytest.approx({"-1": twr[2], "1": twr[0]})
    assert res.max_twr_error() == pytest.approx(0.03)
    assert res.twr_bound_at() is None and res.twr_bound_along() is None
    assert res.bound_terms() is None and res.twr_error_bound() is None
    assert check_bound(res, CalibrateParams()) is None


def test_result_bounds_at_the_ends_and_their_worst_distance_from_ideal() -> None:
    u = np.array([1.0, 0.0, -1.0])
    ideal = ideal_twr(u)                   # 0, 1, 0
    b = [TwrBound(0.0, 0.04, 0.0, 0.03, 0.01, 0.0),
         TwrBound(1.0, 1.0, 0.9, 0.05, 0.0, 0.0),
         TwrBound(0.0, 0.06, 0.0, 0.0, 0.01, 0.05)]
    res = _result(u, ideal, b)
    assert res.twr_bound_at() == {"-1": 0.06, "1": 0.04}
    assert res.twr_bound_along() == [0.04, 1.0, 0.06]
    assert res.twr_error_bound() == pytest.approx(0.1)   # 1 - 0.9 at u = 0
    terms = res.bound_terms()
    assert terms is not None
    assert terms["1"] == {"noise": 0.03, "sensor_gains": 0.01, "contamination": 0.0,
                          "dominant": "noise"}
    assert terms["-1"]["dominant"] == "k-1 contamination"
    over = check_bound(res, CalibrateParams(target_twr_bound=0.05))
    assert over is not None and len(over) == 1 and "u = -1" in over[0]
    assert "k-1 contamination" in over[0]
    assert check_bound(res, CalibrateParams(target_twr_bound=0.06)) == []


def test_check_targets_names_each_missed_target() -> None:
    u = np.array([-1.0, 0.0, 1.0])
    res = _result(u, np.array([0.03, 1.0, 0.01]))   # ideal: 0, 1, 0
    missed = check_targets(res, CalibrateParams(target_twr_ends=0.02, target_twr_error=0.05))
    assert len(missed) == 1 and "u = -1" in missed[0]
    missed = check_targets(res, CalibrateParams(target_twr_ends=0.05, target_twr_error=0.02))
    assert len(missed) == 1 and "ideal" in missed[0]
    # a value on the target meets it
    assert check_targets(res, CalibrateParams(target_twr_ends=0.03,
                                              target_twr_error=0.0301)) == []


def test_calibration_entry_is_the_line_and_the_uniform_table() -> None:
    u = np.linspace(-1.0, 1.0, 3)
    entry = _result(u, ideal_twr(u)).calibration_entry()
    assert entry["line"] == {"s2": 0.5, "c2": 1.0, "s3": 0.5, "c3": 1.0}
    assert entry["symmetric"] == {"s": 0.5, "c": 1.0, "rms_rad": 0.0}
    assert entry["remap"] == {"u": [-1.0, 0.0, 1.0], "v": [-1.0, 0.0, 1.0]}
    assert entry["table"]["u_min"] == -1.0 and entry["table"]["u_max"] == 1.0
    assert entry["table"]["amplitudes"] == [[0.5] * 3] * 3


def _sweep(sigma: float, dof: int) -> dict[str, np.ndarray]:
    return {"A_f": np.array([1e-6, 1e-6]), "A_b": np.array([1e-9, 2e-9]),
            "sigma": np.array([sigma, sigma]), "dof": np.array([dof, dof])}


def test_verified_bounds_need_a_resonance_unless_contamination_is_ruled_out() -> None:
    bounds, why = verified_bounds(_sweep(1e-10, 10), CalibrateParams())
    assert bounds is None and "labctl resonance" in why
    bounds, why = verified_bounds(_sweep(1e-10, 10), CalibrateParams(contamination_tolerance=0))
    assert why == "" and bounds is not None and len(bounds) == 2
    # every bound brackets its capture's own estimate, which grows with A_b
    assert all(b.lower <= b.estimate <= b.upper for b in bounds)
    assert bounds[0].estimate == pytest.approx(1e-3) and bounds[1].estimate == pytest.approx(2e-3)


def test_verified_bounds_fall_back_to_the_fit_residual_for_single_window_captures() -> None:
    p = CalibrateParams(contamination_tolerance=0)
    bounds, why = verified_bounds(_sweep(math.nan, 0), p)
    assert bounds is None and "no noise estimate" in why
    with_fit, _ = verified_bounds(_sweep(math.nan, 0), p, (1e-10, 10))
    own, _ = verified_bounds(_sweep(1e-10, 10), p)
    assert with_fit == own
    noisier, _ = verified_bounds(_sweep(math.nan, 0), p, (1e-9, 10))
    assert noisier is not None and own is not None
    assert noisier[0].upper > own[0].upper


def test_levelled_amplitudes_hold_the_rms_amplitude_within_the_limit() -> None:
    infl = Influence(bf=np.array([1.0, 0.8, 1.2], complex), bb=np.array([0.3, 0.5j, -0.2]),
                     sigma=math.nan, captures=3)
    cline = ControlLine(Line(0.5, 1.0, 0.5, 1.0), (0.4, 0.5, 0.3), (0.3, 0.4, 0.5))
    v = np.linspace(-1.0, 1.0, 21)
    plain, change = _levelled_amplitudes(infl, cline, v, 1.0, level=False)
    np.testing.assert_allclose(plain, cline.drive(v)[0])

    def rms(amps: np.ndarray) -> np.ndarray:
        phases = cline.drive(v)[1]
        return np.array([math.hypot(*map(abs, infl.waves(a, p)))
                         for a, p in zip(amps, phases, strict=True)])

    r = rms(plain)
    assert change == pytest.approx(100 * (r.max() - r.min()) / r.max())
    levelled, change = _levelled_amplitudes(infl, cline, v, 10.0, level=True)
    np.testing.assert_allclose(rms(levelled), 0.5 * (r[0] + r[-1]), rtol=1e-12)
    assert change == pytest.approx(0.0, abs=1e-9)
    capped, change = _levelled_amplitudes(infl, cline, v, 0.45, level=True)
    assert capped.max() <= 0.45 + 1e-12 and change > 0
    # each point is scaled by what its own channels allow: it reaches the level, or one of
    # its channels is at the limit
    at_level = np.isclose(rms(capped), 0.5 * (r[0] + r[-1]), rtol=1e-12)
    at_limit = np.isclose(capped.max(axis=1), 0.45, rtol=1e-12)
    assert np.all(at_level | at_limit) and np.any(at_level) and np.any(at_limit)


def test_summary_and_stored_entry_carry_each_figure_under_its_name() -> None:
    from procedures.calibrate import stored_entry, summary

    # every figure distinct, so a field read from the wrong place shows
    u = np.array([-1.0, 0.0, 1.0])
    b = [TwrBound(0.0, 0.06, 0.0, 0.01, 0.05, 0.0),
         TwrBound(1.0, 1.0, 0.9, 0.05, 0.0, 0.0),
         TwrBound(0.0, 0.04, 0.0, 0.03, 0.01, 0.0)]
    res = _result(u, np.array([0.012, 0.98, 0.018]), b)
    res.line = Line(0.31, 1.02, 0.33, 0.97)
    res.symmetric = (0.32, 1.01, 0.004)
    res.line_sigma = {"s2": 1e-3}
    res.points = {"plus": {"phi2": 2.1}}
    res.before = {"twr": np.array([0.2, 0.9, 0.3])}
    res.after["rms"] = np.array([1.5e-6, 2.0e-6, 1.25e-6])
    res.rms_change_pct = 3.5
    res.twr_floor = 0.002
    res.measurements, res.verification_captures = 40, 11
    res.influence = Influence(bf=np.array([1, 2, 3j]), bb=np.array([4, 5j, 6]), sigma=7e-9,
                              captures=12)
    params = CalibrateParams(freq_hz=28123.0, settle_s=0.07, confidence=0.95,
                             gain_tolerance=0.02, contamination_tolerance=0.03,
                             target_twr_bound=0.08)
    s = summary(res, params)
    assert s["line"] == {"s2": 0.31, "c2": 1.02, "s3": 0.33, "c3": 0.97}
    assert s["line_sigma"] == {"s2": 1e-3} and s["points"] == {"plus": {"phi2": 2.1}}
    assert s["symmetric"] == {"s": 0.32, "c": 1.01, "rms_rad": 0.004}
    assert s["twr_at"] == {"-1": 0.012, "1": 0.018}
    assert s["max_twr_error"] == pytest.approx(0.02)  # 1 - 0.98 at u = 0
    assert s["twr_before_at"] == {"-1": 0.2, "1": 0.3}
    assert (s["rms_change_pct"], s["twr_noise_floor"]) == (3.5, 0.002)
    assert s["twr_bound_at"] == {"-1": 0.06, "1": 0.04}
    assert s["twr_bound_along"] == [0.06, 1.0, 0.04] and s["twr_bound_u"] == [-1.0, 0.0, 1.0]
    assert s["twr_error_bound"] == pytest.approx(0.1)
    assert s["bound_terms"] == {
        "-1": {"noise": 0.01, "sensor_gains": 0.05, "contamination": 0.0,
               "dominant": "sensor gains"},
        "1": {"noise": 0.03, "sensor_gains": 0.01, "contamination": 0.0, "dominant": "noise"}}
    assert s["bound"] == {"confidence": 0.95, "gain_tolerance": 0.02,
                          "contamination_tolerance": 0.03, "target_twr_bound": 0.08,
                          "why_none": None}
    assert (s["measurements"], s["verification_captures"]) == (40, 11)
    assert list(s["influence"]["forward"]) == [1, 2, 3j]
    assert list(s["influence"]["backward"]) == [4, 5j, 6]
    assert s["influence"]["noise_m"] == 7e-9
    res.no_bound = "no resonance entry"
    assert summary(res, params)["bound"]["why_none"] == "no resonance entry"

    e = stored_entry(res, params)
    assert {k: e[k] for k in res.calibration_entry()} == res.calibration_entry()
    assert (e["freq_hz"], e["settle_s"]) == (28123.0, 0.07)
    assert e["twr_at"] == {"-1": 0.012, "1": 0.018}
    assert e["rms_at_m"] == {"-1": 1.5e-6, "1": 1.25e-6}
    assert e["twr_bound_at"] == {"-1": 0.06, "1": 0.04}
    assert set(e) == set(res.calibration_entry()) | {"freq_hz", "settle_s", "twr_at",
                                                      "rms_at_m", "twr_bound_at", "level",
                                                      "doublet", "waves", "tracking"}
    assert e["tracking"] is None     # no doublet with mode shapes: no tracking reference
    # issue 17: the drive level (no film model here: no gap) and the verified waves
    assert e["level"]["gap_request_m"] is None and e["level"]["gap_at_m"] is None
    assert e["waves"] is None and e["doublet"] is None


DOUBLET = ((27990.0, 5000.0), (28010.0, 5000.0))


def test_verified_bounds_with_a_known_doublet_and_the_reasons_when_there_is_none() -> None:
    # the k-1 term from the doublet: a bound exists, and a wider one than without k-1 terms
    with_k1, why = verified_bounds(_sweep(1e-10, 10), CalibrateParams(doublet=DOUBLET))
    without, _ = verified_bounds(_sweep(1e-10, 10), CalibrateParams(contamination_tolerance=0))
    assert why == "" and with_k1 is not None and without is not None
    assert with_k1[0].upper > without[0].upper and with_k1[0].contamination > 0
    # a stated contamination as large as the doublet's own response can cancel it
    none, why = verified_bounds(_sweep(1e-10, 10),
                                CalibrateParams(doublet=DOUBLET, contamination_tolerance=1.0))
    assert none is None and why == "the stated k-1 contamination can cancel the doublet's response"
    _, why = verified_bounds(_sweep(1e-10, 10), CalibrateParams())
    assert why == ("no resonance is known, and the k-1 term needs the doublet's frequencies "
                   "and Q (run `labctl resonance`)")


def test_verified_bounds_take_the_fallback_for_each_capture_without_its_own_noise() -> None:
    p = CalibrateParams(contamination_tolerance=0)
    own, _ = verified_bounds(_sweep(1e-10, 10), p)
    fb, _ = verified_bounds(_sweep(1e-9, 4), p)
    assert own is not None and fb is not None
    # capture 1 has its own scatter; capture 2's is NaN (its dof notwithstanding)
    mixed = {**_sweep(1e-10, 10), "sigma": np.array([1e-10, math.nan])}
    got, _ = verified_bounds(mixed, p, (1e-9, 4))
    assert got == [own[0], fb[1]]
    # a scatter without degrees of freedom is no estimate either; one degree is
    got, _ = verified_bounds(_sweep(1e-10, 0), p, (1e-9, 4))
    assert got == fb
    assert verified_bounds(_sweep(1e-10, 1), p)[0] is not None


@pytest.mark.parametrize(("fallback", "usable"), [
    ((math.nan, 5), False), ((1e-9, 0), False), ((1e-9, 1), True), ((math.inf, 5), False),
])
def test_a_fallback_needs_a_finite_noise_and_a_degree_of_freedom(
        fallback: tuple[float, int], usable: bool) -> None:
    bounds, why = verified_bounds(_sweep(math.nan, 0), CalibrateParams(contamination_tolerance=0),
                                  fallback)
    assert (bounds is not None) == usable
    assert why == ("" if usable else
                   "no noise estimate (single-window captures and no fit residual)")


def test_the_table_keys_are_what_the_fpga_path_reads() -> None:
    u = np.linspace(-1.0, 1.0, 3)
    table = _result(u, ideal_twr(u)).calibration_entry()["table"]
    assert set(table) == {"u_min", "u_max", "amplitudes", "phases_rad"}


def test_a_dead_channel_is_reported_with_its_share_of_the_median() -> None:
    # strengths 2, 2, 0.2 (times |1 + 0.5j|): actuator 3 drives 10 % of the median
    with pytest.raises(HardwareError, match=r"actuator 3 \(10\.0% of the median influence\)"):
        _check_channels(_influence((2.0, 2.0, 0.2)), 0.2)
    with pytest.raises(HardwareError, match=r"actuator 2 \(5\.0% of the median influence\)"):
        _check_channels(_influence((4.0, 0.2, 4.0)), 0.2)
