"""Controller design (procedures/tune.py): analytic PID, margins, the loop simulation."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from procedures.frf_fit import FrfModel
from procedures.tune import (
    PlantModel,
    TuneParams,
    _grid,
    design,
    frd_margins,
    grid_margins,
    loop_margins,
    loop_response,
    loop_ss,
    pid_for_crossover,
    plant_model,
    simulate_step,
)

TWO_PI = 2 * math.pi
MODEL = FrfModel(gain=1.1, pole_freq_hz=3.7, pole_damping=0.032, zero_freq_hz=8.0,
                 zero_damping=0.08, real_pole_rad_s=0.3, lag_rad_s=125.0)


def linear_plant(model: FrfModel = MODEL, *, coulomb: float = 0.0, cpr: int = 1 << 24
                 ) -> PlantModel:
    """No friction beyond ``coulomb``, A(u) = K u, drag pole as the model's."""
    return PlantModel(model, 0.0, 1e-4, (-1.0, 1.0), (-model.gain, model.gain),
                      model.real_pole_rad_s, 0.0, coulomb, coulomb, (0.0, 0.0), cpr)


def test_pd_for_a_double_integrator_matches_the_closed_form() -> None:
    # C G = (kp + i kd w) K / (-w^2) = exp(i(-pi + PM)): kp = w^2 cos PM / K, kd = w sin PM / K
    K, wc, pm = 2.0, 1.5, 55.0
    g = K / (1j * wc) ** 2
    kp, ki, kd = pid_for_crossover(g, wc, pm, d_filter=1e9)
    assert ki == 0
    assert kp == pytest.approx(wc**2 * math.cos(math.radians(pm)) / K, rel=1e-6)
    assert kd == pytest.approx(wc * math.sin(math.radians(pm)) / K, rel=1e-6)


@pytest.mark.parametrize("ratio", [None, 8.0])
def test_crossover_and_phase_margin_are_where_asked(ratio) -> None:
    wc, pm, wf = TWO_PI * 0.3, 60.0, TWO_PI * 1.8
    g = complex(MODEL.response(0.3)[()]) * np.exp(-0.5j * wc / 1000.0)
    kp, ki, kd = pid_for_crossover(g, wc, pm, d_filter=wf, integral_ratio=ratio)
    L = complex(loop_response(MODEL, kp, ki, kd, wf, 1000.0, [wc])[0])
    assert abs(L) == pytest.approx(1.0, rel=1e-9)
    assert math.degrees(np.angle(L)) + 180 == pytest.approx(pm, abs=1e-6)
    m = loop_margins(MODEL, kp, ki, kd, wf, 1000.0)          # python-control's margin
    assert m.phase_margin_deg == pytest.approx(pm, abs=0.05)
    assert m.gain_crossover_rad_s == pytest.approx(wc, rel=1e-3)
    assert m.stable


def test_grid_margins_agree_with_python_control_and_the_analytic_case() -> None:
    # L = k / (s (s + 1)(s + 2)): phase -180 at w = sqrt(2), gain margin 6/k
    w = np.logspace(-2, 2, 3000)
    for k in (1.0, 3.0):
        h = k / (1j * w * (1j * w + 1) * (1j * w + 2))
        gm, pm, wpc, wgc = grid_margins(h, w)
        assert gm == pytest.approx(6 / k, rel=1e-4)
        assert wpc == pytest.approx(math.sqrt(2), rel=1e-4)
    kp, ki, kd = 0.75, 0.0, 0.78
    fast = loop_margins(MODEL, kp, ki, kd, TWO_PI * 1.8, 1000.0, fast=True)
    slow = loop_margins(MODEL, kp, ki, kd, TWO_PI * 1.8, 1000.0)
    assert fast.gain_margin_db == pytest.approx(slow.gain_margin_db, abs=0.1)
    assert fast.phase_margin_deg == pytest.approx(slow.phase_margin_deg, abs=0.1)


