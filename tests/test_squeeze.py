"""Squeeze-film solver: C kernel = NumPy spec, validation anchors, symmetries, bad input."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from labctl.core.errors import InputError, LabctlError
from sim import squeeze_ref
from sim.squeeze import (
    SolverDidNotConverge,
    _discrete,
    _setup,
    period_map,
    radial_grid,
    solve,
)

R_IN, R_OUT, K, F = 0.05, 0.075, 11, 28000.0
MU, PA = 1.81e-5, 101325.0
OMEGA = 2 * math.pi * F


def h0_for_sigma(sigma: float) -> float:
    return math.sqrt(12 * MU * OMEGA * R_OUT**2 / (PA * sigma))


def small(**kw):
    """A small, fast grid."""
    base = dict(nr=16, nth=12, nsteps=48, error_estimate=False)
    base.update(kw)
    return base


# --------------------------------------------------------------------------- C == NumPy spec


@pytest.mark.parametrize("case", [
    dict(h0=20e-6, af=2e-6 + 1e-6j, ab=0.7e-6 - 0.2e-6j, k=11, nth=8),
    dict(h0=150e-6, af=50e-6, ab=20e-6j, k=3, nth=9),
    dict(h0=20e-6, af=8e-6j, ab=0, k=0, nth=1),
])
@pytest.mark.parametrize("inner", [(-1.0, 3), (1e-11, 40)])
def test_c_kernel_matches_numpy_reference(case, inner) -> None:
    profile = (np.linspace(R_IN, R_OUT, 7), [0.8, 0.9, 1.0, 1.05, 1.0, 0.95, 0.9])
    s = _setup(R_IN, R_OUT, case["h0"], case["af"], case["ab"], case["k"], F, MU, PA, profile)
    prob = _discrete(s, 12, case["nth"], 24)
    rng = np.random.default_rng(1)
    q0 = 1.0 + 0.05 * rng.random(prob.shape)
    qc, sc, stc = period_map(prob, q0, 2, inner[0], inner[1], kernel="c")
    qn, sn, stn = period_map(prob, q0, 2, inner[0], inner[1], kernel="numpy")
    assert stc["status"] == stn["status"] == 0
    assert stc["inner_total"] == stn["inner_total"]
    assert np.max(np.abs(qc - qn)) < 1e-12
    for name in ("P", "H3Q", "PdH"):
        assert np.max(np.abs(sc[name] - sn[name])) < 1e-12 * prob.nsteps


def test_full_solve_c_and_numpy_agree() -> None:
    args = (R_IN, R_OUT, 20e-6, 3e-6, 1e-6, K, F)
    rc = solve(*args, **small(nr=12, nth=8, nsteps=24), kernel="c")
    rn = solve(*args, **small(nr=12, nth=8, nsteps=24), kernel="numpy")
    assert rc.periods == rn.periods
    assert rc.lift_N == pytest.approx(rn.lift_N, rel=1e-11)
    assert rc.torque_Nm == pytest.approx(rn.torque_Nm, rel=1e-10)


def test_c_kernel_releases_the_gil() -> None:
    """While the kernel runs in a thread, the main thread keeps executing Python."""
    s = _setup(R_IN, R_OUT, 20e-6, 2e-6, 0, K, F, MU, PA, None)
    prob = _discrete(s, 64, 32, 64)
    q0 = np.ones(prob.shape)
    worker = threading.Thread(target=period_map, args=(prob, q0, 8, -1.0, 4))
    t0 = time.perf_counter()
    worker.start()
    ticks = 0
    while worker.is_alive():
        ticks += 1
        time.sleep(0.0005)
    worker.join()
    elapsed = time.perf_counter() - t0
    assert elapsed > 0.02  # long enough to observe
    assert ticks > 5


# --------------------------------------------------------------------------- grid


def test_radial_grid_is_clustered_at_both_edges() -> None:
    sigma = 5303.0
    rho = radial_grid(2 / 3, 32, sigma)
    d = np.diff(rho)
    assert rho[0] == pytest.approx(2 / 3) and rho[-1] == 1.0
    assert np.all(d > 0)
    layer = math.sqrt(2 / sigma)
    assert d[0] < layer / 5 and d[-1] < layer / 5
    assert d[len(d) // 2] > 3 * d[0]
    assert d[0] == pytest.approx(d[-1], rel=1e-6)  # symmetric
    uniform = radial_grid(2 / 3, 32, sigma, edge_fraction=0.0)
    assert np.allclose(np.diff(uniform), (1 - 2 / 3) / 32)


# --------------------------------------------------------------------------- piston anchors


@pytest.mark.parametrize("sigma", [50.0, 5000.0])
@pytest.mark.parametrize("eps", [0.1, 0.5])
def test_piston_identity_h3p2(sigma, eps) -> None:
    """<H^3 P^2> = 1 + 1.5 eps^2 at every node, at any sigma (flux form, exact discretely)."""
    h0 = h0_for_sigma(sigma)
    r = solve(R_IN, R_OUT, h0, 1j * eps * h0, 0, 0, F, nr=32, nsteps=48,
              error_estimate=False, tol=1e-12)
    assert np.max(np.abs(r.mean_h3p2 - (1 + 1.5 * eps**2))) < 1e-10


def test_travelling_wave_identity_h3p2() -> None:
    """Pure travelling wave, R = 1: <H^3 P^2> = <H^3> (nsteps a multiple of nth)."""
    eps = 0.3
    h0 = 20e-6
    r = solve(R_IN, R_OUT, h0, eps * h0, 0, K, F, nr=16, nth=12, nsteps=48,
              error_estimate=False, tol=1e-12)
    assert np.max(np.abs(r.mean_h3p2 - (1 + 1.5 * eps**2))) < 1e-9


@pytest.mark.parametrize("eps", [0.1, 0.3, 0.5])
def test_piston_mean_pressure_approaches_infinite_sigma_limit(eps) -> None:
    limit = math.sqrt((1 + 1.5 * eps**2) / (1 - eps**2)) - 1
    gauges = []
    for sigma in (10.0, 100.0, 1e3, 1e4):
        h0 = h0_for_sigma(sigma)
        r = solve(R_IN, R_OUT, h0, 1j * eps * h0, 0, 0, F, nr=48, nsteps=64,
                  error_estimate=False, tol=1e-11)
        gauges.append(r.mean_p[r.mean_p.shape[0] // 2, 0] - 1)  # mid-annulus
    ratio = [g / limit for g in gauges]
    # rises from near 0 (leaky film), overshoots slightly near sigma ~ 300 (the pressure lags
    # the gap there), then settles onto the limit from above (docs/simulator.md table)
    assert ratio[0] < 0.1 and ratio[1] < ratio[2]
    assert abs(ratio[2] - 1) < 0.06
    assert abs(ratio[3] - 1) < 0.003
    assert abs(ratio[3] - 1) < abs(ratio[2] - 1)


# --------------------------------------------------------------------------- travelling wave


def test_small_amplitude_strip_shear_at_mid_radius() -> None:
    h0, eps = 20e-6, 0.05
    r = solve(R_IN, R_OUT, h0, eps * h0, 0, K, F, nr=32, nth=32, nsteps=64,
              error_estimate=False, tol=1e-12)
    radii = r.rho[1:-1] * R_OUT
    i = int(np.argmin(np.abs(radii - 0.5 * (R_IN + R_OUT))))
    layer = R_OUT * math.sqrt(2 / r.sigma)
    assert min(radii[i] - R_IN, R_OUT - radii[i]) > 5 * layer
    kappa = K / radii[i]
    s = 12 * MU * OMEGA / (PA * h0**2 * kappa**2)
    strip = PA * h0 * kappa * eps**2 * s / (4 * (1 + s**2))
    assert r.local_shear_Pa[i] == pytest.approx(strip, rel=0.03)
    assert r.torque_Nm > 0  # the forward wave pushes the rotor toward +theta


def test_torque_scales_with_af2_minus_ab2_at_small_amplitude() -> None:
    h0, amp = 20e-6, 1e-6
    t1 = solve(R_IN, R_OUT, h0, amp, 0, K, F, **small()).torque_Nm
    for beta, phase in ((0.3, 0.0), (0.6, 1.0), (1.2, 2.5)):
        af, ab = amp * math.cos(beta), amp * math.sin(beta) * np.exp(1j * phase)
        t = solve(R_IN, R_OUT, h0, af, ab, K, F, **small()).torque_Nm
        assert t == pytest.approx(t1 * (abs(af) ** 2 - abs(ab) ** 2) / amp**2, abs=0.01 * t1)


def test_swap_reverses_torque_keeps_lift_and_standing_wave_has_no_torque() -> None:
    h0 = 20e-6
    fwd = solve(R_IN, R_OUT, h0, 6e-6, 2e-6j, K, F, **small(tol=1e-11))
    bwd = solve(R_IN, R_OUT, h0, 2e-6j, 6e-6, K, F, **small(tol=1e-11))
    assert bwd.torque_Nm == pytest.approx(-fwd.torque_Nm, rel=1e-8)
    assert bwd.lift_N == pytest.approx(fwd.lift_N, rel=1e-9)
    standing = solve(R_IN, R_OUT, h0, 4e-6, 4e-6, K, F, **small(tol=1e-11))
    assert abs(standing.torque_Nm) < 1e-8 * abs(fwd.torque_Nm)


def test_sector_and_full_annulus_agree() -> None:
    args = (R_IN, R_OUT, 40e-6, 8e-6, 3e-6 + 2e-6j, 3, F)
    sector = solve(*args, **small(nr=12, nth=8, nsteps=32, tol=1e-11))
    full = solve(*args, **small(nr=12, nth=8, nsteps=32, tol=1e-11), full_annulus=True)
    assert full.lift_N == pytest.approx(sector.lift_N, rel=1e-9)
    assert full.torque_Nm == pytest.approx(sector.torque_Nm, rel=1e-8)


def test_observed_order_of_accuracy_is_two_in_theta_and_time() -> None:
    args = (R_IN, R_OUT, 20e-6, 4e-6, 0, K, F)

    def torque(nth, nsteps):
        return solve(*args, nr=16, nth=nth, nsteps=nsteps, error_estimate=False).torque_Nm

    t8, t16, t32 = torque(8, 96), torque(16, 96), torque(32, 96)
    order_th = math.log2((t8 - t16) / (t16 - t32))
    assert 1.7 < order_th < 2.3
    s16, s32, s64 = torque(16, 16), torque(16, 32), torque(16, 64)
    order_t = math.log2((s16 - s32) / (s32 - s64))
    assert 1.7 < order_t < 2.3


def test_default_grid_error_estimate_within_one_percent() -> None:
    r = solve(R_IN, R_OUT, 20e-6, 2e-6, 0, K, F)
    assert r.converged
    assert 0 < r.error_estimate < 0.01
    assert r.mean_gauge_Pa == pytest.approx(r.lift_N / (math.pi * (R_OUT**2 - R_IN**2)))
    # independent of the estimate: a finer grid changes lift and torque by < 1 %
    fine = solve(R_IN, R_OUT, 20e-6, 2e-6, 0, K, F, nr=48, nth=48, nsteps=96,
                 error_estimate=False)
    assert r.lift_N == pytest.approx(fine.lift_N, rel=0.01)
    assert r.torque_Nm == pytest.approx(fine.torque_Nm, rel=0.01)


def test_tangential_velocity_term_small_amplitude() -> None:
    h0, eps, t = 20e-6, 0.05, 5e-3
    base = solve(R_IN, R_OUT, h0, eps * h0, 0, K, F, **small())
    with_t = solve(R_IN, R_OUT, h0, eps * h0, 0, K, F, **small(), tangential_velocity=True,
                   plate_thickness=t)
    expected = -MU * t * OMEGA * K * eps**2 * math.pi * (R_OUT**2 - R_IN**2) / 4
    assert with_t.torque_tangential_Nm == pytest.approx(expected, rel=0.01)
    assert with_t.torque_Nm == pytest.approx(base.torque_Nm + expected, rel=0.01)
    assert with_t.lift_N == base.lift_N


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("kwargs, name", [
    (dict(h0=2e-6), "gap closes"),
    (dict(af=1.5e-5, ab=0.6e-5), "gap closes"),
    (dict(h0=-1e-6), "h0"),
    (dict(h0=0.0), "h0"),
    (dict(mu=0.0), "mu"),
    (dict(pa=-5.0), "pa"),
    (dict(r_in=0.08), "r_in"),
    (dict(k=2.5), "k"),
    (dict(k=-1), "k"),
    (dict(freq=float("nan")), "freq"),
    (dict(af=float("inf")), "af"),
    (dict(ab=complex(0, float("nan"))), "ab"),
    (dict(nth=4), "nth"),
    (dict(nr=4), "nr"),
    (dict(nsteps=8), "nsteps"),
    (dict(nr=8, edge_fraction=0.0), "nr"),  # uniform: too coarse for the edge layers
    (dict(r_out=float("inf")), "r_out"),
])
def test_bad_input_is_refused_naming_the_parameter(kwargs, name) -> None:
    args = dict(r_in=R_IN, r_out=R_OUT, h0=20e-6, af=2e-6, ab=0.0, k=K, freq=F)
    args.update(kwargs)
    with pytest.raises(InputError) as info:
        solve(**args, error_estimate=False)
    assert name in str(info.value)
    assert info.value.exit_code == 2


def test_bad_radial_profile_is_refused() -> None:
    with pytest.raises(InputError, match="radial_profile"):
        solve(R_IN, R_OUT, 20e-6, 2e-6, 0, K, F, radial_profile=([0.06, 0.07], [1, 1]))
    with pytest.raises(InputError, match="gap closes"):
        solve(R_IN, R_OUT, 20e-6, 8e-6, 0, K, F,
              radial_profile=([R_IN, R_OUT], [1.0, 3.0]))


def test_non_convergence_is_an_error_with_diagnostics() -> None:
    with pytest.raises(SolverDidNotConverge) as info:
        solve(R_IN, R_OUT, 5e-6, 1e-6, 0, K, F, **small(nr=32), max_periods=3)
    err = info.value
    assert isinstance(err, LabctlError)
    assert err.diagnostics["periods"] == 3
    assert err.diagnostics["residual"] > err.diagnostics["tol"]
    assert len(err.diagnostics["residual_history"]) == 3
    assert err.diagnostics["grid"]["nr"] == 32


def test_kernel_reports_inner_failure() -> None:
    s = _setup(R_IN, R_OUT, 20e-6, 5e-6, 0, K, F, MU, PA, None)
    prob = _discrete(s, 16, 12, 48)
    for kernel in ("c", "numpy"):
        _, _, st = period_map(prob, np.ones(prob.shape), 1, 1e-14, 1, kernel=kernel)
        assert st["status"] == squeeze_ref.STATUS_INNER_NOT_CONVERGED
