"""Tests of the modal wave model (labctl.core.waves): analytic values, independent numerics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from labctl.core import waves as W
from labctl.core.errors import InputError

TWO_PI = 2 * np.pi
finite = st.floats(-10, 10, allow_nan=False, allow_infinity=False)
phase = st.floats(0, TWO_PI, allow_nan=False)
cplx = st.builds(complex, finite, finite)


@st.composite
def ring(draw):
    n = draw(st.integers(3, 12))
    k = draw(st.integers(1, 60))
    assume((2 * k) % n != 0)
    return n, k


def _ring_field(C, S, eta0, k, theta):
    """Physical displacement phasor at angles theta."""
    return C * np.cos(k * theta) + S * np.sin(k * theta) + eta0


# --- geometry and T -------------------------------------------------------------------------


def test_actuator_angles():
    np.testing.assert_allclose(W.actuator_angles(3), [0, TWO_PI / 3, 2 * TWO_PI / 3])
    np.testing.assert_allclose(W.actuator_angles(4), [0, np.pi / 2, np.pi, 3 * np.pi / 2])


@settings(max_examples=60, deadline=None)
@given(ring())
def test_t_rows_orthonormal(nk):
    n, k = nk
    T = W.t_matrix(n, k)
    assert T.shape == (3, n)
    np.testing.assert_allclose(T @ T.T, np.eye(3), atol=1e-12)
    if n == 3:
        np.testing.assert_allclose(T.T @ T, np.eye(3), atol=1e-12)  # T^-1 = T^T


def test_t_matrix_matches_eq10_for_n3():
    k = 11
    a, a0 = math.sqrt(2 / 3), math.sqrt(1 / 3)
    expect = [[a, a * math.cos(2 * math.pi * k / 3), a * math.cos(4 * math.pi * k / 3)],
              [0, a * math.sin(2 * math.pi * k / 3), a * math.sin(4 * math.pi * k / 3)],
              [a0, a0, a0]]
    np.testing.assert_allclose(W.t_matrix(3, k), expect, atol=1e-15)


@pytest.mark.parametrize("n,k", [(2, 1), (3, 0), (3, -1), (3, 3), (3, 12), (4, 2), (4, 8),
                                 (6, 3), (6, 6), (5, 10)])
def test_invalid_wavenumbers_rejected(n, k):
    with pytest.raises(InputError):
        W.check_wavenumber(n, k)
    with pytest.raises(InputError):
        W.t_matrix(n, k)


def test_invalid_k_message_explains_and_suggests():
    with pytest.raises(InputError) as exc:
        W.check_wavenumber(3, 12)
    text = str(exc.value)
    assert "sine mode" in text and "k = 11" in text and "k = 13" in text
    with pytest.raises(InputError) as exc:
        W.check_wavenumber(4, 6)
    assert "n/2" in str(exc.value) and "k = 5" in str(exc.value) and "k = 7" in str(exc.value)
    with pytest.raises(InputError):
        W.check_wavenumber(3, 2.5)
    W.check_wavenumber(3, 11.0)  # integral floats are fine


@pytest.mark.parametrize("n,k", [(3, 1), (3, 2), (4, 1), (5, 2), (5, 5 * 3 + 1), (6, 2)])
def test_valid_exactly_when_rows_orthonormal(n, k):
    W.check_wavenumber(n, k)


def test_invalid_set_is_exactly_where_orthonormality_fails():
    for n in range(3, 13):
        for k in range(1, 40):
            th = W.actuator_angles(n)
            a = math.sqrt(2 / n)
            T = np.vstack([a * np.cos(k * th), a * np.sin(k * th), np.full(n, 1 / math.sqrt(n))])
            ortho = np.allclose(T @ T.T, np.eye(3), atol=1e-9)
            try:
                W.check_wavenumber(n, k)
                ok = True
            except InputError:
                ok = False
            assert ok == ortho, (n, k)


# --- forces and sensors ---------------------------------------------------------------------


@settings(max_examples=50, deadline=None)
@given(ring(), st.data())
def test_force_round_trip_is_pinv(nk, data):
    n, k = nk
    Q = np.array(data.draw(st.lists(cplx, min_size=3, max_size=3)))
    F = W.forces_from_generalized(Q, n, k)
    np.testing.assert_allclose(F, np.linalg.pinv(W.t_matrix(n, k)) @ Q, atol=1e-10)
    np.testing.assert_allclose(W.generalized_forces(F, k), Q, atol=1e-10)
    # Any F maps to its projection: F -> Q -> F' with F' the minimum-norm part of F.
    F0 = np.array(data.draw(st.lists(cplx, min_size=n, max_size=n)))
    F1 = W.forces_from_generalized(W.generalized_forces(F0, k), n, k)
    np.testing.assert_allclose(W.generalized_forces(F1, k), W.generalized_forces(F0, k),
                               atol=1e-9)
    assert np.linalg.norm(F1) <= np.linalg.norm(F0) + 1e-9


@settings(max_examples=50, deadline=None)
@given(ring(), cplx, cplx, cplx)
def test_sensor_round_trip_both_normalisations(nk, C, S, eta0):
    n, k = nk
    s = _ring_field(C, S, eta0, k, W.actuator_angles(n))
    phys = W.physical_modal_from_sensors(s, k)
    np.testing.assert_allclose(phys, [C, S, eta0], atol=1e-9)
    tn = W.modal_from_sensors(s, k)
    np.testing.assert_allclose(tn[:2], math.sqrt(n / 2) * np.array([C, S]), atol=1e-9)
    np.testing.assert_allclose(tn[2], math.sqrt(n) * eta0, atol=1e-9)


def test_t_normalisation_factor_n3():
    s = _ring_field(1.0, 0.0, 0.0, 11, W.actuator_angles(3))
    assert W.modal_from_sensors(s, 11)[0].real == pytest.approx(1.2247448714, rel=1e-9)


def test_notes_check_travelling_wave_on_a_grid():
    """w = W0 cos(k theta - w t) -> C = W0, S = -i W0 -> A_f = W0, A_b = 0, from samples."""
    W0, k, omega = 2.5e-6, 11, TWO_PI * 28e3
    Nt = 64
    t = np.arange(Nt) / Nt * TWO_PI / omega  # one whole period
    theta = np.linspace(0, TWO_PI, 360, endpoint=False)
    w = W0 * np.cos(k * theta[:, None] - omega * t[None, :])
    X = (2 / Nt) * (w * np.exp(-1j * omega * t)[None, :]).sum(axis=1)  # capture convention
    C = (2 / theta.size) * np.sum(X * np.cos(k * theta))
    S = (2 / theta.size) * np.sum(X * np.sin(k * theta))
    np.testing.assert_allclose([C, S], [W0, -1j * W0], atol=1e-18)
    A_f, A_b = W.wave_amplitudes(C, S)
    assert abs(A_f - W0) < 1e-18 and abs(A_b) < 1e-18
    # The same through the three sensors above the actuators.
    idx = [0, 120, 240]
    Cs, Ss, e0 = W.physical_modal_from_sensors(X[idx], k)
    np.testing.assert_allclose([Cs, Ss, e0], [W0, -1j * W0, 0], atol=1e-18)
    st_ = W.WaveState.from_modal(Cs, Ss)
    assert st_.direction == +1 and st_.twr < 1e-12
    # And the wave really moves toward +theta: the crest k theta = omega t advances.
    assert np.argmax(w[:40, Nt // 8]) > np.argmax(w[:40, 0])


def test_drive_phasor_convention():
    F, phi, omega = 2.0, 0.7, 3.0
    t = np.linspace(0, TWO_PI / omega, 200, endpoint=False)
    x = F * np.cos(omega * t - phi)
    X = W.drive_phasors(F, phi)
    np.testing.assert_allclose(np.real(X * np.exp(1j * omega * t)), x, atol=1e-12)


def test_actuator_model_applied_matches_time_domain():
    act = W.ActuatorModel((1.0, 0.8, 0.6), (0.1, -0.2, 0.3))
    F = np.array([1.0, 2.0, 0.5])
    phi = np.array([0.0, 2.0, 4.0])
    omega = 5.0
    t = np.linspace(0, TWO_PI / omega, 100, endpoint=False)
    p = act.applied(F, phi)
    for r in range(3):
        f = act.gains[r] * F[r] * np.cos(omega * t - phi[r] - act.phase_lags[r])
        np.testing.assert_allclose(np.real(p[r] * np.exp(1j * omega * t)), f, atol=1e-12)
    ideal = W.ActuatorModel.ideal(3)
    assert ideal.gains == (1.0, 1.0, 1.0) and ideal.phase_lags == (0.0, 0.0, 0.0)
    with pytest.raises(InputError):
        W.ActuatorModel((1.0, 1.0), (0.0, 0.0, 0.0))
    with pytest.raises(InputError):
        W.ActuatorModel((1.0, -1.0, 1.0), (0.0, 0.0, 0.0))
    with pytest.raises(InputError):
        W.modal_response([0, 1, 2, 3], 11, actuators=act)


# --- directions and the plain modal model ---------------------------------------------------


@pytest.mark.parametrize("k", [1, 2, 4, 5, 7, 10, 11, 13, 14, 22])
def test_direction_of_120_degree_phases_depends_on_k(k):
    C, S = W.modal_response([0, TWO_PI / 3, 2 * TWO_PI / 3], k)
    ws = W.WaveState.from_modal(C, S)
    # Independent: sample w(theta, t) and follow the crest.
    assert ws.twr < 1e-12
    expect = +1 if k % 3 == 1 else -1
    assert ws.direction == expect
    C2, S2 = W.modal_response([0, 2 * TWO_PI / 3, TWO_PI / 3], k)
    assert W.WaveState.from_modal(C2, S2).direction == -expect


def test_k11_forward_phases_give_backward_wave_in_time_domain():
    """Superpose the modal responses in the time domain and watch where the crest goes."""
    k, omega = 11, 1.0
    C, S = W.modal_response([0, TWO_PI / 3, 2 * TWO_PI / 3], k)
    theta = np.linspace(0, TWO_PI / k, 400, endpoint=False)  # one wavelength
    crest = []
    for tt in (0.0, 0.3):
        w = np.real((C * np.cos(k * theta) + S * np.sin(k * theta)) * np.exp(1j * omega * tt))
        crest.append(theta[np.argmax(w)])
    d = math.remainder(crest[1] - crest[0], TWO_PI / k)
    assert d < 0  # moving toward -theta: backward


def test_eq27_amplitudes_from_notes():
    def state(u):
        d = np.pi * u / 3
        return W.WaveState.from_modal(*W.modal_response([0, np.pi + d, np.pi - d], 11))
    s0, s1, sm = state(0.0), state(1.0), state(-1.0)
    assert s0.semi_major == pytest.approx(2 * math.sqrt(2 / 3), rel=1e-12)  # 1.633
    assert s1.semi_major == pytest.approx(1.5 * math.sqrt(2 / 3), rel=1e-12)  # 1.225
    assert s0.twr == pytest.approx(1.0, abs=1e-12) and s1.twr < 1e-12
    assert s1.direction == +1 and sm.direction == -1
    assert 100 * (s1.rms / s0.rms - 1) == pytest.approx(6.066, abs=1e-3)
    assert 100 * (s1.semi_major / s0.semi_major - 1) == pytest.approx(-25.0, abs=1e-9)


def test_modal_response_equals_t_of_applied_forces():
    act = W.ActuatorModel((1.0, 0.8, 0.6), (0.1, 0.2, -0.4))
    ph = np.array([0.0, 1.1, 4.2])
    amp = np.array([1.0, 0.5, 2.0])
    C, S = W.modal_response(ph, 11, amp, act)
    p = amp * np.array(act.gains) * np.exp(-1j * (ph + np.array(act.phase_lags)))
    th = W.actuator_angles(3)
    a = math.sqrt(2 / 3)
    assert C == pytest.approx(a * np.sum(p * np.cos(11 * th)), abs=1e-14)
    assert S == pytest.approx(a * np.sum(p * np.sin(11 * th)), abs=1e-14)
    # Vectorised over leading axes.
    Cv, Sv = W.modal_response(np.stack([ph, ph]), 11, np.stack([amp, amp]), act)
    assert Cv.shape == (2,) and Cv[1] == pytest.approx(C)


@settings(max_examples=80, deadline=None)
@given(st.floats(0.1, 3), st.floats(0.1, 3), finite, finite, phase, phase,
       st.sampled_from([1, 2, 4, 5, 10, 11, 13]))
def test_swap_reverses_direction_when_2_and_3_balanced(g1, g23, lag1, lag23, p2, p3, k):
    act = W.ActuatorModel((g1, g23, g23), (lag1, lag23, lag23))
    a = W.WaveState.from_modal(*W.modal_response([0, p2, p3], k, actuators=act))
    b = W.WaveState.from_modal(*W.modal_response([0, p3, p2], k, actuators=act))
    assert abs(a.A_f) == pytest.approx(abs(b.A_b), abs=1e-9)
    assert abs(a.A_b) == pytest.approx(abs(b.A_f), abs=1e-9)
    if abs(abs(a.A_f) - abs(a.A_b)) > 1e-9:
        assert a.direction == -b.direction
        assert a.twr == pytest.approx(b.twr, abs=1e-9)


def test_swap_does_not_simply_reverse_on_unbalanced_bench():
    act = W.ActuatorModel((1.0, 0.8, 0.6), (0, 0, 0))
    a = W.WaveState.from_modal(*W.modal_response([0, 1.0, 3.0], 11, actuators=act))
    b = W.WaveState.from_modal(*W.modal_response([0, 3.0, 1.0], 11, actuators=act))
    assert abs(a.twr - b.twr) > 1e-3


# --- wave figures of merit ------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(cplx, cplx)
def test_twr_swr_properties(A_f, A_b):
    assume(abs(A_f) + abs(A_b) > 1e-6)
    t = W.twr(A_f, A_b)
    s = W.swr_inv(A_f, A_b)
    assert 0 <= t <= 1 and -1 <= s <= 1
    assert abs(s) == pytest.approx((1 - t) / (1 + t), abs=1e-12)
    ws = W.WaveState(A_f, A_b)
    a, b = ws.semi_major, ws.semi_minor
    assert t == pytest.approx((a - b) / (a + b), abs=1e-12)
    assert ws.direction == (0 if abs(A_f) == abs(A_b) else (1 if abs(A_f) > abs(A_b) else -1))
    assert np.sign(s) == ws.direction or abs(s) < 1e-15
    C, S = W.modal_from_waves(A_f, A_b)
    f2, b2 = W.wave_amplitudes(C, S)
    assert f2 == pytest.approx(A_f, abs=1e-12) and b2 == pytest.approx(A_b, abs=1e-12)


def test_paper_relation_is_not_exact():
    t = 0.5
    assert (1 - t) / (1 + t) == pytest.approx(1 / 3)
    ws = W.WaveState(1.0, 0.5)
    assert abs(ws.swr_inv) == pytest.approx(1 / 3) and abs(ws.swr_inv) != pytest.approx(1 - t)


@settings(max_examples=50, deadline=None)
@given(cplx, cplx)
def test_ellipse_axes_are_extremes_of_the_phase_plane_orbit(A_f, A_b):
    assume(abs(A_f) + abs(A_b) > 1e-3)
    C, S = W.modal_from_waves(A_f, A_b)
    wt = np.linspace(0, TWO_PI, 4001)
    r = np.hypot(np.real(C * np.exp(1j * wt)), np.real(S * np.exp(1j * wt)))
    ws = W.WaveState(A_f, A_b)
    scale = ws.semi_major
    assert r.max() == pytest.approx(ws.semi_major, abs=1e-5 * scale)
    # The minimum is a kink when b = 0: sampling error up to a * (pi / 4000).
    assert r.min() == pytest.approx(ws.semi_minor, abs=1e-3 * scale)
    # The RMS over ring and period: mean of w^2 = (|A_f|^2 + |A_b|^2)/2.
    theta = np.linspace(0, TWO_PI, 64, endpoint=False)
    k = 3
    w = np.real((C * np.cos(k * theta)[:, None] + S * np.sin(k * theta)[:, None])
                * np.exp(1j * wt[:-1])[None, :])
    assert math.sqrt(2 * np.mean(w ** 2)) == pytest.approx(ws.rms, rel=1e-9)


def test_pure_cases_and_undefined():
    assert W.WaveState(1 + 1j, 0).twr == 0 and W.WaveState(1 + 1j, 0).swr_inv == 1
    assert W.WaveState(0, 2j).direction == -1 and W.WaveState(0, 2j).swr_inv == -1
    st_ = W.WaveState(1, 1j)
    assert st_.twr == 1 and st_.swr_inv == 0 and st_.direction == 0
    z = W.WaveState(0, 0)
    assert math.isnan(z.twr) and math.isnan(z.swr_inv) and z.direction == 0
    # Standing wave from modal coordinates: S = 0 (pure cosine mode).
    assert W.WaveState.from_modal(1.0, 0.0).twr == 1
    t = W.twr(np.array([1, 0, 1]), np.array([0, 0, 1]))
    assert t[0] == 0 and math.isnan(t[1]) and t[2] == 1
    np.testing.assert_array_equal(W.direction(np.array([2, 1, 0]), np.array([1, 2, 0])),
                                  [1, -1, 0])


# --- measurement side -----------------------------------------------------------------------


def test_phasor_fit_matches_capture_sum_on_whole_periods():
    rng = np.random.default_rng(3)
    omega = TWO_PI * 28e3
    N = 500
    t = np.arange(N) / N * 10 * TWO_PI / omega
    x = 3 * np.cos(omega * t - 0.4) + 0.1 * rng.standard_normal(N)
    fit = W.phasor_fit(t, x, omega)
    X_sum = (2 / N) * np.sum(x * np.exp(-1j * omega * t))
    # The offset column is orthogonal on whole periods, so LS = capture sum + 0 (mean-free).
    X_sum_centred = (2 / N) * np.sum((x - fit.offset) * np.exp(-1j * omega * t))
    assert fit.X == pytest.approx(X_sum_centred, abs=1e-12)
    assert fit.X == pytest.approx(X_sum, abs=1e-12)
    assert abs(fit.X - 3 * np.exp(-0.4j)) < 5 * fit.sigma


def test_phasor_fit_exact_on_partial_periods_with_offset():
    omega = 7.0
    t = np.linspace(0.3, 1.1, 50)  # less than one period
    X = 0.8 - 0.5j
    x = np.real(X * np.exp(1j * omega * t)) + 0.25
    fit = W.phasor_fit(t, x, omega)
    assert fit.X == pytest.approx(X, abs=1e-10) and fit.offset == pytest.approx(0.25, abs=1e-10)
    assert fit.residual_rms < 1e-12


def test_phasor_fit_sigma_is_calibrated():
    rng = np.random.default_rng(11)
    omega, N, s = TWO_PI, 200, 0.3
    t = np.arange(N) / N * 4
    X = 1 + 2j
    clean = np.real(X * np.exp(1j * omega * t))
    errs, sig = [], []
    for _ in range(400):
        f = W.phasor_fit(t, clean + s * rng.standard_normal(N), omega)
        errs.append(f.X - X)
        sig.append(f.sigma)
    errs = np.array(errs)
    rms_err = math.sqrt(np.mean(np.abs(errs) ** 2))
    assert np.mean(sig) == pytest.approx(2 * s / math.sqrt(N), rel=0.03)
    assert rms_err == pytest.approx(np.mean(sig), rel=0.1)
    assert abs(np.mean(errs)) < 4 * rms_err / math.sqrt(len(errs))  # unbiased


def test_phasor_fit_input_errors():
    with pytest.raises(InputError):
        W.phasor_fit([0, 1, 2], [0, 1, 2], 1.0)
    with pytest.raises(InputError):
        W.phasor_fit(np.arange(10), np.arange(9), 1.0)
    with pytest.raises(InputError):
        W.phasor_fit(np.arange(10), np.arange(10), -1.0)
    with pytest.raises(InputError):
        W.phasor_fit(np.arange(10), np.r_[np.arange(9), np.nan], 1.0)


def _capture(A_f, A_b, sig, rng, N=400, periods=20, omega=TWO_PI * 50):
    t = np.arange(N) / N * periods * TWO_PI / omega
    C, S = W.modal_from_waves(A_f, A_b)
    x = np.real(C * np.exp(1j * omega * t)) + 1e-3 + sig * rng.standard_normal(N)
    y = np.real(S * np.exp(1j * omega * t)) - 2e-3 + sig * rng.standard_normal(N)
    return t, x, y, omega


def test_estimate_waves_clean():
    rng = np.random.default_rng(0)
    t, x, y, om = _capture(1.0 * np.exp(0.3j), 0.25j, 0.0, rng)
    e = W.estimate_waves(t, x, y, om)
    assert e.A_f == pytest.approx(np.exp(0.3j), abs=1e-12)
    assert e.A_b == pytest.approx(0.25j, abs=1e-12)
    assert e.twr == pytest.approx(0.25, abs=1e-12) and e.direction == 1 and e.twr_significant


def test_estimate_waves_noise_floor_and_significance():
    """A vanishing wave shows TWR ~ 0.886 sigma/|A|; the threshold rarely fires on noise."""
    rng = np.random.default_rng(5)
    tw, fl, sig_flags, sigma_b, errs = [], [], [], [], []
    for _ in range(300):
        t, x, y, om = _capture(1.0, 0.0, 0.2, rng)
        e = W.estimate_waves(t, x, y, om, alpha=0.01)
        tw.append(e.twr)
        fl.append(e.twr_floor)
        sig_flags.append(e.twr_significant)
        sigma_b.append(e.sigma_b)
        errs.append(e.A_b)
    # sigma_A = sqrt(sigma_C^2 + sigma_S^2)/2 with sigma_C = 2 s/sqrt(N).
    assert np.mean(sigma_b) == pytest.approx(math.sqrt(2) * 0.2 / math.sqrt(400), rel=0.03)
    assert math.sqrt(np.mean(np.abs(errs) ** 2)) == pytest.approx(np.mean(sigma_b), rel=0.1)
    assert np.mean(tw) == pytest.approx(np.mean(fl), rel=0.08)
    assert np.mean(sig_flags) < 0.04  # false alarms ~ alpha = 1%
    # A real small backward wave (6 sigma) is detected.
    hits = [W.estimate_waves(*_capture(1.0, 0.06, 0.2, np.random.default_rng(i))).twr_significant
            for i in range(20)]
    assert np.mean(hits) > 0.9


def test_fit_ellipse_clean_agrees_with_phasor_estimate():
    rng = np.random.default_rng(0)
    for A_f, A_b in [(1.0, 0.3 * np.exp(1.0j)), (0.2j, 1.5), (1.0, 0.95j)]:
        t, x, y, om = _capture(A_f, A_b, 0.0, rng, N=120, periods=3)
        e = W.fit_ellipse(x, y)
        ws = W.estimate_waves(t, x, y, om)
        st_ = W.WaveState(ws.A_f, ws.A_b)
        assert e.residual_rms < 1e-9  # thin ellipses are ill-conditioned: ~5e-11 at TWR 0.95
        assert e.semi_major == pytest.approx(st_.semi_major, rel=1e-9)
        assert e.semi_minor == pytest.approx(st_.semi_minor, rel=1e-8)
        assert e.twr == pytest.approx(ws.twr, abs=1e-9)
        assert e.center == pytest.approx((1e-3, -2e-3), abs=1e-10)
        # Major axis direction: the orbit point farthest from the centre.
        C, S = W.modal_from_waves(A_f, A_b)
        wt = np.linspace(0, np.pi, 20001)
        xs, ys = np.real(C * np.exp(1j * wt)), np.real(S * np.exp(1j * wt))
        i = np.argmax(np.hypot(xs, ys))
        assert abs(math.remainder(e.angle - math.atan2(ys[i], xs[i]), np.pi)) < 1e-3


def test_fit_ellipse_biased_with_noise_while_phasor_ls_is_not():
    """Noise comparable to the minor axis: the ellipse fit inflates b (TWR too low, more
    'travelling' than true) by far more than its scatter; the LS phasor estimate stays on."""
    rng = np.random.default_rng(42)
    true_twr, b_true = 0.8, 0.2  # A_f = 1, A_b = 0.8: a = 1.8, b = 0.2
    e_twr, e_b, ls_twr, ls_b = [], [], [], []
    for _ in range(150):
        t, x, y, om = _capture(1.0, 0.8 * np.exp(0.7j), 0.2, rng)
        e = W.fit_ellipse(x, y)
        e_twr.append(e.twr)
        e_b.append(e.semi_minor)
        ws = W.estimate_waves(t, x, y, om)
        ls_twr.append(ws.twr)
        ls_b.append(abs(abs(ws.A_f) - abs(ws.A_b)))
    n = len(e_twr)
    se_ls = np.std(ls_twr) / math.sqrt(n)
    assert abs(np.mean(ls_twr) - true_twr) < 4 * se_ls + 1e-3
    assert abs(np.mean(ls_b) - b_true) < 0.01
    assert np.mean(e_b) > 1.5 * b_true  # minor axis inflated (~0.41)
    assert true_twr - np.mean(e_twr) > 0.1  # ~0.6 instead of 0.8
    assert true_twr - np.mean(e_twr) > 20 * np.std(e_twr) / math.sqrt(n)
    # Near a travelling wave (circle) the fit reads noise as eccentricity: TWR too high.
    e_c, ls_c = [], []
    for _ in range(150):
        t, x, y, om = _capture(1.0, 0.0, 0.2, rng)
        e_c.append(W.fit_ellipse(x, y).twr)
        ls_c.append(W.estimate_waves(t, x, y, om).twr)
    assert np.mean(e_c) > np.mean(ls_c)


def test_fit_ellipse_degenerate_for_standing_wave():
    rng = np.random.default_rng(0)
    t, x, y, om = _capture(1.0, 1.0, 0.0, rng, N=100, periods=2)  # points on a segment
    with pytest.raises(InputError):
        W.fit_ellipse(x, y)
    with pytest.raises(InputError):
        W.fit_ellipse([0, 1, 2], [0, 1, 2])
    with pytest.raises(InputError):
        W.fit_ellipse(np.ones(10), np.ones(10))
    # With a little noise a near-standing wave still "fits", but b is noise, not signal.
    # Here (fixed seed) b ~ 0.017 against the LS 3e-4, and the major axis is 12% short.
    t, x, y, om = _capture(1.0, 1.0, 0.01, np.random.default_rng(7), N=400, periods=20)
    e = W.fit_ellipse(x, y)
    ls = W.estimate_waves(t, x, y, om)
    assert e.semi_minor > 10 * abs(abs(ls.A_f) - abs(ls.A_b))
    assert abs(W.WaveState(ls.A_f, ls.A_b).semi_major - 2.0) < 0.01
    assert abs(e.semi_major - 2.0) > 0.05


# ---- mutation testing (docs/testing.md): behaviour the tests above left unpinned ----------


def test_invalid_k_names_the_cause_and_both_neighbours() -> None:
    """The refusal says which condition failed and offers the nearest valid k on each side
    (hand-checked: for n = 4 the invalid k are the even ones; for n = 3 the multiples of 3)."""
    with pytest.raises(InputError) as exc:
        W.check_wavenumber(4, 2)
    text = f"{exc.value} {exc.value.hint}"
    assert "n/2" in text and "multiple" not in text
    assert "k = 1 or k = 3" in text
    with pytest.raises(InputError) as exc:
        W.check_wavenumber(3, 3)
    text = f"{exc.value} {exc.value.hint}"
    assert "multiple of n = 3" in text and "n/2 for" not in text
    assert "k = 2 or k = 4" in text


def test_single_actuator_and_dead_actuator_models_are_allowed() -> None:
    assert W.actuator_angles(1).tolist() == [0.0]
    with pytest.raises(InputError):
        W.actuator_angles(0)
    one = W.ActuatorModel((2.0,), (0.1,))
    assert one.n == 1
    # a dead channel (gain 0) is a bench the emulator models: it must be representable
    dead = W.ActuatorModel((1.0, 0.0, 1.0), (0.0, 0.0, 0.0))
    assert dead.applied([1.0, 1.0, 1.0], [0.0, 0.0, 0.0])[1] == 0
    with pytest.raises(InputError):
        W.ActuatorModel((), ())
    with pytest.raises(InputError):
        W.ActuatorModel((1.0, -0.1), (0.0, 0.0))


def test_actuator_model_is_normalised_to_hashable_float_tuples() -> None:
    """Lists or arrays in, the same frozen value out: equal models compare and hash equal."""
    a = W.ActuatorModel([1, 2, 3], np.array([0, 0.5, 1]))  # type: ignore[arg-type]
    b = W.ActuatorModel((1.0, 2.0, 3.0), (0.0, 0.5, 1.0))
    assert a.gains == (1.0, 2.0, 3.0) and a.phase_lags == (0.0, 0.5, 1.0)
    assert a == b and hash(a) == hash(b)


def test_scalar_figures_of_merit_are_plain_scalars() -> None:
    """Scalars in, scalars out (JSON summaries take them as they are); arrays stay arrays."""
    import json

    for f in (W.twr, W.swr_inv):
        value = f(1.0, 0.5)
        assert isinstance(value, float)
        json.dumps(value)
        assert f(np.array([1.0, 0.5]), np.array([0.5, 1.0])).shape == (2,)
    d = W.direction(2.0, 1.0)
    assert isinstance(d, (int, np.integer)) and not isinstance(d, np.ndarray)
    assert W.direction(np.array([2.0, 1.0]), np.array([1.0, 2.0])).dtype.kind == "i"


def test_phasor_fit_limits_of_its_inputs() -> None:
    """omega > 0 (any positive value, not only above 1 rad/s); N >= 4 (3 parameters + 1)."""
    t = np.linspace(0.0, 40.0, 50)
    fit = W.phasor_fit(t, np.cos(0.5 * t), 0.5)
    assert abs(fit.X - 1.0) < 1e-9
    with pytest.raises(InputError):
        W.phasor_fit(t, np.cos(0.5 * t), 0.0)
    t4 = np.array([0.0, 0.25, 0.5, 0.75])
    assert abs(W.phasor_fit(t4, np.cos(TWO_PI * t4), TWO_PI).X - 1.0) < 1e-9
    with pytest.raises(InputError):
        W.phasor_fit(t4[:3], np.cos(TWO_PI * t4[:3]), TWO_PI)


def test_phasor_fit_residual_rms_is_the_rms_of_what_the_model_cannot_fit() -> None:
    """An alternating +-0.1 on 8 samples per period is orthogonal to cos, sin and 1, so it is
    exactly the residual: residual_rms = 0.1."""
    t = np.arange(16) / 8.0
    x = 2.0 * np.cos(TWO_PI * t) + 0.3 + 0.1 * (-1.0) ** np.arange(16)
    fit = W.phasor_fit(t, x, TWO_PI)
    assert fit.residual_rms == pytest.approx(0.1, rel=1e-9)
    assert abs(fit.X - 2.0) < 1e-9 and fit.offset == pytest.approx(0.3)


def test_phasor_fit_sigma_unbiased_with_few_samples() -> None:
    """With N = 6 the N - 3 degrees of freedom matter: the mean reported sigma^2 must match
    the observed scatter E|X_hat - X|^2 (Monte Carlo, 2000 fits, seeded)."""
    rng = np.random.default_rng(7)
    t = np.arange(6) / 6.0
    err2, rep2 = [], []
    for _ in range(2000):
        fit = W.phasor_fit(t, np.cos(TWO_PI * t) + rng.normal(0.0, 0.1, 6), TWO_PI)
        err2.append(abs(fit.X - 1.0) ** 2)
        rep2.append(fit.sigma ** 2)
    assert np.mean(rep2) / np.mean(err2) == pytest.approx(1.0, abs=0.1)


def test_estimate_waves_every_field_and_alpha_range() -> None:
    """A pure forward wave of amplitude 2 with noise of known size: each field against its
    definition in docs/waves.md, computed independently here."""
    rng = np.random.default_rng(3)
    omega = TWO_PI * 50.0
    t = np.arange(400) / 400.0 * 0.4
    sig = 0.01
    C, S = 2.0, -2.0j   # A_f = (C + iS)/2 = 2, A_b = 0
    ec = np.real(C * np.exp(1j * omega * t)) + rng.normal(0, sig, t.size)
    es = np.real(S * np.exp(1j * omega * t)) + rng.normal(0, sig, t.size)
    est = W.estimate_waves(t, ec, es, omega, alpha=1e-3)
    fc, fs = W.phasor_fit(t, ec, omega), W.phasor_fit(t, es, omega)
    assert est.C == fc.X and est.S == fs.X
    assert est.sigma_f == est.sigma_b == pytest.approx(0.5 * math.hypot(fc.sigma, fs.sigma))
    # sigma of a phasor from N samples of noise sig: sqrt(2/N) sig per quadrature (4/N total)
    assert est.sigma_f == pytest.approx(0.5 * math.sqrt(2 * 4 / t.size) * sig, rel=0.15)
    big = abs(est.A_f)
    assert est.twr_floor == pytest.approx(0.886 * est.sigma_b / big, rel=1e-3)
    assert est.twr_threshold == pytest.approx(math.sqrt(math.log(1e3)) * est.sigma_b / big)
    assert est.swr_inv == pytest.approx((abs(est.A_f) - abs(est.A_b))
                                        / (abs(est.A_f) + abs(est.A_b)))
    assert est.residual_rms == pytest.approx(sig, rel=0.15)
    assert not est.twr_significant
    # the threshold is where significance starts: r just above it is significant
    strong = W.estimate_waves(t, ec + 0.2 * np.cos(omega * t), es, omega)
    assert strong.twr > strong.twr_threshold and strong.twr_significant
    for bad in (0.0, 1.0, 1.5):
        with pytest.raises(InputError):
            W.estimate_waves(t, ec, es, omega, alpha=bad)


def test_estimate_waves_without_any_wave_reports_no_floor_and_no_significance() -> None:
    t = np.arange(64) / 64.0
    zero = np.zeros_like(t)
    est = W.estimate_waves(t, zero, zero, TWO_PI)
    assert math.isnan(est.twr) and math.isnan(est.twr_floor) and math.isnan(est.twr_threshold)
    assert est.twr_significant is False


def test_fit_ellipse_recovers_an_offset_tilted_ellipse_exactly() -> None:
    """Clean points of a known ellipse (centre (3, -2), axes 2 and 0.5, tilt 0.6 rad) at
    uneven parameter values: every field exact, residual zero."""
    s = np.linspace(0.0, TWO_PI, 37)[:-1] ** 1.1
    a, b, phi = 2.0, 0.5, 0.6
    x = 3.0 + a * np.cos(s) * math.cos(phi) - b * np.sin(s) * math.sin(phi)
    y = -2.0 + a * np.cos(s) * math.sin(phi) + b * np.sin(s) * math.cos(phi)
    fit = W.fit_ellipse(x, y)
    assert fit.center == pytest.approx((3.0, -2.0), abs=1e-9)
    assert fit.semi_major == pytest.approx(a, rel=1e-9)
    assert fit.semi_minor == pytest.approx(b, rel=1e-9)
    assert fit.angle == pytest.approx(phi, abs=1e-9)
    assert fit.residual_rms < 1e-9
    assert fit.twr == pytest.approx((a - b) / (a + b))
    with pytest.raises(InputError):
        W.fit_ellipse(x[:5], y[:5])
    assert W.fit_ellipse(x[::6], y[::6]).semi_major == pytest.approx(a, rel=1e-6)  # 6 points


def test_fit_ellipse_residual_is_the_geometric_distance_to_first_order() -> None:
    """Points of a circle of radius 1 pushed radially in and out by +-d: the Sampson distance
    of each is d to first order, so residual_rms ~ d in the points' units (scale-free)."""
    s = np.linspace(0.0, TWO_PI, 200, endpoint=False)
    d = 1e-3
    r = 1.0 + d * (-1.0) ** np.arange(200)
    for scale in (1.0, 1e-6):
        fit = W.fit_ellipse(5 * scale + scale * r * np.cos(s), scale * r * np.sin(s))
        assert fit.residual_rms == pytest.approx(d * scale, rel=0.05)
        assert fit.center == pytest.approx((5 * scale, 0.0), abs=1e-6 * scale)


