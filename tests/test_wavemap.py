"""Tests of TWR maps, minima and control paths (labctl.core.wavemap) against the paper
(and its errata, docs/paper.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from labctl.core import wavemap as M
from labctl.core import waves as W
from labctl.core.errors import InputError

PI = np.pi
TWO_PI = 2 * np.pi
DETUNED = (1.0, 0.8, 0.6)


def _independent(k, phi2, phi3, gains=(1, 1, 1), lags=(0, 0, 0)):
    """The same quantities through labctl.core.waves (T matrix path), point by point."""
    act = W.ActuatorModel(tuple(gains), tuple(lags))
    C, S = W.modal_response([0.0, phi2, phi3], k, actuators=act)
    return W.WaveState.from_modal(C, S)


def _torus_dist(a, b):
    return max(abs(math.remainder(x - y, TWO_PI)) for x, y in zip(a, b, strict=True))


# --- lines ----------------------------------------------------------------------------------


def test_line_eq27_and_parse():
    p2, p3 = M.EQ27.phases(np.array([-1.0, 0.0, 1.0]))
    np.testing.assert_allclose(p2, [2 * PI / 3, PI, 4 * PI / 3])
    np.testing.assert_allclose(p3, [4 * PI / 3, PI, 2 * PI / 3])
    assert M.Line.parse("1/3, 1, 1/3, 1") == M.EQ27
    assert M.Line.parse("0.25,1.1") == M.Line(0.25, 1.1, 0.25, 1.1)
    assert M.Line.parse(str(M.Line(0.3, 1.05, 0.31, 0.97))) == M.Line(0.3, 1.05, 0.31, 0.97)
    gen = M.Line(0.2, 1.0, 0.4, 0.9)
    a, b = gen.phases(0.5)
    assert a == pytest.approx((0.2 * 0.5 + 1.0) * PI) and b == pytest.approx((-0.2 + 0.9) * PI)


@pytest.mark.parametrize("text", ["", "1,2,3", "a,b,c,d", "1,2,3,4,5", "1/0,1,1,1",
                                  "nan,1,1,1", "1,,1,1"])
def test_line_parse_errors(text):
    with pytest.raises(InputError) as exc:
        M.Line.parse(text)
    assert exc.value.hint and "s2,c2,s3,c3" in exc.value.hint


# --- maps -----------------------------------------------------------------------------------


def test_map_grid_and_indexing_against_independent_model():
    gains, lags = DETUNED, (0.05, -0.3, 0.2)
    m = M.compute_map(11, gains, lags, resolution=24)
    assert m.phi2.shape == (24,) and m.twr.shape == (24, 24)
    np.testing.assert_allclose(m.phi2, TWO_PI * np.arange(24) / 24)
    assert m.phi2[-1] < TWO_PI
    for i2, i3 in [(0, 5), (5, 0), (7, 19), (23, 1)]:
        ws = _independent(11, m.phi2[i2], m.phi3[i3], gains, lags)
        assert m.twr[i2, i3] == pytest.approx(ws.twr, abs=1e-12)
        assert m.swr_inv[i2, i3] == pytest.approx(ws.swr_inv, abs=1e-12)
        assert m.amplitude[i2, i3] == pytest.approx(ws.semi_major, abs=1e-12)
        assert m.rms[i2, i3] == pytest.approx(ws.rms, abs=1e-12)
        assert m.direction[i2, i3] == ws.direction
    assert m.k == 11 and m.gains == DETUNED and m.phase_lags == lags


def test_equal_gain_map_symmetric_with_standing_diagonal():
    m = M.compute_map(11, resolution=181)      # its speed: benchmarks/wavemap_bench.py
    np.testing.assert_allclose(m.twr, m.twr.T, atol=1e-12, equal_nan=True)
    np.testing.assert_array_equal(m.direction, -m.direction.T)
    assert np.all(np.diag(m.direction) == 0) and np.all(np.diag(m.swr_inv)[1:] == 0)
    d = np.diag(m.twr)
    assert math.isnan(d[0])  # all in phase: nothing excited
    np.testing.assert_allclose(d[1:], 1.0, atol=1e-12)
    assert np.nanmin(m.twr) >= 0 and np.nanmax(m.twr) <= 1 + 1e-15
    assert np.all(np.abs(m.swr_inv[np.isfinite(m.swr_inv)]) <= 1 + 1e-15)
    tw = m.twr[np.isfinite(m.twr)]
    np.testing.assert_allclose(np.abs(m.swr_inv[np.isfinite(m.twr)]), (1 - tw) / (1 + tw),
                               atol=1e-12)
    # phi2 = 0 and phi3 = 0 are standing lines too (two actuators in phase).
    np.testing.assert_allclose(m.twr[1:, 0], 1.0, atol=1e-12)
    np.testing.assert_allclose(m.twr[0, 1:], 1.0, atol=1e-12)
    # Elsewhere a wave travels: forward for 0 < phi3 < phi2 (k = 11), backward in the mirror.
    i2, i3 = np.meshgrid(np.arange(181), np.arange(181), indexing="ij")
    assert np.all(m.direction[(i2 > i3) & (i3 > 0)] == 1)
    assert np.all(m.direction[(i2 < i3) & (i2 > 0)] == -1)


def test_map_resolution_and_k_refused():
    for r in (7, 4002, 10.5, True):
        with pytest.raises(InputError):
            M.compute_map(11, resolution=r)
    for k in (0, 3, 12):
        with pytest.raises(InputError):
            M.compute_map(k)
        with pytest.raises(InputError):
            M.find_minima(k)
        with pytest.raises(InputError):
            M.path_profile(k)
    with pytest.raises(InputError):
        M.compute_map(11, gains=(1, 1))
    with pytest.raises(InputError):
        M.compute_map(11, gains=(0, 0, 0))
    with pytest.raises(InputError):
        M.find_minima(11, gains=(1, 1, 0))


# --- minima ---------------------------------------------------------------------------------


def test_equal_gain_minima_are_the_paper_points():
    ms = M.find_minima(11)
    assert len(ms) == 2 and all(m.strong for m in ms)
    fwd, bwd = ms
    assert fwd.direction == +1 and bwd.direction == -1
    assert _torus_dist((fwd.phi2, fwd.phi3), (4 * PI / 3, 2 * PI / 3)) < 1e-9
    assert _torus_dist((bwd.phi2, bwd.phi3), (2 * PI / 3, 4 * PI / 3)) < 1e-9
    for m in ms:
        assert m.twr < 1e-12 and 0 <= m.phi2 < TWO_PI and 0 <= m.phi3 < TWO_PI
        assert m.amplitude == pytest.approx(1.5 * math.sqrt(2 / 3), rel=1e-12)
        ws = _independent(11, m.phi2, m.phi3)
        assert ws.twr < 1e-12 and ws.direction == m.direction
    # For k = 1 (k mod 3 = 1) the same points swap directions (Eq. 18).
    ms1 = M.find_minima(1)
    assert _torus_dist((ms1[0].phi2, ms1[0].phi3), (2 * PI / 3, 4 * PI / 3)) < 1e-9
    assert ms1[0].direction == +1


def test_detuned_minima_notes_values():
    ms = M.find_minima(11, DETUNED)
    assert len(ms) == 4
    strong = [m for m in ms if m.strong]
    weak = [m for m in ms if not m.strong]
    assert [m.direction for m in strong] == [+1, -1] and {m.direction for m in weak} == {1, -1}
    f, b = strong
    assert (f.phi2 / PI, f.phi3 / PI) == pytest.approx((1.462, 0.629), abs=1e-3)
    assert (b.phi2 / PI, b.phi3 / PI) == pytest.approx((0.538, 1.371), abs=1e-3)
    for m in strong:
        assert m.amplitude == pytest.approx(0.957, abs=2e-3)
    for m in weak:
        assert m.amplitude == pytest.approx(0.290, abs=2e-3)
    for m in ms:
        ws = _independent(11, m.phi2, m.phi3, DETUNED)
        assert ws.twr < 1e-12 and m.twr < 1e-9 and ws.direction == m.direction
        assert m.amplitude == pytest.approx(ws.semi_major, rel=1e-12)
    # Far better than the best grid cell of a fine map.
    grid = M.compute_map(11, DETUNED, resolution=361)
    assert np.nanmin(grid.twr) > 1e-4


def test_minima_phase_accuracy_a_posteriori():
    """Phase error <= |complex residual| / sigma_min(Jacobian): bound it below 1e-12 rad."""
    lags = (0.1, 0.0, -0.2)
    bf, bb, _ = M._coefficients(11, DETUNED, lags)
    for m in M.find_minima(11, DETUNED, lags):
        b = bf if m.direction == -1 else bb  # the sum that vanishes
        t2, t3 = b[1] * np.exp(-1j * m.phi2), b[2] * np.exp(-1j * m.phi3)
        r = abs(b[0] + t2 + t3)
        J = np.array([[(-1j * t2).real, (-1j * t3).real], [(-1j * t2).imag, (-1j * t3).imag]])
        smin = np.linalg.svd(J, compute_uv=False).min()
        assert r / smin < 1e-12


def test_closed_form_minima_agree_with_generic_optimiser():
    bf, bb, _ = M._coefficients(11, DETUNED, (0.1, 0.0, -0.2))
    opt = M._refine_local_minima(bf, bb, 96)
    exact = M.find_minima(11, DETUNED, (0.1, 0.0, -0.2))
    assert len(opt) == len(exact) == 4
    for m in exact:
        assert min(_torus_dist((m.phi2, m.phi3), p) for p in opt) < 1e-6


@settings(max_examples=40, deadline=None)
@given(st.floats(0.3, 1.0), st.floats(0.3, 1.0), st.lists(st.floats(-PI, PI), min_size=3,
                                                          max_size=3),
       st.sampled_from([1, 2, 4, 5, 10, 11, 13]))
def test_minima_exact_for_any_triangle_gains_and_lags(g2, g3, lags, k):
    gains = (1.0, g2, g3)
    assume(g2 + g3 > 1.0 + 1e-3)  # strict triangle inequality (g2, g3 <= 1 already)
    ms = M.find_minima(k, gains, tuple(lags))
    # Equal gains: one solution per direction is the all-in-phase null (excluded).
    near_equal = abs(g2 - 1) < 1e-6 and abs(g3 - 1) < 1e-6
    assert len(ms) == 4 or (near_equal and len(ms) == 2)
    assert sum(m.strong for m in ms) == 2
    assert {m.direction for m in ms if m.strong} == {1, -1}
    for m in ms:
        ws = _independent(k, m.phi2, m.phi3, gains, lags)
        # The vanishing wave is at rounding level in absolute terms (the weak minima of
        # near-equal gains carry almost no amplitude, so their TWR is rounding / tiny).
        assert min(abs(ws.A_f), abs(ws.A_b)) < 1e-14 and m.residual < 1e-14
        if m.amplitude > 1e-3:
            assert ws.twr < 1e-11
        assert 0 <= m.phi2 < TWO_PI and 0 <= m.phi3 < TWO_PI
    for d in (1, -1):
        grp = [m for m in ms if m.direction == d]
        assert max(grp, key=lambda m: m.amplitude).strong


def test_no_triangle_gains_give_true_local_minima():
    gains = (1.0, 0.3, 0.3)
    ms = M.find_minima(11, gains)
    assert len(ms) == 2 and {m.direction for m in ms} == {1, -1} and all(m.strong for m in ms)
    rng = np.random.default_rng(0)
    dense = M.compute_map(11, gains, resolution=721)
    for m in ms:
        assert m.twr > 0.2  # no travelling wave possible: g1 > g2 + g3
        ws = _independent(11, m.phi2, m.phi3, gains)
        assert m.twr == pytest.approx(ws.twr, abs=1e-12)
        # A local minimum: small perturbations never go lower.
        for _ in range(200):
            dp = rng.normal(scale=1e-3, size=2)
            assert _independent(11, m.phi2 + dp[0], m.phi3 + dp[1], gains).twr >= m.twr - 1e-12
    # And the global minimum over a fine grid is not below the refined minima.
    assert np.nanmin(dense.twr) >= min(m.twr for m in ms) - 1e-12
    # Balanced 2/3: the two minima mirror each other across the diagonal.
    a, b = ms
    assert _torus_dist((a.phi2, a.phi3), (b.phi3, b.phi2)) < 1e-8


# --- paths ----------------------------------------------------------------------------------


def test_eq27_profile_ideal_bench():
    p = M.path_profile(11)
    assert p.u.size == 201 and p.u[0] == -1 and p.u[-1] == 1
    i0 = 100
    assert p.twr[i0] == pytest.approx(1, abs=1e-12)
    assert p.twr[0] < 1e-12 and p.twr[-1] < 1e-12
    assert p.direction[-1] == +1 and p.direction[0] == -1
    assert np.all(p.direction[p.u > 0] == 1) and np.all(p.direction[p.u < 0] == -1)
    assert p.swr_inv[-1] == pytest.approx(1) and p.swr_inv[0] == pytest.approx(-1)
    np.testing.assert_allclose(p.peak[[0, i0, -1]], [1.2247449, 1.6329932, 1.2247449],
                               rtol=1e-7)
    assert p.peak_change_pct[-1] == pytest.approx(-25.0, abs=1e-9)
    assert p.rms_change_pct[-1] == pytest.approx(100 * (1.5 / math.sqrt(2) - 1), abs=1e-9)
    assert p.peak_change_pct[i0] == pytest.approx(0, abs=1e-12)
    np.testing.assert_allclose(p.peak, math.sqrt(2 / 3) * (1 + np.cos(PI * p.u / 3)),
                               atol=1e-12)
    np.testing.assert_allclose(p.twr, M.ideal_twr(p.u), atol=1e-12)
    # k = 10 (k mod 3 = 1): same TWR, opposite directions.
    p10 = M.path_profile(10)
    np.testing.assert_allclose(p10.twr, p.twr, atol=1e-12)
    assert p10.direction[-1] == -1


def test_ideal_twr_closed_form():
    u = np.linspace(-2.5, 2.5, 101)
    p = M.path_profile(11, u=u)
    np.testing.assert_allclose(M.ideal_twr(u), p.twr, atol=1e-12)
    assert M.ideal_twr(0.0) == pytest.approx(1) and M.ideal_twr(1.0) == pytest.approx(0)
    assert M.ideal_twr(0.5) == pytest.approx(math.cos(5 * PI / 12) / math.cos(PI / 4))


def test_detuned_eq27_misses_tw_point():
    p = M.path_profile(11, gains=DETUNED, points=401)
    assert p.twr[0] == pytest.approx(0.1443, abs=1e-4)
    assert p.twr[-1] == pytest.approx(0.1443, abs=1e-4)
    assert np.nanmin(p.twr) > 0.1  # never reaches 0 along Eq. 27
    # ... while a line through the two strong minima does.
    f, b = [m for m in M.find_minima(11, DETUNED) if m.strong]
    s2 = (f.phi2 - b.phi2) / (2 * PI)
    c2 = (f.phi2 + b.phi2) / (2 * PI)
    s3 = (b.phi3 - f.phi3) / (2 * PI)
    c3 = (f.phi3 + b.phi3) / (2 * PI)
    q = M.path_profile(11, line=M.Line(s2, c2, s3, c3), u=[-1.0, 1.0], gains=DETUNED)
    assert q.twr.max() < 1e-12 and list(q.direction) == [-1, 1]


def test_path_profile_inputs():
    p = M.path_profile(11, u=[0.25])
    assert p.peak_change_pct[0] == pytest.approx(
        100 * (p.peak[0] / (2 * math.sqrt(2 / 3)) - 1), abs=1e-12)
    with pytest.raises(InputError):
        M.path_profile(11, points=1)
    with pytest.raises(InputError):
        M.path_profile(11, u=[np.nan])
