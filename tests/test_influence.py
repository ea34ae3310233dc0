"""The influence model behind the calibration, on synthetic linear benches with known truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from labctl.core.wavemap import EQ27, find_minima, path_profile
from procedures.influence import (
    best_point,
    correct_point,
    drive_vector,
    fit_influence,
    ideal_swr,
    line_swr,
    line_through,
    remap,
    symmetric_fit,
)

K = 11
THETA = 2 * np.pi * np.arange(3) / 3


def truth(gains, lags, scale=2e-6, twist=0.0):
    """Coefficients of the plain modal model, optionally with a split-like twist."""
    base = math.sqrt(2 / 3) * np.asarray(gains) * np.exp(-1j * np.asarray(lags)) * scale
    bf = base * np.exp(1j * K * THETA) * np.exp(1j * twist)
    bb = base * np.exp(-1j * K * THETA) * (1 - 0.5 * twist)
    return bf, bb


def captures(bf, bb, drives, sigma, rng):
    af = drives @ bf + sigma * (rng.normal(size=len(drives)) + 1j * rng.normal(size=len(drives)))
    ab = drives @ bb + sigma * (rng.normal(size=len(drives)) + 1j * rng.normal(size=len(drives)))
    return af, ab


IDENT = np.array([drive_vector(a, p) for a, p in [
    ((1, 0, 0), (0, 0, 0)), ((0, 1, 0), (0, 0, 0)), ((0, 0, 1), (0, 0, 0)),
    ((1, 1, 1), (0, 2 * np.pi / 3, 4 * np.pi / 3))]])


def test_fit_recovers_coefficients_and_noise_level() -> None:
    rng = np.random.default_rng(1)
    bf, bb = truth((1, 0.8, 0.6), (0.0, 0.3, -0.2), twist=0.05)
    drives = np.vstack([IDENT] * 10)
    sigma = 1e-9
    infl = fit_influence(drives, *captures(bf, bb, drives, sigma, rng))
    assert np.max(np.abs(infl.bf - bf)) < 5 * sigma
    assert np.max(np.abs(infl.bb - bb)) < 5 * sigma
    # complex sigma = sqrt(2) * per-component sigma
    assert infl.sigma == pytest.approx(math.sqrt(2) * sigma, rel=0.3)


def test_exact_fit_has_no_noise_estimate() -> None:
    bf, bb = truth((1, 1, 1), (0, 0, 0))
    infl = fit_influence(IDENT[:3], IDENT[:3] @ bf, IDENT[:3] @ bb)
    assert math.isnan(infl.sigma)
    with pytest.raises(ValueError, match="dependent"):
        fit_influence(np.vstack([IDENT[0]] * 3), np.zeros(3), np.zeros(3))


def test_best_point_is_the_phase_only_triangle_when_it_exists() -> None:
    bf, bb = truth((1, 0.8, 0.6), (0, 0, 0), scale=1.0)
    infl = fit_influence(IDENT, IDENT @ bf, IDENT @ bb)
    ref = find_minima(K, gains=(1, 0.8, 0.6))
    for d in (1, -1):
        p = best_point(infl, d, 1.0)
        m = next(m for m in ref if m.strong and m.direction == d)
        assert p.amplitudes == pytest.approx((1, 1, 1), abs=2e-3)
        assert abs(math.remainder(p.phases[1] - m.phi2, 2 * math.pi)) < 0.01
        assert abs(math.remainder(p.phases[2] - m.phi3, 2 * math.pi)) < 0.01
        unwanted = (bb if d > 0 else bf) @ p.drive
        assert abs(unwanted) < 1e-12
        assert p.wanted == pytest.approx(abs((bf if d > 0 else bb) @ p.drive), rel=1e-9)


def test_best_point_exists_where_the_triangle_does_not() -> None:
    # gains 1, 0.3, 0.3 violate the triangle inequality: no phase-only TWR = 0 point
    bf, bb = truth((1, 0.3, 0.3), (0, 0, 0), scale=1.0)
    infl = fit_influence(IDENT, IDENT @ bf, IDENT @ bb)
    for d in (1, -1):
        p = best_point(infl, d, 1.0)
        assert max(p.amplitudes) <= 1.0 + 1e-9 and p.amplitudes[0] < 0.9
        unwanted = (bb if d > 0 else bf) @ p.drive
        assert abs(unwanted) < 1e-12 * p.wanted


def test_correction_converges_on_a_model_error() -> None:
    # The identified model is off (10% error on actuator 3); corrections from the measured
    # residual still converge to the true point (linearly, at a rate of about 0.1 a step).
    bf, bb = truth((1, 0.8, 0.6), (0.0, 0.4, -0.3))
    wrong = fit_influence(IDENT, IDENT @ bf, IDENT @ (bb * np.array([1, 1, 1.1])))
    p = best_point(wrong, +1, 0.6)
    first = abs(bb @ p.drive) / abs(bf @ p.drive)
    for _ in range(8):
        p = correct_point(wrong, p, complex(bb @ p.drive), 0.6)
    assert first > 1e-3
    assert abs(bb @ p.drive) / abs(bf @ p.drive) < 1e-8
    assert max(p.amplitudes) <= 0.6 + 1e-9


def _line(gains, lags=(0, 0, 0)):
    bf, bb = truth(gains, lags, scale=1.0)
    infl = fit_influence(IDENT, IDENT @ bf, IDENT @ bb)
    line = line_through(best_point(infl, 1, 1.0), best_point(infl, -1, 1.0), infl)
    return infl, line


def test_line_avoids_the_weak_corner_and_symmetric_fit() -> None:
    infl, cl = _line((1, 0.8, 0.6))
    p2, p3 = cl.line.phases(0.0)  # through the strong standing region near (pi, pi)
    assert abs(math.remainder(p2 - math.pi, 2 * math.pi)) < 0.2
    assert abs(math.remainder(p3 - math.pi, 2 * math.pi)) < 0.2
    for v in (1.0, -1.0):
        af, ab = cl.waves(infl, np.array([v]))
        assert min(abs(af[0]), abs(ab[0])) < 1e-9 * max(abs(af[0]), abs(ab[0]))
    s, c, rms = symmetric_fit(cl.line)
    assert 0.35 < s < 0.5 and c == pytest.approx(1.0, abs=0.05) and 0 < rms < 0.2
    # Eq. 27 is its own symmetric fit, whatever torus representative a line uses
    assert symmetric_fit(EQ27)[:2] == pytest.approx((1 / 3, 1.0))
    shifted = type(EQ27)(s2=EQ27.s2, c2=EQ27.c2, s3=EQ27.s3 - 1.0, c3=EQ27.c3 + 1.0)
    assert symmetric_fit(shifted)[0] == pytest.approx(1 / 3)
    assert symmetric_fit(shifted)[2] == pytest.approx(0, abs=1e-12)
    # equal gains: the line through the exact points is Eq. 27 itself
    _, l1 = _line((1, 1, 1))
    assert (l1.line.s2, l1.line.c2, l1.line.s3, l1.line.c3) == pytest.approx(
        (EQ27.s2, EQ27.c2, EQ27.s3, EQ27.c3), abs=1e-3)


def test_remap_makes_swr_follow_the_ideal_curve() -> None:
    infl, cl = _line((1, 0.8, 0.6), (0.0, 0.5, -0.4))
    v = np.linspace(-1, 1, 401)
    u = np.linspace(-1, 1, 81)
    vu = remap(line_swr(infl, cl, v), v, u)
    got = line_swr(infl, cl, vu)
    assert np.max(np.abs(got - ideal_swr(u))) < 1e-3
    # and the ideal curve is the one of the ideal bench along Eq. 27 (+1 forward for k = 11)
    ref = path_profile(K, line=EQ27, u=u)
    assert np.max(np.abs(ideal_swr(u) - ref.swr_inv)) < 1e-9


def test_waves_are_the_sum_of_the_drive_phasors_times_the_coefficients() -> None:
    from procedures.influence import Influence

    infl = Influence(bf=np.array([1.0, 1j, 2.0]), bb=np.array([1.0, 1.0, 1.0]),
                     sigma=math.nan, captures=3)
    # d = a e^{-i phi} = (0.5, -1j, -0.25): by hand A_f = 0.5 + 1 - 0.5, A_b = 0.25 - 1j
    af, ab = infl.waves(np.array([0.5, 1.0, 0.25]), np.array([0.0, math.pi / 2, math.pi]))
    assert isinstance(af, complex) and isinstance(ab, complex)
    assert af == pytest.approx(1.0 + 0j, abs=1e-12)
    assert ab == pytest.approx(0.25 - 1j, abs=1e-12)


@pytest.mark.parametrize(("captures", "expected"), [
    (27, 2.0 / 3.0),  # 9 captures per actuator: sigma / 3
    (12, 1.0),        # 4 per actuator: sigma / 2
    (3, 2.0),         # one each: no averaging
    (2, 2.0),         # fewer than one each: never more optimistic than one capture
])
def test_coefficient_sigma_averages_over_the_captures_per_actuator(
        captures: int, expected: float) -> None:
    from procedures.influence import Influence

    infl = Influence(bf=np.ones(3, complex), bb=np.ones(3, complex), sigma=2.0,
                     captures=captures)
    assert infl.coefficient_sigma() == pytest.approx(expected)


def test_coefficient_sigma_matches_the_scatter_of_repeated_fits() -> None:
    # unit-norm identification drives, m = 12: the fitted coefficients' scatter over noise
    # realisations is what coefficient_sigma() predicts from one fit's residual
    rng = np.random.default_rng(7)
    bf, bb = truth((1, 0.8, 0.6), (0.0, 0.3, -0.2))
    drives = np.vstack([np.eye(3, dtype=complex)] * 4)
    sigma = 1e-9
    errs, predicted = [], []
    for _ in range(300):
        infl = fit_influence(drives, *captures(bf, bb, drives, sigma, rng))
        errs.append(infl.bf - bf)
        predicted.append(infl.coefficient_sigma())
    # complex standard deviation of a coefficient; per-component sigma is 1e-9
    scatter = math.sqrt(float(np.mean(np.abs(np.asarray(errs)) ** 2)))
    assert scatter == pytest.approx(math.sqrt(2) * sigma / 2, rel=0.1)
    assert float(np.mean(predicted)) == pytest.approx(scatter, rel=0.15)


@pytest.mark.parametrize("direction", [1, -1])
def test_point_sigma_maps_the_residual_noise_through_the_unwanted_coefficients(
        direction: int) -> None:
    from procedures.influence import DrivePoint, Influence, point_sigma

    # the unwanted coefficients of channels 2, 3 have |u_23| = |(3, 4j)| = 5; the wanted
    # ones are huge, so taking the wrong set shows
    u = np.array([7.0, 3.0, 4j])
    w = np.array([100.0, 100.0, 100.0])
    infl = Influence(bf=w if direction > 0 else u, bb=u if direction > 0 else w,
                     sigma=math.nan, captures=3)
    point = DrivePoint((0.5, 0.25, 0.5), (0.0, 1.0, 2.0), direction, 1.0)
    got = point_sigma(infl, point, sigma_a=10.0)
    sz = 10.0 / 5.0  # complex drive error; each of its two components carries sz / sqrt 2
    assert set(got) == {"phi2", "phi3", "a2", "a3"}
    assert got["a2"] == pytest.approx(sz / math.sqrt(2))
    assert got["a3"] == pytest.approx(sz / math.sqrt(2))
    # a phase error is the tangential component over the amplitude
    assert got["phi2"] == pytest.approx(sz / math.sqrt(2) / 0.25)
    assert got["phi3"] == pytest.approx(sz / math.sqrt(2) / 0.5)


def test_point_sigma_of_an_idle_channel_is_huge_but_finite() -> None:
    from procedures.influence import DrivePoint, Influence, point_sigma

    infl = Influence(bf=np.ones(3, complex), bb=np.array([1.0, 3.0, 4.0], complex),
                     sigma=math.nan, captures=3)
    got = point_sigma(infl, DrivePoint((0.5, 0.0, 0.0), (0.0, 0.0, 0.0), 1, 1.0), 10.0)
    for key in ("phi2", "phi3"):
        assert math.isfinite(got[key]) and got[key] > 1e9


def test_fit_sigma_is_the_residual_per_complex_amplitude_and_degree_of_freedom() -> None:
    # actuator 1 measured twice, 0 then 2: its coefficient is the mean 1, residuals -1 and
    # +1, so RSS = 2 over m - 3 = 1 redundant capture of two complex amplitudes: sigma = 1
    drives = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 0, 0]], complex)
    infl = fit_influence(drives, np.array([0, 0, 0, 2.0]), np.zeros(4))
    assert infl.bf == pytest.approx([1.0, 0.0, 0.0], abs=1e-12)
    assert infl.sigma == pytest.approx(1.0)
    assert infl.captures == 4


@pytest.mark.parametrize("shape", [(5, 4), (5, 2), (3, 3, 3), (3,), (2, 3)])
def test_fit_refuses_drives_that_are_not_m_by_3(shape: tuple[int, ...]) -> None:
    from labctl.core.errors import InputError

    rng = np.random.default_rng(3)
    drives = rng.normal(size=shape) + 1j * rng.normal(size=shape)
    with pytest.raises(InputError, match="at least 3 captures"):
        fit_influence(drives, np.ones(shape[0]), np.ones(shape[0]))


def test_offsets_are_normalised_into_0_2_without_changing_the_phases() -> None:
    from labctl.core.wavemap import Line
    from procedures.influence import _normalised

    line = Line(s2=0.3, c2=-0.5, s3=0.2, c3=2.5)
    got = _normalised(line)
    assert (got.s2, got.c2, got.s3, got.c3) == pytest.approx((0.3, 1.5, 0.2, 0.5))
    u = np.linspace(-1, 1, 5)
    for a, b in zip(line.phases(u), got.phases(u), strict=True):
        assert np.allclose(np.remainder(a - b + math.pi, 2 * math.pi), math.pi)


def test_control_line_interpolates_the_amplitudes_between_its_ends() -> None:
    from labctl.core.wavemap import Line
    from procedures.influence import ControlLine

    line = Line(s2=0.25, c2=1.0, s3=0.5, c3=0.5)
    cl = ControlLine(line, amp_plus=(1.0, 0.8, 0.6), amp_minus=(0.2, 0.4, 0.0))
    amps, phases = cl.drive(np.array([-1.0, 0.0, 1.0]))
    assert amps == pytest.approx(np.array([[0.2, 0.4, 0.0], [0.6, 0.6, 0.3],
                                           [1.0, 0.8, 0.6]]))
    # phases in rad: (s2 u + c2) pi and (-s3 u + c3) pi, actuator 1 the reference
    assert phases == pytest.approx(np.pi * np.array([[0, 0.75, 1.0], [0, 1.0, 0.5],
                                                     [0, 1.25, 0.0]]))
    amps1, _ = cl.drive(0.5)  # a scalar is one point
    assert amps1 == pytest.approx(np.array([[0.8, 0.7, 0.45]]))


def test_drive_point_references_the_phases_to_actuator_1() -> None:
    from procedures.influence import DrivePoint

    # actuator 1 at phasor angle 0.7 (phase -0.7), actuator 2 at angle -0.2 (phase 0.2):
    # relative to actuator 1, actuator 2's phase is 0.9; actuator 3 is idle
    d = np.array([0.5 * np.exp(0.7j), 0.25 * np.exp(-0.2j), 0.0])
    p = DrivePoint.from_drive(d, -1, 2.5)
    assert p.amplitudes == pytest.approx((0.5, 0.25, 0.0))
    assert p.phases == pytest.approx((0.0, 0.9, 0.0))
    assert (p.direction, p.wanted) == (-1, 2.5)
    # an idle channel's phase is 0, whatever the signs of its zero (-0 - 0j comes out of the
    # referencing as -0 + 0j, whose angle is pi)
    for zero in (complex(-0.0, 0.0), complex(-0.0, -0.0)):
        q = DrivePoint.from_drive(np.array([1.0, 0.5j, zero]), 1, 1.0)
        assert q.phases == pytest.approx((0.0, 1.5 * math.pi, 0.0))


THETA_STAR = 3 * 2 * math.pi / 1440  # an odd sample of the 1440-point boundary search


def test_best_at_finds_the_optimum_on_the_cap_circle() -> None:
    from procedures.influence import _best_at

    # |z3| = |0.05 + 0.2 z2| <= 0.25 everywhere in |z2| <= 1: only the cap binds, and with
    # w3 = 0 the wanted wave 0.5 + 0.8 e^{-i theta*} z2 peaks at z2 = e^{i theta*}, 1.3
    u = np.array([0.1, 0.2, 1.0], complex)
    w = np.array([1.0, 0.8 * np.exp(-1j * THETA_STAR), 0.0])
    got = _best_at(u, w, 0.5, 1.0, 1440)
    assert got is not None
    mag, z = got
    assert mag == pytest.approx(1.3, rel=1e-12)
    z2 = np.exp(1j * THETA_STAR)
    assert z == pytest.approx([0.5, z2, -(0.05 + 0.2 * z2)], abs=1e-12)


def test_best_at_finds_the_optimum_on_the_cancelling_circle() -> None:
    from procedures.influence import _best_at

    # |z3| = |0.1 + z2| / 0.3 <= 1 is the disk |z2 + 0.1| <= 0.3, inside |z2| <= 1: only it
    # binds. With beta = 1 the wanted wave alpha + z2 peaks at |alpha - 0.1| + 0.3, reached
    # at z2 = -0.1 + 0.3 e^{i arg(alpha - 0.1)}; alpha = 0.1 + 0.6 e^{i theta*}: 0.9
    u = np.array([0.2, 1.0, 0.3], complex)
    alpha = 0.1 + 0.6 * np.exp(1j * THETA_STAR)
    w = np.array([alpha / 0.5, 1.0, 0.0])
    got = _best_at(u, w, 0.5, 1.0, 1440)
    assert got is not None
    mag, z = got
    assert mag == pytest.approx(0.9, rel=1e-12)
    assert z[1] == pytest.approx(-0.1 + 0.3 * np.exp(1j * THETA_STAR), abs=1e-12)
    assert abs(z[2]) == pytest.approx(1.0, rel=1e-9)  # on the cap: the binding constraint


@pytest.mark.parametrize("bb", [(1.0, 0.0, 1.0), (1.0, 1.0, 0.0)])
def test_best_point_refuses_an_actuator_without_influence(bb: tuple[float, ...]) -> None:
    from labctl.core.errors import InputError
    from procedures.influence import Influence

    infl = Influence(bf=np.array([1.0, 1.0, 1.0], complex), bb=np.asarray(bb, complex),
                     sigma=math.nan, captures=3)
    with pytest.raises(InputError, match="no influence on the unwanted"):
        best_point(infl, 1, 1.0, samples=90)
    # unit coefficients are fine: bb = 1 + e^{2 pi i/3} + e^{4 pi i/3} sums to 0 (cancellable)
    unit = Influence(bf=np.array([1.0, 0.5, 0.2], complex),
                     bb=np.exp(2j * np.pi * np.arange(3) / 3), sigma=math.nan, captures=3)
    assert abs(unit.bb @ best_point(unit, 1, 1.0, samples=90).drive) < 1e-9


def _exact_model() -> tuple[np.ndarray, np.ndarray, object]:
    from procedures.influence import Influence

    bf, bb = truth((1, 0.8, 0.6), (0.0, 0.4, -0.3), scale=1.0)
    return bf, bb, Influence(bf=bf, bb=bb, sigma=math.nan, captures=3)


def test_correction_with_the_true_model_is_the_minimum_norm_step() -> None:
    from procedures.influence import DrivePoint

    bf, bb, infl = _exact_model()
    start = DrivePoint((0.5, 0.4, 0.3), (0.0, 2.0, 4.0), 1, 0.0)
    r = complex(bb @ start.drive)
    p = correct_point(infl, start, r, 1.0)  # type: ignore[arg-type]
    # by hand: dz = -r conj(u23) / |u23|^2 removes r exactly with the least change
    dz = -r * np.conj(bb[1:]) / np.sum(np.abs(bb[1:]) ** 2)
    assert abs(bb @ p.drive) < 1e-12 * abs(r)
    assert p.drive[1:] == pytest.approx(start.drive[1:] + dz, abs=1e-12)
    assert p.amplitudes[0] == pytest.approx(0.5)
    assert p.wanted == pytest.approx(abs(bf @ p.drive), rel=1e-12)


@pytest.mark.parametrize("capped", [1, 2])
def test_correction_holds_a_channel_at_the_cap_and_cancels_with_the_other(capped: int) -> None:
    from procedures.influence import DrivePoint

    _, bb, infl = _exact_model()
    amps = [0.3, 0.3, 0.3]
    amps[capped] = 0.49  # the minimum-norm step pushes this channel past the cap 0.5
    start = DrivePoint(tuple(amps), (0.0, 2.0, 4.0), 1, 0.0)  # type: ignore[arg-type]
    d = start.drive
    # the residual whose minimum-norm step -r conj(u_c) / |u23|^2 adds 0.05 to channel
    # `capped` along its phasor
    uc = bb[capped]
    r = complex(-0.05 * (d[capped] / abs(d[capped])) * np.sum(np.abs(bb[1:]) ** 2) / np.conj(uc))
    p = correct_point(infl, start, r, 0.5)  # type: ignore[arg-type]
    assert p.amplitudes[capped] == pytest.approx(0.5, rel=1e-12)
    assert max(p.amplitudes) <= 0.5 + 1e-12
    # the other channel removes the rest: r + u . (new - d) = 0
    assert abs(r + bb @ (p.drive - d)) < 1e-12 * abs(r)


def test_correction_without_an_admissible_step_keeps_the_point() -> None:
    from procedures.influence import DrivePoint

    _, bb, infl = _exact_model()
    start = DrivePoint((0.3, 0.3, 0.3), (0.0, 2.0, 4.0), 1, 0.123)
    # more than channels capped at 0.35 can cancel: the best step leaves one of them at 1.4
    # times the cap (not at twice it, so a looser admission test shows)
    r = complex(0.7 * np.sum(np.abs(bb[1:])))
    assert correct_point(infl, start, r, 0.35) is start  # type: ignore[arg-type]


@pytest.mark.parametrize("e", [0.5, -0.5])
def test_line_does_not_take_the_short_way_through_the_all_in_phase_corner(e: float) -> None:
    # ideal bench (metre-sized coefficients), ends at phases (e, -e) and (-e, e) mod 2 pi:
    # the shortest torus line between them runs through (0, 0), where all three actuators
    # are in phase and the k = 11 waves vanish; the chosen one must keep the ring moving
    from procedures.influence import DrivePoint, Influence

    bf, bb = truth((1, 1, 1), (0, 0, 0))
    infl = Influence(bf=bf, bb=bb, sigma=math.nan, captures=3)
    two_pi = 2 * math.pi
    plus = DrivePoint((1.0, 1.0, 1.0), (0.0, e % two_pi, -e % two_pi), 1, 0.0)
    minus = DrivePoint((1.0, 1.0, 1.0), (0.0, -e % two_pi, e % two_pi), -1, 0.0)
    cl = line_through(plus, minus, infl)
    for u, p in ((1.0, plus), (-1.0, minus)):
        got = np.array(cl.line.phases(u))
        assert np.allclose(np.remainder(got - p.phases[1:] + math.pi, two_pi), math.pi)
    af, ab = cl.waves(infl, np.linspace(-1, 1, 401))
    rms = np.sqrt(np.abs(af) ** 2 + np.abs(ab) ** 2)
    assert rms.min() > 0.5 * rms[0]


def test_remap_sends_the_ends_of_u_to_the_ends_of_the_line() -> None:
    # a line measured only on v in [-0.8, 0.8] whose SWR^-1 never reaches +-1 there: u = +-1
    # still map to the line's ends v = +-1, and inside, SWR^-1 = v is inverted exactly
    v = np.linspace(-0.8, 0.8, 101)
    u = np.array([-1.0, -0.2, 0.0, 0.2, 1.0])
    out = remap(v, v, u)
    assert out[0] == -1.0 and out[-1] == 1.0
    assert out[1:-1] == pytest.approx(ideal_swr(u[1:-1]), abs=1e-9)


def test_symmetric_fit_offset_is_in_0_2() -> None:
    from labctl.core.wavemap import Line

    # the paper's form with c = -0.5 (the same phases as c = 1.5)
    s, c, rms = symmetric_fit(Line.symmetric(1 / 3, -0.5))
    assert (s, c, rms) == pytest.approx((1 / 3, 1.5, 0.0), abs=1e-12)


@pytest.mark.parametrize("direction", [1, -1])
def test_best_point_reaches_the_constrained_optimum_off_the_triangle(direction: int) -> None:
    # gains 1, 0.3, 0.3: the strongest cancelling drive within full scale has the wanted wave
    # 0.6 sqrt 2 at a1 = 0.3 sqrt 3 (an independent constrained optimiser, SLSQP from 30
    # starts, agrees to 1e-14). Its optimum is a corner of the two disks, which the sampled
    # boundary approaches to ~7e-4; the a1 scan's coarse grid alone stops at ~1.7e-3.
    from procedures.influence import Influence

    bf, bb = truth((1, 0.3, 0.3), (0, 0, 0), scale=1.0)
    p = best_point(Influence(bf=bf, bb=bb, sigma=math.nan, captures=3), direction, 1.0)
    optimum = 0.6 * math.sqrt(2)
    assert optimum * (1 - 1e-3) < p.wanted <= optimum * (1 + 1e-12)
    assert p.amplitudes[0] == pytest.approx(0.3 * math.sqrt(3), abs=0.015)
