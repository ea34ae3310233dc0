"""``labctl sweep``: the Eq. 29 fits, the dead zone, the steady-state criterion, and the sweep
on the emulator (two planted friction sets recovered from the bench's own measurements).

The procedure sees a Bench through the drivers; only the tests read ``handle.truth()``.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np
import pytest

from drivers.encoder import EncoderLog
from labctl.core.errors import InputError
from labctl.core.store.reader import open_run
from labctl.core.store.writer import RunStore
from labctl.core.wavemap import EQ27
from procedures.friction import (
    dead_zone,
    drag_only,
    fit_physical,
    fit_proxy,
    fit_sweep,
    levitation_torque,
)
from procedures.sweep import SweepParams, remaining, resume_state, sweep, wait_steady

from .test_calibrate import emulated

# --------------------------------------------------------------------------------------------
# fits on synthetic data (independent truth)
# --------------------------------------------------------------------------------------------


def test_proxy_fit_recovers_coefficients_and_honest_sigmas() -> None:
    rng = np.random.default_rng(1)
    alpha = (0.12, 0.3, 0.05)
    w = np.linspace(0.3, 2.5, 12)
    noise = 0.004
    fits = []
    for _ in range(300):
        s = alpha[0] + alpha[1] * w + alpha[2] * w * w + noise * rng.standard_normal(w.size)
        # points of the other direction and stopped ones are ignored by the sign selection
        fits.append(fit_proxy(np.r_[w, -w, 0.0], np.r_[s, -s, 0.0], +1))
    coef = np.array([f.alpha for f in fits])
    sig = np.array([f.sigma for f in fits])
    assert np.allclose(coef.mean(axis=0), alpha, atol=3 * coef.std(axis=0).max())
    # the reported sigma (from the residual scatter) matches the scatter of the estimates
    assert np.allclose(sig.mean(axis=0) / coef.std(axis=0), 1.0, atol=0.15)
    assert all(f.n == 12 for f in fits)
    neg = fit_proxy(-w, -(alpha[0] + alpha[1] * w + alpha[2] * w * w), -1)
    assert np.allclose(neg.alpha, (-alpha[0], alpha[1], alpha[2]), rtol=1e-9)
    # drag-only curve: the quadratic term alone, odd in w
    assert drag_only(neg, np.array([-2.0, 2.0])) == pytest.approx([-0.2, 0.2])
    with pytest.raises(InputError, match="need >= 3"):
        fit_proxy(w[:2], w[:2], +1)


def test_physical_fit_is_exact_without_noise_and_inverts() -> None:
    c0, c1, c2 = 2e-6, 4e-6, 6e-6
    w = np.r_[-np.linspace(0.2, 1.5, 7), np.linspace(0.15, 1.4, 6)]
    m = c0 * np.sign(w) + c1 * w + c2 * np.sign(w) * w * w
    f = fit_physical(w, m)
    assert (f.c0, f.c1, f.c2) == pytest.approx((c0, c1, c2), rel=1e-9)
    assert f.n == 13 and f.rms_nm < 1e-18
    # the steady speed the fit predicts for a torque inverts Eq. 29; no rotation below c0
    assert f.speed(m) == pytest.approx(w, rel=1e-9)
    assert f.speed(np.array([0.5 * c0, -0.9 * c0])) == pytest.approx([0.0, 0.0])
    plus = fit_physical(w, m, direction=+1)
    assert plus.n == 6 and plus.c1 == pytest.approx(c1, rel=1e-9)


def test_levitation_gap_and_torque_against_an_analytic_film() -> None:
    # toy film: lift = K P / h^2, torque = T D / h  ->  h = sqrt(K P / (m g))
    K, T, mass, g = 5.0e3, 3.0e2, 0.03, 9.80665

    def film(af, ab, h):
        pa, pb = np.abs(af) ** 2, np.abs(ab) ** 2
        return K * (pa + pb) / h ** 2, T * (pa - pb) / h

    af = np.array([1.0e-6, 0.8e-6, 1e-9, 0.0])
    ab = np.array([0.1e-6, 0.5e-6, 0.0, 0.0])
    lev = levitation_torque(film, af * np.exp(0.3j), ab, mass)
    p = af ** 2 + ab ** 2
    h = np.sqrt(K * p / (mass * g))
    assert lev.gap_m[:2] == pytest.approx(h[:2], rel=1e-9)
    assert lev.torque_nm[:2] == pytest.approx(T * (af[:2] ** 2 - ab[:2] ** 2) / h[:2],
                                              rel=1e-9)
    # a 1 nm wave cannot lift 30 g above 0.5 um: touched down, no torque; no wave: touched
    assert list(lev.touched) == [False, False, True, True]
    assert np.isnan(lev.torque_nm[2:]).all()
    with pytest.raises(InputError, match="mass"):
        levitation_torque(film, af, ab, 0.0)


def test_dead_zone_limits_and_hysteresis_by_pass() -> None:
    u = np.linspace(-1, 1, 11)                 # step 0.2
    # pass 0 (up): stopped at -0.2..+0.2; pass 1 (down): stopped only at 0
    w0 = np.where(np.abs(u) <= 0.21, 0.0, u)
    w1 = np.where(np.abs(u) <= 0.01, 0.0, u)
    dz = dead_zone(np.r_[u, u[::-1]], np.r_[w0, w1[::-1]], 0.01,
                   passes=np.r_[np.zeros(11), np.ones(11)])
    assert dz.u == pytest.approx((-0.3, 0.3))        # the widest (from rest), midpoints
    assert dz.stopped_u == pytest.approx((-0.2, 0.2))
    assert dz.resolution == pytest.approx(0.1)
    assert dz.by_pass[0]["u"] == pytest.approx([-0.3, 0.3])
    assert dz.by_pass[1]["u"] == pytest.approx([-0.1, 0.1])
    # a stopped point away from the centre (a stall) does not move the dead zone
    w2 = w0.copy()
    w2[-1] = 0.0
    assert dead_zone(u, w2, 0.01).u == pytest.approx((-0.3, 0.3))
    assert dead_zone(u, u + 0.5, 0.01).u is None


def test_params_refuse_bad_values_and_schedule_orders() -> None:
    for kw, text in (({"u_min": -1.2}, r"outside \[-1, 1\]"), ({"u_max": 1.01}, "outside"),
                     ({"u_min": 0.5, "u_max": 0.2}, "below"), ({"points": 1}, "points"),
                     ({"order": "sideways"}, "order"), ({"window_s": 0.05}, "samples"),
                     ({"timeout_s": 1.0}, "two windows")):
        with pytest.raises(InputError, match=text):
            SweepParams(**kw).validate()
    p = SweepParams(points=5, up_down=True)
    assert [u for _, u in p.schedule()] == pytest.approx([-1, -0.5, 0, 0.5, 1, 0.5, 0, -0.5,
                                                          -1])
    assert [k for k, _ in p.schedule()] == [0] * 5 + [1] * 4
    down = SweepParams(points=3, order="down").schedule()
    assert [u for _, u in down] == [1.0, 0.0, -1.0]
    r1 = SweepParams(points=9, order="random", seed=4).schedule()
    assert r1 == SweepParams(points=9, order="random", seed=4).schedule()
    assert sorted(u for _, u in r1) == pytest.approx(list(np.linspace(-1, 1, 9)))
    assert SweepParams.from_dict({**p.as_dict(), "extra": 1}) == p


# --------------------------------------------------------------------------------------------
# the steady-state criterion on a fake encoder (exponential approach, known answer)
# --------------------------------------------------------------------------------------------


class _FakeEncoder:
    """Rotor speed w(t) = w_inf + (w0 - w_inf) exp(-t / tau), sampled like the device."""

    cpr = 1 << 20

    def __init__(self, w0: float, w_inf: float, tau: float) -> None:
        self.w0, self.w_inf, self.tau, self.t = w0, w_inf, tau, 0.0
        self.captures = 0

    def theta(self, t: np.ndarray) -> np.ndarray:
        d = self.w0 - self.w_inf
        return self.w_inf * t + d * self.tau * (1 - np.exp(-t / self.tau))

    def capture(self, rate: float, duration: float) -> EncoderLog:
        n = int(round(rate * duration))
        t = self.t + np.arange(n) / rate
        self.t += duration
        self.captures += 1
        counts = np.floor(self.theta(t) * self.cpr / (2 * math.pi)).astype(np.int64)
        return EncoderLog(t, counts, self.cpr)


class _FakeBench:
    def __init__(self, enc: _FakeEncoder) -> None:
        self.encoder = enc

    def check(self) -> None:
        pass


def test_remaining_is_exact_for_a_geometric_approach() -> None:
    r, w_inf = 0.6, 2.0
    speeds = [w_inf - 1.0 * r ** k for k in range(5)]
    assert remaining(speeds) == pytest.approx(w_inf - speeds[-1], rel=1e-12)
    assert remaining(speeds[:1]) == math.inf
    assert remaining([1.0, 1.1]) == pytest.approx(0.1)     # one change: r = 1/2 assumed


def test_wait_steady_stops_within_tolerance_and_times_out() -> None:
    params = SweepParams(window_s=0.5, rate_hz=400.0, drift_abs_rad_s=1e-3, drift_rel=0.0,
                         timeout_s=30.0)
    enc = _FakeEncoder(0.0, 1.5, tau=1.2)
    seen: list[int] = []
    st = wait_steady(_FakeBench(enc), params, record=lambda i, log: seen.append(i))
    assert st.steady
    assert abs(st.speed - 1.5) <= 1.2e-3           # what is left is within the tolerance
    assert seen == list(range(st.windows))
    assert st.settle_time == pytest.approx(0.5 * st.windows)
    # a very slow approach: gives up at the timeout, flagged, after timeout / window windows
    slow = _FakeEncoder(0.0, 1.5, tau=500.0)
    st2 = wait_steady(_FakeBench(slow), SweepParams(window_s=0.5, rate_hz=400.0,
                                                    timeout_s=3.0), None)
    assert not st2.steady and st2.windows == 6 and st2.settle_time == pytest.approx(3.0)
    # already steady (the dead zone): two windows
    still = _FakeEncoder(0.0, 0.0, tau=1.0)
    st3 = wait_steady(_FakeBench(still), params)
    assert st3.steady and st3.windows == 2 and st3.speed == 0.0


# --------------------------------------------------------------------------------------------
# the emulator: recover planted friction sets
# --------------------------------------------------------------------------------------------

BENCH = """
[rotor]
mass_kg = {mass}
[emulator]
seed = {seed}
[emulator.rotor]
mass_kg = {mass}
inertia_kg_m2 = {J}
c0_Nm = {c0}
stiction_Nm = {stiction}
c1_Nms = {c1}
c2_Nms2 = {c2}
[emulator.ring]
# the weaker ring these sets were designed for (3 x less torque than the default): speeds stay
# where the short test grids resolve the dead zone and the Coulomb term
modal_gain_m = 3.3e-6
"""

SETS = {
    # strong aerodynamic drag; default ring imperfections (split, contamination, sensor gains)
    "A": dict(seed=3, mass=0.03, J=8e-6, c0=2e-6, stiction=4e-6, c1=4e-6, c2=6e-6),
    # viscous drag dominates, lighter rotor (larger gap), an up-and-down sweep
    "B": dict(seed=4, mass=0.022, J=1e-5, c0=2.5e-6, stiction=3.5e-6, c1=8e-6, c2=2e-6),
}


def _film(bench, freq_hz: float):
    from sim.film import film_forces  # the CLI layer's job; the test stands in for it

    return functools.partial(film_forces, stator=dict(bench.config.stator), freq_hz=freq_hz)


def _calibrated(bench, out: Path, freq: float) -> None:
    from drivers.fpga import ControlPath
    from procedures.calibrate import CalibrateParams, calibrate

    run = RunStore(out).create("calibrate", params={}, bench={}, bench_id=bench.bench_id)
    with run:
        res = calibrate(bench, run, CalibrateParams(freq_hz=freq, settle_s=0.05,
                                                    verify_points=3))
    bench.fpga.load_path(ControlPath(-1.0, 1.0, res.amplitudes, res.path_phases))


@pytest.mark.parametrize("name", sorted(SETS))
def test_planted_friction_recovered_within_10_percent(name: str, tmp_path: Path) -> None:
    s = SETS[name]
    freq = 28035.0    # the default ring's doublet centre
    with emulated(BENCH.format(**s), tmp_path) as (bench, handle):
        truth = handle.truth()["params"]
        assert (truth["c0"], truth["c1"], truth["c2"]) == (s["c0"], s["c1"], s["c2"])
        _calibrated(bench, tmp_path, freq)
        params = SweepParams(points=15 if name == "A" else 11, up_down=name == "B",
                             freq_hz=freq, window_s=0.5)
        run = RunStore(tmp_path).create("sweep", params=params.as_dict(), bench={},
                                        bench_id=bench.bench_id)
        with run:
            data = sweep(bench, run, params)
        assert not bench.fpga.status().outputs_enabled          # left safe
    res = fit_sweep(data, params.stop_speed_rad_s, film=_film(bench, freq), mass_kg=s["mass"])
    f = res.physical
    for got, sig, want in ((f.c0, f.sigma[0], s["c0"]), (f.c1, f.sigma[1], s["c1"]),
                           (f.c2, f.sigma[2], s["c2"])):
        assert abs(got / want - 1) < 0.10, (name, got, want, res.summary())
        assert 0 < sig < 0.1 * want
    assert data["steady"].all()
    # the dead zone holds u = 0; its stopped points have less film torque than the breakaway,
    # its rotating points more than the Coulomb friction (the physics, whatever the grid)
    assert res.dead_zone.u[0] < 0 < res.dead_zone.u[1]
    m = res.levitation.torque_nm
    stopped = np.abs(data["speed"]) <= params.stop_speed_rad_s
    assert stopped.any() and (np.abs(m[stopped]) <= 1.05 * s["stiction"]).all()
    assert (np.abs(m[~stopped]) >= 0.95 * s["c0"]).all()
    # proxy fit per direction, physical (issue 15), with uncertainties except at a bound;
    # the unconstrained one alongside, flagged where it is unphysical
    for d in (1, -1):
        p, u = res.proxy[d], res.proxy_unconstrained[d]
        assert p is not None and p.n >= 4 and p.constrained
        bound = [n in p.at_bound for n in ("alpha0", "alpha1", "alpha2")]
        assert list(np.isnan(p.sigma)) == bound and not bound[2]   # the drag is determined
        assert d * p.alpha[0] >= 0 and p.alpha[1] >= 0 and p.alpha[2] > 0
        assert u is not None and not u.constrained and bool(p.at_bound) == bool(u.unphysical)
    if name == "B":
        assert [z["pass"] for z in res.dead_zone.by_pass] == [0, 1]
    rec = open_run(run.path)
    assert rec.status == "success" and rec.points("points") == len(params.schedule())
    enc = rec.data("encoder")
    assert set(np.unique(enc["point"])) == set(range(len(params.schedule())))
    assert np.all(np.diff(enc["t"][enc["point"] == 0]) > 0)


def test_interrupted_sweep_resumes_from_its_last_point(tmp_path: Path) -> None:
    s = SETS["A"]
    params = SweepParams(points=9, freq_hz=28000.0, window_s=0.5)
    sched = params.schedule()
    k = 4
    with emulated(BENCH.format(**s), tmp_path) as (bench, _handle):
        bench.fpga.load_calibration({"line": {"s2": EQ27.s2, "c2": EQ27.c2, "s3": EQ27.s3,
                                              "c3": EQ27.c3}})
        store = RunStore(tmp_path)
        first = store.create("sweep", params=params.as_dict(), bench={},
                             bench_id=bench.bench_id)
        done: list[str] = []

        def stop_after_k(msg: str) -> None:
            done.append(msg)
            if len(done) == k:
                raise KeyboardInterrupt

        with pytest.raises(KeyboardInterrupt), first:
            sweep(bench, first, params, progress=stop_after_k)
        assert not bench.fpga.status().outputs_enabled          # outputs off at once
        rec = open_run(first.path)
        assert rec.status == "aborted" and rec.points("points") == k
        got_params, completed = resume_state(rec, bench.bench_id)
        assert got_params == params and len(completed["u"]) == k
        second = store.create("sweep", params=params.as_dict(), bench={},
                              bench_id=bench.bench_id)
        with second:
            second.link("resumed_from", first.path)
            data = sweep(bench, second, got_params, completed=completed)
    assert list(data["index"]) == list(range(len(sched)))
    assert data["u"] == pytest.approx([u for _, u in sched])
    assert list(data["resumed"]) == [True] * k + [False] * (len(sched) - k)
    assert data["speed"][:k] == pytest.approx(completed["speed"])
    rec2 = open_run(second.path)
    assert rec2.status == "success" and rec2.points("points") == len(sched)
    # the warm-up at the last completed point is logged as point -1, then the new points
    assert set(np.unique(rec2.data("encoder")["point"])) == {-1, *range(k, len(sched))}
    # a finished sweep, or another bench, cannot be resumed
    with pytest.raises(InputError, match="finished"):
        resume_state(rec2)
    with pytest.raises(InputError, match="bench"):
        resume_state(rec, "emu-someoneelse")


# --------------------------------------------------------------------------------------------
# issue 15: the proxy fit constrained to physical coefficients, the unconstrained diagnostic
# --------------------------------------------------------------------------------------------

#: planted proxy per direction: Coulomb intercept and drag, no viscous term (alpha1 = 0, on
#: its bound); with this seed's noise the ordinary least squares puts alpha1 < 0 both ways
PLANTED = (0.05, 0.0, 0.30)


def _planted_sweep(alpha: tuple[float, ...] = PLANTED, noise: float = 0.01,
                   seed: int = 13) -> dict[str, np.ndarray]:
    """A 21-point sweep's points with a planted proxy (both directions) and a dead zone."""
    u = np.linspace(-1, 1, 21)
    w = np.where(np.abs(u) < 0.15, 0.0, 1.7 * np.sign(u) * (np.abs(u) - 0.1) / 0.9)
    a0, a1, a2 = alpha
    s = np.sign(w) * a0 + a1 * w + a2 * np.sign(w) * w * w \
        + noise * np.random.default_rng(seed).standard_normal(u.size)
    return {"u": u, "speed": w, "swr_inv": s, "steady": np.ones(u.size, bool),
            "pass_index": np.zeros(u.size, int)}


