"""Emulator physics against independent (analytic) values: ring, sensors, film, rotor, encoder."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from labctl.core.config import parse_bench
from labctl.core.errors import InputError
from labctl.core.waves import ActuatorModel, physical_modal_from_sensors, t_matrix, wave_amplitudes
from sim.film import film_coefficients, film_forces
from sim.plant import Plant, plant_params

BASE = """
[stator]
k = 11
n = 3
nominal_freq_Hz = 28000.0
[emulator]
seed = 7
[emulator.actuators]
gains = [1.0, 0.8, 0.6]
phase_lags_deg = [0.0, 10.0, -15.0]
"""
STATOR = dict(k=11, n=3, r_in_m=0.05, r_out_m=0.075, nominal_freq_Hz=28000.0)
# forward-wave phases for gains 1, 0.8, 0.6 at k = 11 (docs/paper.md, Figs. 8-9), lags undone
FORWARD = np.array([0.0, 1.462 * np.pi - math.radians(10.0), 0.629 * np.pi + math.radians(15.0)])


def params(**sections) -> dict:
    p = copy.deepcopy(parse_bench(BASE, "test").emulator.params)
    for sec, vals in sections.items():
        p[sec].update(vals)
    return p


def plant(**sections) -> Plant:
    return Plant(plant_params(params(**sections), STATOR))


def analytic_waves(prm, amps, phases, freq):
    """Steady-state (A_f, A_b) of the planted ring computed here from the model's definition:
    T-projection on the rotated doublet, per-mode receptance, rotation back."""
    act = ActuatorModel(prm.gains, prm.lags)
    p = act.applied(amps, phases)
    th = 2 * np.pi * np.arange(3) / 3
    kpsi = prm.k * prm.psi
    a = math.sqrt(2 / 3)
    q1 = a * np.sum(np.cos(prm.k * th - kpsi) * p)
    q2 = a * np.sum(np.sin(prm.k * th - kpsi) * p)
    w = 2 * np.pi * freq

    def rec(f):
        wj = 2 * np.pi * f
        return prm.modal_gain * 2 * prm.zeta * wj ** 2 / (wj ** 2 - w ** 2
                                                         + 2j * prm.zeta * wj * w)

    x1, x2 = rec(prm.f1) * q1, rec(prm.f2) * q2
    C = x1 * math.cos(kpsi) - x2 * math.sin(kpsi)
    S = x1 * math.sin(kpsi) + x2 * math.cos(kpsi)
    return wave_amplitudes(C, S)


# ------------------------------------------------------------------ ring and sensors

def test_steady_state_matches_the_modal_model_with_planted_gains_lags_split() -> None:
    p = plant()
    prm = p.prm
    amps = np.array([0.5, 0.5, 0.5])
    for freq in (28035.0, 28020.0):
        p.set_frequency(freq)
        p.set_inputs(amps * np.exp(-1j * FORWARD))
        p.advance(0.2)                       # 0.2 s = 25 modal time constants
        af, ab = p.waves()
        ef, eb = analytic_waves(prm, amps, FORWARD, freq)
        assert af == pytest.approx(ef, rel=1e-9) and ab == pytest.approx(eb, rel=1e-9)
    # at the working point the forward wave dominates, a few um at half scale
    assert 1e-6 < abs(af) < 3e-6


def test_plain_model_limit_is_minus_i_modal_gain_times_T_p() -> None:
    """psi = 0, no split, driven at resonance: (C, S) = -i g_m (T p)_{c,s} exactly."""
    p = plant(ring={"split_Hz": 0.0, "orientation_deg": 0.0})
    f0 = p.prm.f1
    p.set_frequency(f0)
    inp = np.array([0.3, 0.2 - 0.1j, -0.25j])
    p.set_inputs(inp)
    p.advance(0.3)
    applied = ActuatorModel(p.prm.gains, p.prm.lags).applied(np.abs(inp), -np.angle(inp))
    tp = t_matrix(3, 11) @ applied
    tr = p.truth()
    assert tr["C"] == pytest.approx(-1j * p.prm.modal_gain * tp[0], rel=1e-9)
    assert tr["S"] == pytest.approx(-1j * p.prm.modal_gain * tp[1], rel=1e-9)


@pytest.mark.parametrize("imperfect", [False, True])
def test_sensor_modal_coordinates_match_truth(imperfect: bool) -> None:
    """Eq. 26 rescaled to physical metres (docs/waves.md) gives the true A_f, A_b.

    Without contamination, gain error and noise: exact (the ring is settled, so the capture's
    window average equals the state). With the defaults (0.5 % contamination aliasing onto
    the opposite direction, 0.5 % rms sensor gain error, noise 2e-8 m/sqrt(N)): within 2 % of
    the wave amplitude |A_f| + |A_b|.
    """
    over = {} if imperfect else {"ring": {"contamination": [0.0, 0.0], "uniform_q": 1e5},
                                 "sensors": {"gain_error": 0.0, "noise_m": 0.0}}
    p = plant(**over)
    p.set_frequency(28035.0)
    for phases in (FORWARD, np.array([0.0, 2.0, 4.0]), np.array([0.0, 0.3, -0.4])):
        p.set_inputs(0.5 * np.exp(-1j * phases))
        p.advance(0.15)
        x = p.capture(1000)
        af, ab = p.waves()
        C, S, _ = physical_modal_from_sensors(x, 11)
        mf, mb = wave_amplitudes(C, S)
        scale = abs(af) + abs(ab)
        err = max(abs(mf - af), abs(mb - ab)) / scale
        if imperfect:
            assert err < 0.02
        else:
            # the uniform mode remains (it is outside the doublet: T removes it)
            assert err < 1e-7


def test_sensor_noise_statistics() -> None:
    """Capture noise is complex Gaussian with E|X_n|^2 = noise_m^2 / N (white noise)."""
    p = plant(sensors={"gain_error": 0.0, "noise_m": 1e-8})
    p.set_frequency(28035.0)          # drive off: only noise
    xs = np.array([p.capture(50) for _ in range(400)]).ravel()
    var = np.mean(np.abs(xs) ** 2)
    assert var == pytest.approx(1e-16 / 50, rel=0.1)        # 1200 samples: ~3 % sd
    assert abs(np.mean(xs.real ** 2) - np.mean(xs.imag ** 2)) < 0.15 * var


def test_ring_settles_with_the_modal_time_constant() -> None:
    """A step of drive at resonance: |X - X_ss| decays as exp(-zeta w t), tau = Q/(pi f)."""
    p = plant(ring={"split_Hz": 0.0, "contamination": [0.0, 0.0]},
              sensors={"gain_error": 0.0, "noise_m": 0.0})
    f0 = p.prm.f1
    p.set_frequency(f0)
    p.set_inputs(np.array([0.5, 0.0, 0.0]))      # one actuator: a standing wave
    n = 28                                       # 1 ms windows
    xs = np.array([p.capture(n)[0] for _ in range(40)])
    t_mid = (np.arange(40) + 0.5) * n / f0
    p.advance(0.5)
    x_ss = p.capture(n)[0]
    resid = np.abs(xs - x_ss) / abs(x_ss)
    slope = np.polyfit(t_mid, np.log(resid), 1)[0]
    tau = 700 / (math.pi * f0)                   # Q / (pi f) = 1 / (zeta w)
    assert -1 / slope == pytest.approx(tau, rel=0.01)


# ------------------------------------------------------------------ squeeze film

def test_film_torque_sign_and_standing_wave() -> None:
    lift_f, tq_f = film_forces(1e-6, 0.0, 30e-6, STATOR)
    lift_b, tq_b = film_forces(0.0, 1e-6, 30e-6, STATOR)
    lift_s, tq_s = film_forces(1e-6 / math.sqrt(2), 1e-6j / math.sqrt(2), 30e-6, STATOR)
    assert tq_f > 0 and tq_b == pytest.approx(-tq_f) and tq_s == pytest.approx(0, abs=1e-20)
    # the second-order film depends on |A_f|^2 + |A_b|^2 only; the solver's table (used in its
    # range) differs from that by the finite-amplitude terms, here 0.02 %
    assert lift_f > 0 and lift_b == pytest.approx(lift_f) and lift_s == pytest.approx(lift_f,
                                                                                      rel=2e-3)


def test_film_uses_the_solver_table_in_its_range_and_the_surrogate_outside() -> None:
    from sim.film import surrogate_forces
    from sim.table import default_table

    table = default_table()
    inside = film_forces(2e-6, 0.3e-6, 20e-6, STATOR)
    assert inside == pytest.approx(table.forces(2e-6, 0.3e-6, 20e-6), rel=1e-12)
    # the surrogate agrees with the solver to < 1 % at this amplitude
    assert inside == pytest.approx(surrogate_forces(2e-6, 0.3e-6, 20e-6, STATOR), rel=1e-2)
    outside = film_forces(2e-6, 0.0, 1e-3, STATOR)  # a 1 mm gap: beyond the table
    assert outside == pytest.approx(surrogate_forces(2e-6, 0.0, 1e-3, STATOR), rel=1e-12)
    other = dict(STATOR, r_in_m=0.04)  # another geometry: the table does not apply
    assert film_forces(2e-6, 0.0, 20e-6, other) == surrogate_forces(2e-6, 0.0, 20e-6, other)


def test_film_anchors_on_a_wide_annulus() -> None:
    """Edges negligible (annulus 200 mm wide, edge layers < 1 mm): the second-order film
    tends to the strip theory of docs/simulator.md, lift 1.25 p_a eps^2 s^2/(1+s^2), torque
    int tau r dA."""
    st = dict(k=2000, r_in_m=1.0, r_out_m=1.2, nominal_freq_Hz=28000.0)
    mu, pa, w = 1.81e-5, 101325.0, 2 * math.pi * 28000.0
    r = np.linspace(1.0, 1.2, 20001)
    for h in (5e-6, 20e-6):
        c_l, c_t = film_coefficients(h, st)
        kap = 2000 / r
        s = 12 * mu * w / (pa * h ** 2 * kap ** 2)
        lift = np.sum(np.diff(r) * 0.5 * ((1.25 * pa / h ** 2 * s ** 2 / (1 + s ** 2)
                                           * 2 * np.pi * r)[1:] + (1.25 * pa / h ** 2 * s ** 2
                                           / (1 + s ** 2) * 2 * np.pi * r)[:-1]))
        tau = pa * h * kap * s / (4 * (1 + s ** 2)) / h ** 2       # per |A|^2
        f = tau * r * 2 * np.pi * r
        torque = np.sum(np.diff(r) * 0.5 * (f[1:] + f[:-1]))
        assert c_l == pytest.approx(lift, rel=0.02)
        assert c_t == pytest.approx(torque, rel=0.05)


def test_film_infinite_squeeze_number_lift_limit() -> None:
    """Large-amplitude factor: at eps = 0.3 the interior gauge is the exact infinite-sigma
    travelling-wave value sqrt((1+1.5 eps^2)/(1-eps^2)) - 1 = 0.1168 p_a (docs/simulator.md)."""
    st = dict(k=2000, r_in_m=1.0, r_out_m=1.2, nominal_freq_Hz=28000.0)
    h = 2e-6                                         # s ~ 1e3
    area = math.pi * (1.2 ** 2 - 1.0 ** 2)
    lift, _ = film_forces(0.3 * h, 0.0, h, st)
    assert lift / area / 101325.0 == pytest.approx(0.1168, rel=0.01)


# ------------------------------------------------------------------ levitation and rotor

def speed_after(p: Plant, settle: float = 25.0, window: float = 5.0) -> float:
    p.advance(settle)
    c0 = p.encoder_counts()
    p.advance(window)
    return (p.encoder_counts() - c0) * 2 * math.pi / p.prm.cpr / window


@pytest.mark.parametrize("amp", [0.5, 0.3, -0.5])
def test_steady_speed_matches_eq29(amp: float) -> None:
    """The encoder's steady speed solves c0 sign(w) + c1 w + c2 sign(w) w^2 = M for the
    film torque M (Eq. 29 with the planted c0, c1, c2); a backward wave turns it back."""
    p = plant()
    p.set_frequency(28035.0)
    phases = FORWARD if amp > 0 else np.array([0.0, 0.538 * np.pi, 1.371 * np.pi])
    p.set_inputs(abs(amp) * np.exp(-1j * phases))
    w = speed_after(p)
    m = p.truth()["film_torque_Nm"]
    prm = p.prm
    sgn = math.copysign(1.0, m)
    # sign(w) c2 w^2 + c1 w + c0 sign(w) - M = 0
    pred = sgn * (-prm.c1 + math.sqrt(prm.c1 ** 2 + 4 * prm.c2 * (abs(m) - prm.c0))) / (2 * prm.c2)
    assert w == pytest.approx(pred, rel=0.01)
    assert math.copysign(1.0, w) == math.copysign(1.0, amp)
    assert not p.truth()["touched_down"]
    assert 20e-6 < p.gap < 200e-6


def test_dead_zone_below_breakaway_torque() -> None:
    """A torque between zero and the bearing's breakaway torque does not turn the rotor."""
    p = plant()
    p.set_frequency(28035.0)
    for scale in np.geomspace(0.005, 1.0, 120):  # torque steps of ~9 %: stops below stiction
        p.set_inputs(0.5 * scale * np.exp(-1j * FORWARD))
        p.advance(0.05)
        if p.truth()["film_torque_Nm"] > 0.8 * p.prm.stiction:
            break
    p.set_inputs(0.5 * scale * np.exp(-1j * FORWARD))
    c0 = p.encoder_counts()
    p.advance(3.0)
    assert 0 < p.truth()["film_torque_Nm"] < p.prm.stiction
    assert abs(p.encoder_counts() - c0) <= 2          # hub elastic twist only
    assert p.truth()["bearing_stuck"]


