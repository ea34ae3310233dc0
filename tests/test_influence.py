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