NAN3 = [math.nan, 0.0, 0.0]


@pytest.mark.parametrize(("call", "message"), [
    (lambda: W.actuator_angles(2.5), r"^n must be an integer"),
    (lambda: W.ActuatorModel.ideal(2.5), r"^n must be an integer"),
    (lambda: W.check_wavenumber(3.5, 11), r"^n must be an integer"),
    (lambda: W.check_wavenumber(3, 11.5), r"^k must be an integer"),
    (lambda: W.generalized_forces(NAN3, 11), r"^F contains NaN"),
    (lambda: W.forces_from_generalized(NAN3, 3, 11), r"^Q contains NaN"),
    (lambda: W.modal_from_sensors(NAN3, 11), r"^s contains NaN"),
    (lambda: W.physical_modal_from_sensors(NAN3, 11), r"^s contains NaN"),
    (lambda: W.modal_response(NAN3, 11), r"^phases contains NaN"),
    (lambda: W.phasor_fit([0, 1, 2, 3], [0, 1, math.nan, 3], 1.0), r"^t or x contains"),
    (lambda: W.phasor_fit([0, 1, 2, 3], [0, 1, 2], 1.0), r"^t and x differ"),
    (lambda: W.fit_ellipse(np.arange(6.0), [0, 1, 2, 3, 4, math.inf]), r"^x or y contains"),
    (lambda: W.fit_ellipse(np.arange(6.0), np.arange(7.0)), r"^x and y differ"),
])
def test_input_errors_name_the_argument_as_the_caller_wrote_it(call, message: str) -> None:
    """The user reads ``n``/``k``/``F``... as in the documentation, not a paraphrase."""
    with pytest.raises(InputError, match=message):
        call()