def test_touch_down_and_contact_friction_stop_the_rotor() -> None:
    p = plant()
    p.set_frequency(28035.0)
    p.set_inputs(0.5 * np.exp(-1j * FORWARD))
    p.advance(10.0)
    assert p.truth()["speed_rad_s"] > 0.3
    p.set_inputs(np.zeros(3))                      # outputs off: the wave rings down
    p.advance(0.5)
    tr = p.truth()
    assert tr["touched_down"] and tr["gap_m"] == pytest.approx(p.prm.touchdown_gap)
    assert tr["disk_speed_rad_s"] == 0.0           # held by the contact at once
    p.advance(10.0)                                # the hub rings down on its bearing
    assert p.truth()["hub_speed_rad_s"] == 0.0 and p.truth()["bearing_stuck"]


def linear_plant(damping: float) -> Plant:
    """Friction-free, levitation-independent rotor (torque injected directly)."""
    return plant(rotor={"c0_Nm": 0.0, "stiction_Nm": 0.0, "c1_Nms": 0.0, "c2_Nms2": 0.0},
                 torsion={"pole_damping": damping})


def test_torsional_free_vibration_frequency() -> None:
    """After an impulse the hub twist rings at the planted 3.7 Hz (damped: w_p sqrt(1-z^2))."""
    p = linear_plant(0.03)
    dt = 1e-3
    for _ in range(5):
        p._rotor(dt, 1e-4, 0.0)
    twist = []
    for _ in range(4000):
        p._rotor(dt, 0.0, 0.0)
        twist.append(p.th1 - p.th2)
    twist = np.array(twist)
    ups = np.flatnonzero((twist[:-1] < 0) & (twist[1:] >= 0))
    frac = -twist[ups] / (twist[ups + 1] - twist[ups])
    t = (ups + frac) * dt
    f = 1 / np.mean(np.diff(t))
    assert f == pytest.approx(3.7 * math.sqrt(1 - 0.03 ** 2), rel=0.002)


