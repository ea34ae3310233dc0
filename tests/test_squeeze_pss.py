"""The periodic-steady-state driver (issue 16): trajectory predictor (C = NumPy spec), the
slow-mode preconditioner, inexact early periods, warm starts, chord corrections with reused
factorisations, and the table's chains.

Every new piece changes only where the iterations start or how they are accelerated, so the
checks are: the same fixed point as the previous driver (plain Anderson) to the tolerance,
and the C kernel doing exactly what its NumPy specification does.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim import squeeze_ref
from sim import table as ft
from sim.squeeze import (
    BlockTridiagonalLU,
    SlowModePreconditioner,
    _discrete,
    _setup,
    _transfer,
    block_tridiagonal_matvec,
    period_map,
    periodic_steady_state,
    slow_mode_operator,
    solve,
)

R_IN, R_OUT, K, F = 0.05, 0.075, 11, 28000.0
MU, PA = 1.81e-5, 101325.0


def _prob(h0, af, ab, k=K, nr=12, nth=8, nsteps=24, profile=None):
    s = _setup(R_IN, R_OUT, h0, af, ab, k, F, MU, PA, profile)
    return _discrete(s, nr, nth, nsteps)


@pytest.mark.parametrize("case", [
    dict(h0=20e-6, af=2e-6 + 1e-6j, ab=0.7e-6 - 0.2e-6j, k=11, nth=8),
    dict(h0=150e-6, af=50e-6, ab=20e-6j, k=3, nth=9),
    dict(h0=20e-6, af=8e-6j, ab=0, k=0, nth=1),
])
@pytest.mark.parametrize("inner", [(-1.0, 3), (1e-11, 40)])
def test_trajectory_predictor_c_matches_numpy(case, inner) -> None:
    profile = (np.linspace(R_IN, R_OUT, 7), [0.8, 0.9, 1.0, 1.05, 1.0, 0.95, 0.9])
    prob = _prob(case["h0"], case["af"], case["ab"], case["k"], nth=case["nth"],
                 profile=profile)
    rng = np.random.default_rng(2)
    q0 = 1.0 + 0.05 * rng.random(prob.shape)
    traj0 = 1.0 + 0.05 * rng.random((prob.nsteps + 1,) + prob.shape)
    for use in (False, True):
        tc, tn = traj0.copy(), traj0.copy()
        qc, sc, stc = period_map(prob, q0, 2, inner[0], inner[1], "c", tc, use)
        qn, sn, stn = period_map(prob, q0, 2, inner[0], inner[1], "numpy", tn, use)
        assert stc["status"] == stn["status"] == 0
        assert stc["inner_total"] == stn["inner_total"]
        assert np.max(np.abs(qc - qn)) < 1e-12
        assert np.max(np.abs(tc - tn)) < 1e-12
        assert np.array_equal(tc[-1], qc)  # the end state is the last level
        for name in ("P", "H3Q", "PdH"):
            assert np.max(np.abs(sc[name] - sn[name])) < 1e-12 * prob.nsteps


def test_trajectory_predictor_saves_corrections_near_steady_state() -> None:
    prob = _prob(20e-6, 4e-6, 1e-6, nr=16, nth=12, nsteps=48)
    ss = periodic_steady_state(prob, tol=1e-11)
    traj = np.empty((prob.nsteps + 1,) + prob.shape)
    period_map(prob, ss.q, 1, 1e-11, 40, "c", traj)
    x = ss.q * (1.0 + 1e-7)
    _, _, plain = period_map(prob, x, 1, 1e-11, 40, "c")
    qa, _, pred = period_map(prob, x, 1, 1e-11, 40, "c", traj.copy(), True)
    qb, _, _ = period_map(prob, x, 1, 1e-11, 40, "c")
    assert pred["inner_total"] < 0.6 * plain["inner_total"]
    assert np.max(np.abs(qa - qb)) < 1e-9  # only the start of each step changed


def test_slow_mode_operator_is_the_period_mean_of_the_discrete_operator() -> None:
    prob = _prob(10e-6, 3e-6, 1e-6, nr=10, nth=8, nsteps=16)
    rng = np.random.default_rng(3)
    q = 1.0 + 0.3 * rng.random(prob.shape)
    dm = rng.standard_normal(prob.shape)
    got = block_tridiagonal_matvec(*slow_mode_operator(prob, q), dm)
    g, wr, wt = squeeze_ref._geometry(prob)
    bn, bf = squeeze_ref.wave_phasors(prob)
    h_first = squeeze_ref._levels(prob, 0, bn, bf)[0]
    m = np.sqrt(q) * h_first
    want = np.zeros(prob.shape)
    for n in range(prob.nsteps):
        hn, cr, ct, _ = squeeze_ref._levels(prob, n, bn, bf)
        v = 2.0 * m / hn**2
        # A(H^n) applied to v dm, without the Q = 1 boundary values (a perturbation)
        want += (squeeze_ref.apply_operator(v * dm, wr * cr, wt * ct, g)
                 - squeeze_ref.apply_operator(np.zeros(prob.shape), wr * cr, wt * ct, g))
    want /= prob.nsteps
    assert np.max(np.abs(got - want)) < 1e-12 * np.max(np.abs(want))


@pytest.mark.parametrize("nth", [8, 1])
def test_block_thomas_solves_the_slow_mode_system(nth) -> None:
    prob = _prob(8e-6, 3e-6, 1e-6, k=K if nth > 1 else 0, nr=10, nth=nth, nsteps=16)
    blocks = slow_mode_operator(prob, 1.0 + 0.2 * np.random.default_rng(4).random(prob.shape))
    lower, diag, upper = blocks
    ni, n = prob.shape
    dense = np.zeros((ni * n, ni * n))
    for i in range(ni):
        dense[i * n:(i + 1) * n, i * n:(i + 1) * n] = diag[i]
        if i > 0:
            dense[i * n:(i + 1) * n, (i - 1) * n:i * n] = np.diag(lower[i])
        if i < ni - 1:
            dense[i * n:(i + 1) * n, (i + 1) * n:(i + 2) * n] = np.diag(upper[i])
    x = np.random.default_rng(5).standard_normal(prob.shape)
    assert np.allclose(block_tridiagonal_matvec(*blocks, x).ravel(), dense @ x.ravel(),
                       rtol=0, atol=1e-12 * np.abs(dense).max())
    b = dense @ x.ravel()
    assert np.allclose(BlockTridiagonalLU(*blocks).solve(b.reshape(prob.shape)), x,
                       rtol=0, atol=1e-9)


def test_preconditioner_cancels_a_slow_mass_residual() -> None:
    """For a pure mass residual f = (2P/H) 2 pi S dm the model returns about dm's Q image."""
    prob = _prob(5e-6, 1e-6, 0.0, nr=16, nth=8, nsteps=24)
    q = np.ones(prob.shape)
    pc = SlowModePreconditioner(prob)
    dm = np.sin(np.pi * (prob.rho[1:-1] - prob.rho[0]) / (1 - prob.rho[0]))[:, None] \
        * np.ones((1, prob.nth)) * 1e-3
    s_dm = block_tridiagonal_matvec(*slow_mode_operator(prob, q), dm)
    f = (2.0 / pc.h) * 2.0 * np.pi * s_dm  # the period's Q residual of a slow mass mode
    step = pc(q, f)
    assert np.allclose(step - f, -(2.0 / pc.h) * dm, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("case", [
    dict(h0=20e-6, af=2e-6, ab=0.0),         # reference-like, preconditioned
    dict(h0=50e-6, af=6e-6, ab=2e-6),        # below PRECOND_MIN_SIGMA
    dict(h0=5e-6, af=2.5e-6, ab=1.5e-6),     # sigma 8.5e4, closure 0.8
    dict(h0=20e-6, af=6e-6j, ab=0, k=0),     # piston
])
def test_new_driver_reaches_the_previous_fixed_point(case) -> None:
    kw = dict(nr=16, nth=12, nsteps=32, error_estimate=False, tol=1e-10, max_periods=2000)
    k = case.pop("k", K)
    args = (R_IN, R_OUT, case["h0"], case["af"], case["ab"], k, F)
    new = solve(*args, **kw)
    old = solve(*args, **kw, accel="anderson")
    assert new.lift_N == pytest.approx(old.lift_N, rel=2e-7)
    assert new.torque_Nm == pytest.approx(old.torque_Nm, rel=2e-7, abs=1e-12)
    assert new.periods <= old.periods + 2


def test_preconditioner_cuts_the_periods_at_small_gaps() -> None:
    args = (R_IN, R_OUT, 5e-6, 1e-6, 0.0, K, F)
    kw = dict(nr=16, nth=12, nsteps=32, error_estimate=False)
    new, old = solve(*args, **kw), solve(*args, **kw, accel="anderson")
    assert new.periods * 4 < old.periods  # measured 8 against 65


def test_warm_start_from_a_neighbour_same_fixed_point() -> None:
    kw = dict(nr=16, nth=12, nsteps=32, tol=1e-10)
    nb = solve(R_IN, R_OUT, 20e-6, 3e-6, 1e-6, K, F, **kw)
    cold = solve(R_IN, R_OUT, 20e-6, 3.5e-6, 0.5e-6, K, F, **kw)
    warm = solve(R_IN, R_OUT, 20e-6, 3.5e-6, 0.5e-6, K, F, **kw, initial=nb)
    assert warm.lift_N == pytest.approx(cold.lift_N, rel=1e-8)
    assert warm.torque_Nm == pytest.approx(cold.torque_Nm, rel=1e-8)
    assert warm.error_estimate == pytest.approx(cold.error_estimate, rel=1e-5)
    # from another gap: another radial grid, interpolated
    other = solve(R_IN, R_OUT, 25e-6, 3e-6, 1e-6, K, F, **kw)
    moved = solve(R_IN, R_OUT, 20e-6, 3.5e-6, 0.5e-6, K, F, **kw, initial=other)
    assert moved.lift_N == pytest.approx(cold.lift_N, rel=1e-8)


def test_transfer_copies_shared_nodes_and_interpolates_between() -> None:
    fine = _prob(20e-6, 2e-6, 0, nr=16, nth=12)
    coarse = _prob(20e-6, 2e-6, 0, nr=8, nth=6)
    assert np.allclose(fine.rho[::2], coarse.rho, rtol=0, atol=1e-15)
    phi_c = np.arange(6) * coarse.dphi
    rho_c = coarse.rho[1:-1, None]
    q_c = 1.0 + 0.2 * (rho_c - coarse.rho[0]) * (1 - rho_c) * (1 + 0.5 * np.cos(phi_c))
    q_f = _transfer(q_c, coarse.rho, fine)
    assert q_f is not None and q_f.shape == fine.shape
    assert np.allclose(q_f[1::2, ::2], q_c, rtol=0, atol=1e-14)  # shared nodes
    # one harmonic in theta is interpolated exactly (at a shared radius)
    phi_f = np.arange(12) * fine.dphi
    a = 0.2 * (coarse.rho[1] - coarse.rho[0]) * (1 - coarse.rho[1])
    assert np.allclose(q_f[1], 1 + a * (1 + 0.5 * np.cos(phi_f)), rtol=0, atol=1e-14)
    # linear in rho between the coarse nodes
    w = (fine.rho[1] - coarse.rho[0]) / (coarse.rho[1] - coarse.rho[0])
    assert np.allclose(q_f[0], (1 - w) + w * q_f[1], rtol=0, atol=1e-14)
    assert _transfer(np.full(coarse.shape, 0.01), coarse.rho, fine) is None  # not a start


def test_a_start_the_steps_cannot_follow_falls_back_to_ambient() -> None:
    prob = _prob(20e-6, 4e-6, 0.0, nr=12, nth=8, nsteps=24)
    wild = np.ones(prob.shape)
    wild[::2, ::2] = 1e3  # a checkerboard the first step's correction cannot keep positive
    _, _, st = period_map(prob, wild, 1, 1e-11, 40)
    assert st["status"] == squeeze_ref.STATUS_NONPOSITIVE
    ss = periodic_steady_state(prob, q0=wild)
    ref = periodic_steady_state(prob)
    assert np.max(np.abs(ss.q - ref.q)) < 1e-7
    assert math.isinf(ss.history[0])


def test_table_chains_cover_every_node_once_as_neighbours() -> None:
    spec = ft.TableSpec()
    chains = ft.table_chains(spec)
    idx = [p["index"] for ch in chains for p in ch]
    assert len(idx) == len(set(idx)) == 15 * 8 * 6
    for ch in chains:
        assert len({p["index"][0] for p in ch}) == 1  # one gap per chain
        for a, b in zip(ch, ch[1:], strict=False):
            step = np.abs(np.subtract(b["index"], a["index"]))
            assert step.sum() == 1  # neighbours: one index apart
    # two chains per gap (closure halves), the upper halves (slower) first
    assert len(chains) == 2 * spec.h0_points
    split = (spec.amp_points + 1) // 2
    upper = chains[:spec.h0_points]
    assert all(p["index"][1] >= split for ch in upper for p in ch)
    assert all(p["index"][1] < split for ch in chains[spec.h0_points:] for p in ch)
    assert [ch[0]["h0"] for ch in upper] == sorted(ch[0]["h0"] for ch in upper)


def test_chord_corrections_refresh_the_diagonal_when_a_step_starts_far() -> None:
    """The Newton diagonal is frozen through a step's corrections (so the C kernel reuses each
    shift's factorisations) until the corrections have moved Q by CHORD_DRIFT. From ambient at
    closure 0.9 the first steps move Q by tens of percent: on the diagonal of the first iterate
    the corrections stall (a step misses 1e-11 in 40), with the refresh they converge, and the
    C kernel takes exactly the spec's corrections."""
    prob = _prob(5e-6, 0.54 * 5e-6, 0.36 * 5e-6, nr=16, nth=12, nsteps=32)
    q0 = np.ones(prob.shape)
    qn, _, st = period_map(prob, q0, 1, 1e-11, 40, kernel="numpy")
    qc, _, stc = period_map(prob, q0, 1, 1e-11, 40, kernel="c")
    assert st["status"] == stc["status"] == squeeze_ref.STATUS_OK
    assert st["inner_total"] == stc["inner_total"]  # measured 147
    assert np.max(np.abs(qc - qn)) < 1e-12
    old = squeeze_ref.CHORD_DRIFT
    try:
        squeeze_ref.CHORD_DRIFT = math.inf  # never refresh
        _, _, stale = period_map(prob, q0, 1, 1e-11, 40, kernel="numpy")
    finally:
        squeeze_ref.CHORD_DRIFT = old
    assert stale["status"] == squeeze_ref.STATUS_INNER_NOT_CONVERGED


def test_chord_corrections_converge_as_fast_as_newton_near_steady_state() -> None:
    """Near the periodic state (the table's regime) the frozen diagonal costs no corrections:
    the spec with a refresh after every correction (full Newton, the previous scheme) takes
    the same number, and reaches the same period map to the step tolerance."""
    prob = _prob(150e-6, 60e-6, 20e-6, nr=16, nth=12, nsteps=32)  # sigma ~60: ~10 per step
    ss = periodic_steady_state(prob, kernel="numpy")
    q1, _, chord = period_map(prob, ss.q, 1, 1e-11, 40, kernel="numpy")
    old = squeeze_ref.CHORD_DRIFT
    try:
        squeeze_ref.CHORD_DRIFT = 0.0  # refresh D after every correction
        q2, _, newton = period_map(prob, ss.q, 1, 1e-11, 40, kernel="numpy")
    finally:
        squeeze_ref.CHORD_DRIFT = old
    assert chord["inner_total"] <= newton["inner_total"] + prob.nsteps // 8
    assert chord["inner_total"] >= 4 * prob.nsteps  # the regime where reuse pays
    assert np.max(np.abs(q1 - q2)) < 1e-10


def test_first_period_is_integrated_at_the_inexact_tolerance(monkeypatch) -> None:
    from sim import squeeze

    tols = []
    real = squeeze.period_map

    def spy(prob, q, n, inner_tol, *args):
        tols.append(inner_tol)
        return real(prob, q, n, inner_tol, *args)

    prob = _prob(20e-6, 3e-6, 1e-6, nr=16, nth=12, nsteps=32)
    monkeypatch.setattr(squeeze, "period_map", spy)
    ss = periodic_steady_state(prob)
    assert tols[0] == squeeze.INEXACT_MAX and tols[-1] == 1e-11  # never accepted inexact
    tols.clear()
    monkeypatch.setattr(squeeze, "FIRST_PERIOD_INEXACT", False)
    exact_first = periodic_steady_state(prob)
    assert tols[0] == 1e-11
    assert np.max(np.abs(ss.q - exact_first.q)) < 1e-8  # the same fixed point


def test_warm_solve_reuses_the_neighbours_slow_mode_factorisation(monkeypatch) -> None:
    from sim import squeeze

    kw = dict(nr=16, nth=12, nsteps=32, tol=1e-10)
    nb = solve(R_IN, R_OUT, 5e-6, 1e-6, 0.5e-6, K, F, **kw)  # sigma 8.5e4: preconditioned
    assert {"lu", "lu_c"} <= set(nb.state)
    built = []
    real = squeeze.BlockTridiagonalLU.__init__

    def count(self, *args):
        built.append(1)
        real(self, *args)

    monkeypatch.setattr(squeeze.BlockTridiagonalLU, "__init__", count)
    warm = solve(R_IN, R_OUT, 5e-6, 1.5e-6, 0.5e-6, K, F, **kw, initial=nb)
    assert built == [] and warm.state["lu"][2] is nb.state["lu"][2]
    monkeypatch.setattr(squeeze, "REUSE_PRECOND", False)
    own = solve(R_IN, R_OUT, 5e-6, 1.5e-6, 0.5e-6, K, F, **kw, initial=nb)
    assert len(built) == 2  # main and coarse grids
    assert warm.lift_N == pytest.approx(own.lift_N, rel=1e-8)
    assert warm.torque_Nm == pytest.approx(own.torque_Nm, rel=1e-8)
    # another gap (another sigma and radial grid): not reused
    built.clear()
    monkeypatch.setattr(squeeze, "REUSE_PRECOND", True)
    solve(R_IN, R_OUT, 6e-6, 1.5e-6, 0.5e-6, K, F, **kw, initial=nb)
    assert len(built) == 2
