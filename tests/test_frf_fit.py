"""The FRF fitter on synthetic data: exact recovery without noise, honest uncertainties with it.

Synthetic data come from :meth:`FrfModel.response`, checked first against an independent
evaluation (python-control's frequency response of the coefficients, and the two-inertia
formula of docs/bench.md).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from labctl.core.errors import InputError
from procedures.frf_fit import FrfModel, fit_frf, sk_init

F = np.geomspace(0.3, 30, 20)
ABOVE = FrfModel(0.2, 3.7, 0.03, 8.0, 0.06)
BELOW = FrfModel(0.2, 4.0, 0.04, 3.0, 0.02, real_pole_rad_s=0.4, delay_s=0.002)
NOZERO = FrfModel(-0.2, 3.7, 0.03)
FULL = FrfModel(0.45, 3.7, 0.033, 8.0, 0.065, real_pole_rad_s=0.32, delay_s=0.0005,
                lag_rad_s=125.0)


def opts(m: FrfModel) -> dict:
    return dict(zeros=m.has_zeros, real_pole=m.real_pole_rad_s > 0, delay=m.delay_s > 0,
                lag=m.lag_rad_s > 0)


def test_model_against_control_and_two_inertia_formula() -> None:
    import control

    m = FULL
    tf = m.transfer_function()
    h = np.array([complex(tf(1j * 2 * np.pi * f)) for f in F]) * np.exp(
        -1j * 2 * np.pi * F * m.delay_s)
    np.testing.assert_allclose(m.response(F), h, rtol=1e-10)
    # with a Pade delay python-control's object follows the delay at low frequency
    tp = m.transfer_function(pade_order=4)
    assert complex(tp(1j * 2 * np.pi)) == pytest.approx(complex(m.response(1.0)), rel=1e-6)
    assert isinstance(tp, control.TransferFunction)
    # docs/bench.md: theta_enc/M of the two-inertia rotor, no drag (a = 0)
    j1, j2, beta = 6e-5, 2.4e-5, 0.4
    k = (2 * np.pi * 3.7) ** 2 * j1 * j2 / (j1 + j2)
    c = 2 * 0.03 * math.sqrt(k * j1 * j2 / (j1 + j2))
    s = 1j * 2 * np.pi * F
    jj = j1 + j2
    g = ((1 - beta) * j2 * s**2 + c * s + k) / (s**2 * (j1 * j2 * s**2 + c * jj * s + k * jj))
    wz = math.sqrt(k / ((1 - beta) * j2))
    zz = c / (2 * math.sqrt(k * (1 - beta) * j2))
    two = FrfModel(1 / jj, 3.7, 0.03, wz / (2 * np.pi), zz)
    np.testing.assert_allclose(two.response(F), g, rtol=1e-9)


@pytest.mark.parametrize("m", [ABOVE, BELOW, NOZERO, FULL], ids=["above", "below", "nozero",
                                                                  "full"])
def test_exact_recovery_noise_free(m: FrfModel) -> None:
    fit = fit_frf(F, m.response(F), **opts(m))
    got = fit.model
    for name in ("gain", "pole_freq_hz", "pole_damping", "zero_freq_hz", "zero_damping",
                 "real_pole_rad_s", "lag_rad_s"):
        assert getattr(got, name) == pytest.approx(getattr(m, name), rel=1e-6, abs=1e-12), name
    assert got.delay_s == pytest.approx(m.delay_s, abs=1e-9)
    assert fit.rms_mag_db < 1e-6 and fit.rms_phase_rad < 1e-6
    num, den = got.coefficients()
    n0, d0 = m.coefficients()
    np.testing.assert_allclose(num, n0, rtol=1e-5)
    np.testing.assert_allclose(den, d0, rtol=1e-5, atol=1e-9)


def test_levy_sk_start_is_exact_for_the_rational_part() -> None:
    # with the integrators divided out the rational model is exact: SK converges onto it
    for m in (ABOVE, FrfModel(0.2, 4.0, 0.04, 3.0, 0.02, real_pole_rad_s=0.4)):
        start, its = sk_init(F, m.response(F), np.ones(F.size), zeros=True,
                             real_pole=m.real_pole_rad_s > 0)
        assert start.pole_freq_hz == pytest.approx(m.pole_freq_hz, rel=1e-6)
        assert start.zero_freq_hz == pytest.approx(m.zero_freq_hz, rel=1e-6)
        assert start.gain == pytest.approx(m.gain, rel=1e-6)
        assert its < 30


@settings(max_examples=25, deadline=None)
@given(fp=st.floats(1.0, 10.0), ratio=st.floats(0.4, 2.5), zp=st.floats(0.01, 0.2),
       zz=st.floats(0.01, 0.2))
def test_zeros_on_either_side_of_the_poles(fp: float, ratio: float, zp: float,
                                           zz: float) -> None:
    assume(abs(ratio - 1) >= 0.08)   # coincident pairs cancel: nothing to identify
    m = FrfModel(0.3, fp, zp, fp * ratio, zz, real_pole_rad_s=0.3)
    fit = fit_frf(F, m.response(F), real_pole=True)
    assert fit.model.pole_freq_hz == pytest.approx(fp, rel=1e-4)
    assert fit.model.zero_freq_hz == pytest.approx(fp * ratio, rel=1e-4)


@pytest.mark.parametrize("m", [ABOVE, BELOW], ids=["above", "below"])
def test_uncertainties_are_honest(m: FrfModel) -> None:
    rng = np.random.default_rng(7)
    g = m.response(F)
    sig = 0.02 * np.abs(g)
    names = ("pole_freq_hz", "pole_damping", "zero_freq_hz", "zero_damping", "gain")
    pulls, chi2 = [], []
    for _ in range(120):
        gn = g + sig * (rng.standard_normal(F.size) + 1j * rng.standard_normal(F.size))
        fit = fit_frf(F, gn, sig, **opts(m))
        pulls.append([(getattr(fit.model, n) - getattr(m, n)) / fit.sigma[n] for n in names])
        chi2.append(fit.chi2_red)
    pulls = np.array(pulls)
    assert np.all(np.abs(pulls.mean(axis=0)) < 0.35), pulls.mean(axis=0)
    assert np.all((pulls.std(axis=0) > 0.75) & (pulls.std(axis=0) < 1.3)), pulls.std(axis=0)
    assert np.mean(chi2) == pytest.approx(1.0, abs=0.15)


def test_sigma_scaled_up_when_the_stated_uncertainty_is_too_small() -> None:
    rng = np.random.default_rng(3)
    g = ABOVE.response(F)
    gn = g * (1 + 0.02 * (rng.standard_normal(F.size) + 1j * rng.standard_normal(F.size)))
    honest = fit_frf(F, gn, 0.02 * np.abs(g))
    claimed = fit_frf(F, gn, 0.002 * np.abs(g))        # ten times too optimistic
    assert claimed.chi2_red > 50
    assert claimed.sigma["pole_freq_hz"] == pytest.approx(honest.sigma["pole_freq_hz"],
                                                          rel=0.3)


def test_bad_input_refused() -> None:
    with pytest.raises(InputError, match="cannot determine"):
        fit_frf(F[:3], ABOVE.response(F[:3]), real_pole=True, delay=True)
    with pytest.raises(InputError, match="> 0"):
        fit_frf(-F, ABOVE.response(F))
    with pytest.raises(InputError, match="uncertainties"):
        fit_frf(F, ABOVE.response(F), np.zeros(F.size))