@pytest.mark.parametrize("zero_hz", [8.0, 3.3, 0.0])
def test_torsional_frequency_response_has_planted_poles_and_zeros(zero_hz: float) -> None:
    """theta_enc/M measured by sine dwell = (1/J)(w_p^2/w_z^2)(s^2 + 2 z_z w_z s + w_z^2) /
    (s^2 (s^2 + 2 z_p w_p s + w_p^2)) with the planted pole and zero frequencies (zeros
    above, below, or none: then (c_t s + k_t)/(s^2 J1 J2 (...)))."""
    p = plant(rotor={"c0_Nm": 0.0, "stiction_Nm": 0.0, "c1_Nms": 0.0, "c2_Nms2": 0.0},
              torsion={"pole_damping": 0.2, "zero_freq_Hz": zero_hz})
    prm = p.prm
    wp, zp = 2 * math.pi * prm.pole_freq, prm.pole_damping
    dt = 1e-3
    for f in (1.0, 3.7, 6.0, 15.0):
        w = 2 * math.pi * f
        th = []
        n = int(round(12.0 / dt))
        for i in range(n):
            p._rotor(dt, 1e-6 * math.sin(w * (i + 0.5) * dt), 0.0)   # ZOH: mid-step
            th.append(p.encoder_angle)
        t = np.arange(1, n + 1) * dt
        keep = t > 4.0                        # transients (e-fold 0.2 s) gone
        a = np.column_stack([np.ones(keep.sum()), t[keep], np.sin(w * t[keep]),
                             np.cos(w * t[keep])])
        coef = np.linalg.lstsq(a, np.array(th)[keep], rcond=None)[0]
        # theta = a sin + b cos = Re((b - i a) e^{iwt}), input sin = Re(-i e^{iwt})
        meas = (coef[2] + 1j * coef[3]) / 1e-6
        s = 1j * w
        if zero_hz:
            wz, zz = 2 * math.pi * zero_hz, prm.zero_damping
            g = (wp ** 2 / wz ** 2) * (s ** 2 + 2 * zz * wz * s + wz ** 2) / (
                prm.inertia * s ** 2 * (s ** 2 + 2 * zp * wp * s + wp ** 2))
        else:
            g = (prm.c_t * s + prm.k_t) / (s ** 2 * prm.j1 * prm.j2 * (
                s ** 2 + 2 * zp * wp * s + wp ** 2))
        # exact ZOH discretisation: only the hold's sinc (< 0.2 % at 15 Hz) remains
        assert abs(meas) == pytest.approx(abs(g), rel=0.003)
        assert abs(np.angle(meas / g)) < math.radians(0.2)