def test_proxy_fit_is_constrained_physical_and_keeps_the_unconstrained_as_diagnostic() -> None:
    from scipy.optimize import lsq_linear

    data = _planted_sweep()
    res = fit_sweep(data, 0.002)
    summ = res.summary()
    assert summ["proxy_fit_constrained"] is True and "constrained" in summ["proxy_fit_note"]
    w, s = data["speed"], data["swr_inv"]
    for d, key in ((1, "+1"), (-1, "-1")):
        c, u = res.proxy[d], res.proxy_unconstrained[d]
        # the planted bow drives the ordinary least squares' viscous term negative ...
        assert u.alpha[1] < 0 and u.unphysical == ("alpha1",) and not u.constrained
        diag = summ["proxy_unconstrained"][key]
        assert diag["sign_differs"] is True and diag["unphysical"] == ["alpha1"]
        assert diag["alpha1"] == u.alpha[1] and diag["constrained"] is False
        # ... the reported fit has physical signs, alpha1 held at its bound, said so (no sigma)
        assert c.constrained and d * c.alpha[0] >= 0 and c.alpha[1] >= 0 and c.alpha[2] >= 0
        assert c.at_bound == ("alpha1",) and c.alpha[1] == 0 and math.isnan(c.sigma[1])
        out = summ["proxy"][key]
        assert out["at_bound"] == ["alpha1"] and out["alpha1"] == 0.0
        assert np.isfinite([c.sigma[0], c.sigma[2]]).all()
        # it is the constrained optimum (scipy's bounded least squares, independently)
        sel = res.used & (np.sign(w) == d)
        X = np.stack([np.full(sel.sum(), d), w[sel], d * w[sel] ** 2], axis=1)
        ref = lsq_linear(X, s[sel], bounds=(0, np.inf), method="bvls").x
        assert c.alpha == pytest.approx((d * ref[0], ref[1], ref[2]), abs=1e-10)
        # still fits (little more residual than the unconstrained: at most 10 %), and gives
        # the planted truth: alpha1 exactly, the Coulomb and drag terms within 3 sigma
        assert c.rms <= 1.1 * u.rms
        assert c.alpha[1] == PLANTED[1]
        assert abs(d * c.alpha[0] - PLANTED[0]) < 3 * c.sigma[0]
        assert abs(c.alpha[2] - PLANTED[2]) < 3 * c.sigma[2]
        # SWR^-1 grows with |w| on the branch: the Fig. 15 curve cannot fold back (the
        # unconstrained one's slope at w = 0 is alpha1 < 0: it does)
        grid = d * np.linspace(0, c.speed_range[1], 50)
        assert np.all(np.diff(d * c(grid)) >= 0)
    assert sum("unphysical" in n for n in res.notes) == 2
    # with no bound active the constrained fit is the ordinary one, sigmas and all
    inside = (0.05, 0.1, 0.30)
    both = fit_sweep(_planted_sweep(inside), 0.002)
    for d in (1, -1):
        c, u = both.proxy[d], both.proxy_unconstrained[d]
        assert c.alpha == u.alpha and c.sigma == u.sigma and c.at_bound == ()
        assert not u.unphysical and both.summary()["proxy_unconstrained"]["+1"][
            "sign_differs"] is False
        assert abs(c.alpha[1] - inside[1]) < 3 * c.sigma[1]
    assert not any("unphysical" in n for n in both.notes)