def _python_control_loop(control, model: FrfModel, kp: float, ki: float, kd: float,
                         wf: float, rate_hz: float):
    """The open loop as python-control builds it (what loop_ss replaced)."""
    def tf(num, den):
        return control.ss(control.tf(list(num), list(den)))

    if ki > 0:
        sys = tf([kp / wf + kd, kp + ki / wf, ki], [1.0 / wf, 1.0, 0.0])
    else:
        sys = tf([kp / wf + kd, kp], [1.0 / wf, 1.0])
    wp, wz = TWO_PI * model.pole_freq_hz, TWO_PI * model.zero_freq_hz
    for num, den in (([model.gain], [1.0, 0.0]), ([1.0], [1.0, model.real_pole_rad_s]),
                     ([wp * wp / (wz * wz), 2 * model.zero_damping * wz * wp * wp / (wz * wz),
                       wp * wp], [1.0, 2 * model.pole_damping * wp, wp * wp]),
                     ([model.lag_rad_s], [1.0, model.lag_rad_s]),
                     control.pade(0.5 / rate_hz + model.delay_s, 1)):
        sys = control.series(sys, tf(num, den))
    return sys


@pytest.mark.parametrize(("wc_hz", "ratio", "res_scale", "gain_scale"), [
    (0.1, None, 1.0, 1.0), (0.3, 8.0, 1.0, 1.0), (0.6, None, 0.8, 2.0), (0.45, 8.0, 1.2, 0.5),
    (1.5, None, 1.0, 1.0), (1.2, 8.0, 0.8, 1.0), (0.03, 8.0, 1.0, 3.0)])
def test_margins_and_poles_are_python_controls(wc_hz, ratio, res_scale, gain_scale) -> None:
    # frd_margins and loop_ss replace python-control's margin(frd(h, w)) and its state
    # space (its import costs ~1 s of every labctl tune): the same numbers, stable or not
    control = pytest.importorskip("control")
    model = replace(MODEL, pole_freq_hz=MODEL.pole_freq_hz * res_scale,
                    zero_freq_hz=MODEL.zero_freq_hz * res_scale, gain=MODEL.gain * gain_scale,
                    delay_s=0.002)
    wc, wf = TWO_PI * wc_hz, TWO_PI * wc_hz * 6
    g = complex(MODEL.response(wc_hz)[()]) * np.exp(-0.5j * wc / 1000.0)
    kp, ki, kd = pid_for_crossover(g, wc, 60.0, d_filter=wf, integral_ratio=ratio)
    w = _grid()
    w = w[w < math.pi * 1000.0]
    h = loop_response(model, kp, ki, kd, wf, 1000.0, w)
    np.testing.assert_array_equal(np.asarray(frd_margins(h, w)),
                                  np.asarray(control.margin(control.frd(h, w)), float))
    # closed-loop poles: the same set, whatever the realisation
    ref = _python_control_loop(control, model, kp, ki, kd, wf, 1000.0)
    want = np.sort_complex(np.linalg.eigvals(control.feedback(ref, 1).A))
    got = np.sort_complex(loop_ss(model, kp, ki, kd, wf, 1000.0).closed_loop_poles())
    np.testing.assert_allclose(got, want, rtol=1e-7, atol=1e-9)
    assert bool(np.all(got.real < 0)) == bool(np.all(want.real < 0))


def test_too_high_a_crossover_is_unstable_at_the_resonance() -> None:
    wc = TWO_PI * 1.5                      # a crossover at 40 % of the torsional pole
    wf = 6 * wc
    g = complex(MODEL.response(1.5)[()])
    kp, ki, kd = pid_for_crossover(g, wc, 60.0, d_filter=wf)
    m = loop_margins(MODEL, kp, ki, kd, wf, 1000.0)
    assert not m.stable and m.gain_margin_db < 0


def test_simulation_matches_python_control_for_a_small_linear_step() -> None:
    control = pytest.importorskip("control")
    pm = linear_plant()
    kp, kd, wf = 0.75, 0.78, TWO_PI * 1.8
    loop = {"kp": kp, "ki": 0.0, "kd": kd, "d_filter_hz": wf / TWO_PI, "u_min": -1.0,
            "u_max": 1.0}
    step = 0.2                             # small: |u| stays below the limits
    p = simulate_step(pm, loop, step, pre_s=0.0, hold_s=8.0)
    assert np.max(np.abs(p.u)) < 1.0
    s = control.tf("s")
    g = MODEL.transfer_function()
    c_meas = kp + kd * s / (1 + s / wf)    # derivative on the measurement, P on the error
    closed = control.minreal(kp * g / (1 + c_meas * g), verbose=False)   # y/r
    y = control.forced_response(closed, T=p.t, U=np.full(p.t.size, step)).outputs
    # the device's hold adds half a tick of delay and the encoder a count of quantisation
    assert np.max(np.abs(p.theta - y)) < 0.01 * step