def test_zero_below_the_model_minimum_is_refused() -> None:
    with pytest.raises(InputError, match="zero_freq_Hz"):
        plant(torsion={"zero_freq_Hz": 1.0})
    with pytest.raises(InputError, match="stiction"):
        plant(rotor={"stiction_Nm": 1e-7})


def test_encoder_quantisation_is_2pi_over_16384() -> None:
    p = plant()
    q = 2 * math.pi / 16384
    for angle in (0.0, 0.5 * q, 0.999 * q, 1.001 * q, -0.5 * q, 7 * 2 * math.pi + 3.2 * q):
        p.th1 = p.th2 = angle
        assert p.encoder_counts() == math.floor(angle / q)
    assert p.prm.cpr == 16384


def test_ring_drift_moves_the_modal_frequencies() -> None:
    p = plant(ring={"drift_Hz_per_s": 0.5})
    p.set_frequency(28035.0)
    p.advance(4.0)
    f1, f2 = p.truth()["modal_freqs_hz"]
    assert f1 == pytest.approx(p.prm.f1 + 2.0) and f2 == pytest.approx(p.prm.f2 + 2.0)


@pytest.mark.parametrize("freq", [27_713.0, 28_000.0, 28_131.0, 28_455.5])
def test_film_table_blended_in_frequency_matches_an_exact_build(freq) -> None:
    """The plant's film table at any frequency is blended from node tables 1 % apart; it
    must agree with a table solved at that very frequency (levitated: 95 % of the P within
    3e-5 relative, all within 1e-3) where the table
    is smooth, and within the table's own step in P at the lift-off kink (which moves with
    frequency by less than one P step). Touched down, the film model itself steps by ~0.3 %
    in torque where the drive frequency crosses the solver table's (its lowest gap leaves
    the table and the surrogate takes over): there the blend may spread that step, 2e-3."""
    from sim.plant import FilmTable, film_table_at

    prm = plant().prm
    blended = film_table_at(prm, freq)
    exact = FilmTable.build(prm, freq)
    gap_e = np.asarray(exact.gap)
    down = gap_e <= prm.touchdown_gap * (1 + 1e-9)
    kink = np.flatnonzero(np.diff(down.astype(int)))
    smooth = np.ones(gap_e.size, bool)
    for i in kink:
        smooth[max(0, i - 3):i + 5] = False
    assert kink.size == 1 and smooth.sum() > 400
    for name in ("gap", "torque_per_p", "contact"):
        b, e = np.asarray(getattr(blended, name)), np.asarray(getattr(exact, name))
        scale = np.maximum(np.abs(e), 1e-9 * np.max(np.abs(e)))
        up = smooth & ~down
        rel = np.abs(b - e)[up] / scale[up]
        # 1e-6-1e-5 almost everywhere; up to 6e-4 at one P, where the film model steps (it
        # leaves the solver table's range at another P at each frequency)
        assert np.percentile(rel, 95) < 3e-5 and np.max(rel) < 1e-3, name
        assert np.max(np.abs(b - e)[smooth & down] / scale[smooth & down]) < 2e-3, name
        step = np.abs(np.diff(e))
        near = ~smooth
        local = np.maximum(np.r_[step, 0], np.r_[0, step])[near]
        assert np.all(np.abs(b - e)[near] <= local + 2e-3 * scale[near]), name
    # a blend is not a copy of a node: off a node the node's gap is much further off
    from sim.plant import FILM_NODE_STEP

    x = math.log(freq / prm.nominal_freq) / math.log1p(FILM_NODE_STEP)
    if abs(x - round(x)) > 0.1:
        node = FilmTable.build(prm, prm.nominal_freq * (1 + FILM_NODE_STEP) ** math.floor(x))
        err_b = np.median(np.abs(np.asarray(blended.gap) / gap_e - 1)[smooth & ~down])
        err_n = np.median(np.abs(np.asarray(node.gap) / gap_e - 1)[smooth & ~down])
        assert err_n > 10 * err_b