def test_bounded_proxy_fit_matches_scipy_on_random_problems() -> None:
    from scipy.optimize import lsq_linear

    rng = np.random.default_rng(7)
    w = np.linspace(0.2, 2.0, 9)
    hit = 0
    for _ in range(40):
        d = int(rng.choice([-1, 1]))
        truth = rng.normal(0.0, 0.3, 3)                       # any signs, some unphysical
        s = d * truth[0] + truth[1] * d * w + truth[2] * d * w * w \
            + 0.05 * rng.standard_normal(w.size)
        f = fit_proxy(d * w, s, d)
        X = np.stack([np.full(w.size, d), d * w, d * w * w], axis=1)
        ref = lsq_linear(X, s, bounds=(0, np.inf), method="bvls").x
        assert f.alpha == pytest.approx((d * ref[0], ref[1], ref[2]), abs=1e-9)
        assert f.at_bound == tuple(n for n, v in zip(("alpha0", "alpha1", "alpha2"), ref,
                                                     strict=True) if v <= 1e-12)
        hit += bool(f.at_bound)
    assert 10 <= hit < 40                       # both kinds of problem were exercised


def test_fig15_curves_stay_in_range_and_the_diagnostic_is_labelled(tmp_path: Path) -> None:
    from labctl.cli.commands.sweep import _speed_swr

    data = _planted_sweep()
    res = fit_sweep(data, 0.002)
    files = _speed_swr(tmp_path / "fig", "png", data, res)
    csv = next(f for f in files if f.suffix == ".csv")
    rows = [ln.split(",") for ln in csv.read_text().splitlines()
            if ln and not ln.startswith("#")][1:]
    kinds = np.array([r[0] for r in rows])
    x = np.array([float(r[1]) for r in rows])
    y = np.array([float(r[2]) for r in rows])
    assert {"fit+", "fit-", "drag_only+", "drag_only-", "unconstrained+",
            "unconstrained-"} <= set(kinds)
    for d, lab in ((1, "+"), (-1, "-")):
        mine = res.used & (np.sign(data["speed"]) == d)
        smax = np.max(np.abs(data["swr_inv"][mine]))
        drag = kinds == f"drag_only{lab}"
        # the drag-only line ends within the measured |SWR^-1| (<= 1), not beyond it
        assert np.all(np.abs(x[drag]) <= smax + 1e-12) and np.all(np.abs(x) <= 1 + 1e-12)
        assert np.max(np.abs(x[drag])) == pytest.approx(min(smax, res.proxy[d].alpha[2]
                                                            * res.proxy[d].speed_range[1]**2))
        # the main curve is single-valued: SWR^-1 monotone along the speed
        fit = kinds == f"fit{lab}"
        order = np.argsort(np.abs(y[fit]))
        assert np.all(np.diff(d * x[fit][order]) >= 0)