def test_coulomb_friction_leaves_the_error_the_torque_balance_allows() -> None:
    # PD, Coulomb friction c0/J = A(u_c): the rotor sticks once K kp |e| < c0/J
    coulomb = 0.1
    pm = linear_plant(coulomb=coulomb, cpr=16384)
    loop = {"kp": 0.5, "ki": 0.0, "kd": 0.6, "d_filter_hz": 1.5}
    p = simulate_step(pm, loop, math.pi / 2, hold_s=15.0)
    bound = coulomb / (MODEL.gain * 0.5)
    assert 0 < abs(p.metrics.steady_state_error_rad) <= bound * 1.01
    # dead-zone inversion by the Coulomb u removes most of it
    comp = simulate_step(pm, {**loop, "deadzone": coulomb / MODEL.gain * 1.3,
                              "dz_band": 0.5 * 2 * math.pi / 16384}, math.pi / 2, hold_s=15.0)
    assert abs(comp.metrics.steady_state_error_rad) < 0.25 * abs(p.metrics.steady_state_error_rad)


def test_plant_model_from_entries_ties_inertia_and_torque_curve() -> None:
    K, a, w0 = 1.1, 0.3, 2.5
    c0, c1, c2 = 3e-6, 1.5e-5, 5e-6
    J = (c1 + 2 * c2 * w0) / a
    plant = {"params": {**MODEL.as_dict(), "gain": K, "real_pole_rad_s": a},
             "bias_speed_rad_s": w0, "u0": 0.5}
    friction = {"c0": c0, "c1": c1, "c2": c2, "dead_zone_u": [-0.05, 0.05]}
    u = np.linspace(-1, 1, 21)
    # a rotor whose steady speed is linear in u outside the dead zone
    speed = np.where(np.abs(u) > 0.06, np.sign(u) * (np.abs(u) - 0.05) * 3.0, 0.0)
    pm = plant_model(plant, friction, {"u": u, "speed": speed})
    assert pm.inertia == pytest.approx(J)
    assert pm.coulomb == pytest.approx(c0 / J)
    w = 0.45 * 3.0
    assert pm.accel_at(0.5) == pytest.approx((c0 + c1 * w + c2 * w * w) / J, rel=1e-9)
    assert pm.accel_at(0.0) == 0.0
    assert 0 < pm.coulomb_u() < 0.1
    bare = plant_model(plant, None)
    assert bare.coulomb == 0 and "no friction" in bare.notes[0]


def test_design_meets_margins_and_prefers_the_settled_response() -> None:
    pm = linear_plant(coulomb=0.03, cpr=16384)
    d = design(pm, TuneParams(hold_s=10.0, crossover_grid=(0.05, 0.065, 0.08)))
    c = d.chosen
    assert c.robust_stable and c.worst_gain_margin_db >= 6.0
    assert c.prediction is not None and math.isfinite(c.prediction.metrics.settling_time_s)
    entry = d.controller_entry()
    assert {"kp", "ki", "kd", "d_filter_hz", "deadzone", "dz_band", "antiwindup"} <= set(entry)


def test_the_friction_check_runs_where_it_can_change_the_choice() -> None:
    # every candidate checked (the exhaustive ranking) picks the same design as the check of
    # only those missing the fewest targets nominally
    from procedures.tune import score, simulate_step
    pm = linear_plant(coulomb=0.03, cpr=16384)
    params = TuneParams(hold_s=4.0, crossover_grid=(0.05, 0.08, 0.13))
    d = design(pm, params)
    usable = [c for c in d.candidates if c.prediction is not None]
    fewest = min(score(c.prediction.metrics, params)[0] for c in usable)
    assert any(score(c.prediction.metrics, params)[0] > fewest for c in usable)
    for c in usable:
        checked = c.friction_check is not None
        assert checked == (score(c.prediction.metrics, params)[0] == fewest)
        if not checked:
            c.friction_check = simulate_step(pm.scaled(friction=params.friction_check), c.loop,
                                             params.step_rad, pre_s=params.pre_s,
                                             hold_s=params.hold_s).metrics
    best = min(usable, key=lambda c: c.rank(params))
    assert (best.compensation, best.crossover_hz) == (d.chosen.compensation,
                                                      d.chosen.crossover_hz)