def test_film_table_roots_agree_with_a_fine_gap_grid() -> None:
    """The gap equilibrium, bracketed on 33 gaps and refined, is the one a 30x finer gap
    grid finds (1e-5 relative in gap and torque); the bracket alone is far coarser."""
    from sim.plant import FilmTable

    prm = plant().prm
    fine = FilmTable.build(prm, 28035.0, n_gaps=1000, refine=3)
    for kw, tol in ((dict(), 1e-5), (dict(refine=0), None)):
        t = FilmTable.build(prm, 28035.0, **kw)
        g_err = np.max(np.abs(np.asarray(t.gap) / np.asarray(fine.gap) - 1))
        tr = np.asarray(fine.torque_per_p)
        t_err = np.max(np.abs(np.asarray(t.torque_per_p) - tr) / np.abs(tr))
        if tol is None:
            assert g_err > 1e-3          # what the refinement buys
        else:
            assert g_err < tol and t_err < tol, (g_err, t_err)


# ------------------------------------------------------------------ rotor discretisation


# the plant steps by at most IDLE_DT = 5 ms; 0.05 s is ten times that
@pytest.mark.parametrize("dt", [1e-5, 1e-3, 5e-3, 0.05])
def test_rotor_discretisation_is_scipys_expm(dt: float) -> None:
    from scipy.linalg import expm

    from sim.plant import _ROTOR_CACHE, expm_small
    p = plant()
    _ROTOR_CACHE.clear()
    phi, gamma = p._rotor_matrices(dt)
    prm = p.prm
    m = np.zeros((6, 6))
    m[0, 1] = m[2, 3] = 1.0
    m[1, :4] = [-prm.k_t / prm.j1, -(prm.c_t + prm.c1) / prm.j1, prm.k_t / prm.j1,
                prm.c_t / prm.j1]
    m[3, :4] = [prm.k_t / prm.j2, prm.c_t / prm.j2, -prm.k_t / prm.j2, -prm.c_t / prm.j2]
    m[1, 4], m[3, 5] = 1.0 / prm.j1, 1.0 / prm.j2
    ref = expm(m * dt)
    assert np.allclose(np.reshape(phi, (4, 4)), ref[:4, :4], rtol=1e-12, atol=1e-14)
    assert np.allclose(np.reshape(gamma, (4, 2)), ref[:4, 4:], rtol=1e-12, atol=1e-14 * dt)
    # and on matrices of any scale, rotations included
    rng = np.random.default_rng(3)
    for scale in (1e-4, 1.0, 30.0):
        a = rng.normal(size=(5, 5)) * scale
        assert np.allclose(expm_small(a), expm(a), rtol=1e-11, atol=1e-13)
    w = 40.0
    assert np.allclose(expm_small(np.array([[0.0, w], [-w, 0.0]])),
                       [[math.cos(w), math.sin(w)], [-math.sin(w), math.cos(w)]], atol=1e-12)
