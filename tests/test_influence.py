"""The influence model behind the calibration, on synthetic linear benches with known truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from labctl.wavemap import EQ27, find_minima, path_profile
from procedures.influence import (
    drive_vector,
    fit_influence,
    ideal_swr,
    line_swr,
    line_through,
    newton_step,
    remap,
    symmetric_fit,
    travelling_points,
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


def test_travelling_points_match_the_model_minima() -> None:
    bf, bb = truth((1, 0.8, 0.6), (0, 0, 0), scale=1.0)
    infl = fit_influence(IDENT, IDENT @ bf, IDENT @ bb)
    pts = travelling_points(infl)
    ref = find_minima(K, gains=(1, 0.8, 0.6))
    strong = [p for p in pts if p.strong]
    assert len(strong) == 2
    for p in strong:
        m = next(m for m in ref if m.strong and m.direction == p.direction)
        assert p.phi2 == pytest.approx(m.phi2, abs=1e-9)
        assert p.phi3 == pytest.approx(m.phi3, abs=1e-9)


def test_newton_converges_on_a_model_error() -> None:
    # The identified model is off (10% gain error on actuator 3); Newton on the measured
    # residual still converges to the true point (linearly, at a rate of about 0.1 a step).
    bf, bb = truth((1, 0.8, 0.6), (0.0, 0.4, -0.3))
    wrong = fit_influence(IDENT, IDENT @ bf, IDENT @ (bb * np.array([1, 1, 1.1])))
    p = next(q for q in travelling_points(wrong) if q.strong and q.direction == 1)
    phases = (p.phi2, p.phi3)
    for _ in range(12):
        d = drive_vector((1, 1, 1), (0, *phases))
        phases = newton_step(wrong, phases, complex(bb @ d), +1, 1.0)
    d = drive_vector((1, 1, 1), (0, *phases))
    assert abs(bb @ d) / abs(bf @ d) < 1e-9


def test_line_avoids_the_weak_corner_and_symmetric_fit() -> None:
    bf, bb = truth((1, 0.8, 0.6), (0, 0, 0), scale=1.0)
    infl = fit_influence(IDENT, IDENT @ bf, IDENT @ bb)
    pts = {p.direction: p for p in travelling_points(infl) if p.strong}
    line = line_through((pts[1].phi2, pts[1].phi3), (pts[-1].phi2, pts[-1].phi3), infl)
    # through the strong standing region near (pi, pi), as Eq. 27
    p2, p3 = line.phases(0.0)
    assert abs(math.remainder(p2 - math.pi, 2 * math.pi)) < 0.2
    assert abs(math.remainder(p3 - math.pi, 2 * math.pi)) < 0.2
    for u, pt in ((1.0, pts[1]), (-1.0, pts[-1])):
        q2, q3 = line.phases(u)
        assert abs(math.remainder(q2 - pt.phi2, 2 * math.pi)) < 1e-9
        assert abs(math.remainder(q3 - pt.phi3, 2 * math.pi)) < 1e-9
    s, c = symmetric_fit(line)
    assert 0.35 < s < 0.5 and c == pytest.approx(1.0, abs=0.05)
    # equal gains: the line through the exact points is Eq. 27 itself
    bf1, bb1 = truth((1, 1, 1), (0, 0, 0), scale=1.0)
    infl1 = fit_influence(IDENT, IDENT @ bf1, IDENT @ bb1)
    p1 = {p.direction: p for p in travelling_points(infl1) if p.strong}
    l1 = line_through((p1[1].phi2, p1[1].phi3), (p1[-1].phi2, p1[-1].phi3), infl1)
    assert (l1.s2, l1.c2, l1.s3, l1.c3) == pytest.approx((EQ27.s2, EQ27.c2, EQ27.s3, EQ27.c3))


def test_remap_makes_swr_follow_the_ideal_curve() -> None:
    bf, bb = truth((1, 0.8, 0.6), (0.0, 0.5, -0.4), scale=1.0)
    infl = fit_influence(IDENT, IDENT @ bf, IDENT @ bb)
    pts = {p.direction: p for p in travelling_points(infl) if p.strong}
    line = line_through((pts[1].phi2, pts[1].phi3), (pts[-1].phi2, pts[-1].phi3), infl)
    v = np.linspace(-1, 1, 401)
    u = np.linspace(-1, 1, 81)
    vu = remap(line_swr(infl, line, v), v, u)
    got = line_swr(infl, line, vu)
    assert np.max(np.abs(got - ideal_swr(u))) < 1e-3
    # and the ideal curve is the one of the ideal bench along Eq. 27 (+1 forward for k = 11)
    ref = path_profile(K, line=EQ27, u=u)
    assert np.max(np.abs(ideal_swr(u) - ref.swr_inv)) < 1e-9