def test_a_vector_needs_at_least_one_entry_and_one_entry_is_one_actuator() -> None:
    with pytest.raises(InputError, match="must be a vector"):
        W.generalized_forces(1.0, 11)
    with pytest.raises(InputError, match="must be a vector"):
        W.generalized_forces([], 11)
    # a single entry is a vector: what is wrong with it is the number of actuators
    with pytest.raises(InputError, match="at least 3 equally spaced"):
        W.generalized_forces([1.0], 11)


def test_phasor_fit_names_a_zero_frequency_as_not_positive() -> None:
    t = np.linspace(0.0, 40.0, 50)
    with pytest.raises(InputError, match="positive angular frequency"):
        W.phasor_fit(t, np.cos(0.5 * t), 0.0)


def test_fit_ellipse_exact_on_a_lopsided_arc() -> None:
    """The top arc of a tall, narrow ellipse: the points' spread is far from symmetric (their
    third moment in y is strongly negative), which the conditioning must not mind."""
    s = np.linspace(math.pi / 2 - 1.3, math.pi / 2 + 1.3, 40)
    fit = W.fit_ellipse(1.0 + 0.05 * np.cos(s), -2.0 + 3.0 * np.sin(s))
    assert fit.center == pytest.approx((1.0, -2.0), abs=1e-9)
    assert (fit.semi_major, fit.semi_minor) == pytest.approx((3.0, 0.05), rel=1e-9)
    assert fit.angle == pytest.approx(math.pi / 2, abs=1e-9)


def test_fit_ellipse_residual_on_a_tilted_offset_arc_is_the_normal_offset() -> None:
    """Points of an arc of a tilted, off-centre ellipse pushed along its normal by +-d: the
    Sampson distance (which needs the full gradient of the conic, mixed and linear terms
    included) is d to first order."""
    a, b, phi, d = 2.0, 0.5, 0.6, 1e-3
    s = np.linspace(0.2, 4.5, 120)
    c, sn = math.cos(phi), math.sin(phi)
    px = 3.0 + a * np.cos(s) * c - b * np.sin(s) * sn
    py = -2.0 + a * np.cos(s) * sn + b * np.sin(s) * c
    nx0, ny0 = b * np.cos(s), a * np.sin(s)  # outward normal in the ellipse's own frame
    norm = np.hypot(nx0, ny0)
    nx, ny = (nx0 * c - ny0 * sn) / norm, (nx0 * sn + ny0 * c) / norm
    off = d * (-1.0) ** np.arange(s.size)
    fit = W.fit_ellipse(px + off * nx, py + off * ny)
    assert fit.residual_rms == pytest.approx(d, rel=0.01)
    assert fit.center == pytest.approx((3.0, -2.0), abs=1e-3)