def test_margin_sigma_agrees_with_linear_propagation_and_vanishes_without_sigma() -> None:
    """Monte Carlo margins' spread against first-order propagation by finite differences
    (an independent method), for small uncertainties where both must agree."""
    from dataclasses import replace

    from procedures.tune import margin_sigma

    pm = linear_plant(coulomb=0.03, cpr=16384)
    c = design(pm, TuneParams(hold_s=10.0, crossover_grid=(0.05, 0.065, 0.08))).chosen
    loop = c.loop
    sigma = {"gain": 0.011, "pole_freq_hz": 0.004, "pole_damping": 0.0006,
             "zero_freq_hz": 0.05, "zero_damping": 0.003}
    gm_s, pm_s = margin_sigma(pm, loop, sigma, 1000.0, samples=400)
    w = np.logspace(math.log10(1e-3 * TWO_PI), math.log10(TWO_PI * 500.0), 800)
    w = w[w < math.pi * 1000.0]
    wf = TWO_PI * loop["d_filter_hz"]
    base = pm.design_model()

    def margins(m):
        gm, pm_deg, _, _ = grid_margins(
            loop_response(m, loop["kp"], loop["ki"], loop["kd"], wf, 1000.0, w), w)
        return 20 * math.log10(gm), pm_deg

    g0, p0 = margins(base)
    var_g = var_p = 0.0
    for k, s in sigma.items():
        h = 1e-3 * s
        g1, p1 = margins(replace(base, **{k: getattr(base, k) + h}))
        var_g += ((g1 - g0) / h * s) ** 2
        var_p += ((p1 - p0) / h * s) ** 2
    assert gm_s == pytest.approx(math.sqrt(var_g), rel=0.2)
    assert pm_s == pytest.approx(math.sqrt(var_p), rel=0.2)
    assert gm_s > 0 and pm_s > 0
    assert all(math.isnan(v) for v in margin_sigma(pm, loop, {}, 1000.0))
    # an unidentified field (a lag at the fit's bound, sigma 1e4 times its value) is drawn
    # within a factor e per sigma: finite margins, no overflow
    wild = {**sigma, "lag_rad_s": 1e4 * MODEL.lag_rad_s}
    assert all(math.isfinite(v) for v in margin_sigma(pm, loop, wild, 1000.0))
    # ... and an unidentified delay (sigma 3 s, seen on the bench) within the fit's bound
    gm_w, pm_w = margin_sigma(pm, loop, {**sigma, "delay_s": 3.0}, 1000.0, delay_max_s=1 / 30)
    assert pm_w < 5.0 and gm_w < 3.0
    assert margin_sigma(pm, loop, sigma, 1000.0) == margin_sigma(pm, loop, sigma, 1000.0)


def test_the_rest_shortcut_gives_the_tick_by_tick_prediction_bit_for_bit(monkeypatch) -> None:
    # every compensation, nominal and with the friction doubled (nudges that break the rotor
    # away): the law run ahead on a held count is kept only where the plant provably stays
    # put, so the prediction is the tick-by-tick one exactly; both ends of the shortcut (held
    # to the end, given up and rolled back) must occur for the comparison to mean something
    import procedures.tune as tune

    outcomes: list[str] = []
    run_ahead = tune._rest_ahead

    def spy(law, *args):
        out = run_ahead(law, *args)
        outcomes.append("held" if out[0] else "rolled back" if out[2] is not law else "no")
        return out

    monkeypatch.setattr(tune, "_rest_ahead", spy)
    pm = linear_plant(coulomb=0.03, cpr=16384)
    params = TuneParams(hold_s=8.0, crossover_grid=(0.05, 0.08, 0.13))
    d = design(pm, params)
    loops = [c.loop for c in d.candidates if c.prediction is not None]
    assert {c.compensation for c in d.candidates if c.prediction is not None} == {
        "none", "deadzone", "integral"}
    for plant in (pm, pm.scaled(friction=2.0)):
        for loop in loops:
            fast = simulate_step(plant, loop, params.step_rad, hold_s=params.hold_s)
            slow = simulate_step(plant, loop, params.step_rad, hold_s=params.hold_s,
                                 rest_shortcut=False)
            for name in ("t", "ref", "theta", "u"):
                np.testing.assert_array_equal(getattr(fast, name), getattr(slow, name))
            assert fast.metrics == slow.metrics
    assert {"held", "rolled back"} <= set(outcomes)
