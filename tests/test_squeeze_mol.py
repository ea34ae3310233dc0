"""Independent method-of-lines squeeze-film solution (finite differences + scipy BDF).

Written separately from sim/squeeze*.py on purpose: unknown P (not Q = P^2), uniform radial grid,
product-form time derivative ``H P_t = div(...)/(sigma rho) - P H_t`` with the analytic H_t,
adaptive BDF in time integrated period after period from ambient pressure (no acceleration), and
torque from central differences of P. Used by tests/test_squeeze.py (agreement within 1 %).
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp
from scipy.sparse import lil_matrix


def mol_forces(r_in: float, r_out: float, h0: float, af: complex, ab: complex, k: int,
               freq: float, mu: float = 1.81e-5, pa: float = 101325.0, nr: int = 16,
               nth: int = 16, periods: int = 12, rtol: float = 1e-8,
               rho: np.ndarray | None = None, all_periods: bool = False,
               y0: np.ndarray | None = None, samples: int = 64) -> dict:
    """Period-averaged lift (N) and torque (N m) of the last of ``periods`` periods.

    ``rho`` (optional) gives the radial nodes r / r_out (nr + 1 of them, any spacing: finite
    volumes of half-way faces); default uniform. With ``all_periods`` the result also holds
    ``lift_per_period`` and ``torque_per_period`` (one average per period, for convergence
    studies). ``y0`` continues from a previous result's ``state`` (interior P at a whole
    period; default ambient), ``samples`` per period enter the averages.
    """
    omega = 2 * np.pi * freq
    sigma = 12 * mu * omega * r_out**2 / (pa * h0**2)
    if rho is None:
        rho = np.linspace(r_in / r_out, 1.0, nr + 1)
    rho = np.asarray(rho, dtype=float)
    nr = rho.size - 1
    dface = np.diff(rho)                      # node-to-node spacings (radial faces)
    vol = 0.5 * (rho[2:] - rho[:-2])          # control-volume widths of the interior nodes
    dth = 2 * np.pi / (k * nth)
    th = np.arange(nth) * dth
    ri = rho[1:-1]
    a, b = af / h0, ab / h0

    def gap(t_rho, t_th, tau):
        w = np.real(a * np.exp(1j * (tau - k * t_th)) + b * np.exp(1j * (tau + k * t_th)))
        return 1.0 - w + 0.0 * t_rho

    def gap_rate(t_th, tau):
        return -np.real(1j * a * np.exp(1j * (tau - k * t_th))
                        + 1j * b * np.exp(1j * (tau + k * t_th)))

    rf = 0.5 * (rho[1:] + rho[:-1])
    thf = th + 0.5 * dth

    def rhs(tau, y):
        p = np.ones((nr + 1, nth))
        p[1:-1] = y.reshape(nr - 1, nth)
        hr = gap(rf[:, None], th[None, :], tau)  # radial faces
        fr = rf[:, None] * hr**3 * 0.5 * (p[1:] + p[:-1]) * (p[1:] - p[:-1]) / dface[:, None]
        pi = p[1:-1]
        ht = gap(ri[:, None], thf[None, :], tau)
        pe = np.roll(pi, -1, axis=1)
        ft = ht**3 * 0.5 * (pe + pi) * (pe - pi) / dth
        div = (fr[1:] - fr[:-1]) / vol[:, None] + (ft - np.roll(ft, 1, axis=1)) / (ri[:, None]
                                                                                 * dth)
        h = gap(ri[:, None], th[None, :], tau)
        dp = (div / (sigma * ri[:, None]) - pi * gap_rate(th[None, :], tau)) / h
        return dp.ravel()

    n = (nr - 1) * nth
    sparsity = lil_matrix((n, n), dtype=int)
    for i in range(nr - 1):
        for j in range(nth):
            row = i * nth + j
            for di, dj in ((0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)):
                ii, jj = i + di, (j + dj) % nth
                if 0 <= ii < nr - 1:
                    sparsity[row, ii * nth + jj] = 1
    t_end = 2 * np.pi * periods
    first = 0 if all_periods else periods - 1
    t_eval = np.append(2 * np.pi * (first + np.arange(samples * (periods - first)) / samples),
                       t_end)  # the end point is the returned state, not averaged
    start = np.ones(n) if y0 is None else np.asarray(y0, dtype=float)
    sol = solve_ivp(rhs, (0.0, t_end), start, method="BDF", rtol=rtol, atol=rtol * 1e-2,
                    jac_sparsity=sparsity.tocsr(), t_eval=t_eval)
    assert sol.success, sol.message
    state = sol.y[:, -1].copy()
    times, values = sol.t[:-1], sol.y[:, :-1]
    # trapezoid in rho (the edge rows have P = 1), periodic rectangle rule in theta
    wts = np.zeros(nr + 1)
    wts[1:] += 0.5 * dface
    wts[:-1] += 0.5 * dface
    w_int = (wts * rho)[1:-1, None]
    lift_t = np.empty(times.size)
    torque_t = np.empty(times.size)
    for m, tau in enumerate(times):
        p = values[:, m].reshape(nr - 1, nth)
        # -int H dP/dtheta = +int P dH/dtheta (periodic), with the analytic dH/dtheta; the
        # edge rows (P = 1) add nothing to either integral over a whole wavelength
        dhdth = np.real(1j * k * a * np.exp(1j * (tau - k * th))
                        - 1j * k * b * np.exp(1j * (tau + k * th)))[None, :]
        lift_t[m] = np.sum(w_int * (p - 1.0)) * dth
        torque_t[m] = np.sum(w_int * p * dhdth) * dth
    lift_p = pa * r_out**2 * k * lift_t.reshape(-1, samples).mean(axis=1)
    torque_p = 0.5 * h0 * pa * r_out**2 * k * torque_t.reshape(-1, samples).mean(axis=1)
    out = {"lift_N": float(lift_p[-1]), "torque_Nm": float(torque_p[-1]), "sigma": sigma,
           "nfev": sol.nfev, "njev": sol.njev, "nlu": sol.nlu, "state": state}
    if all_periods:
        out.update(lift_per_period=lift_p, torque_per_period=torque_p)
    return out


def test_mol_bdf_agrees_with_the_solver_within_one_percent() -> None:
    """Same small uniform grid, independent code and time integrator: lift and torque < 1 %."""
    from sim.squeeze import solve

    h0, e = 60e-6, 0.2
    args = (0.05, 0.075, h0, e * h0, 0.3 * e * h0, 11, 28000.0)
    mol = mol_forces(*args, nr=16, nth=16, periods=12)
    ours = solve(*args, nr=16, nth=16, nsteps=128, edge_fraction=0.0, error_estimate=False,
                 tol=1e-10)
    assert abs(mol["lift_N"] / ours.lift_N - 1) < 0.01
    assert abs(mol["torque_Nm"] / ours.torque_Nm - 1) < 0.01


def test_mol_on_the_clustered_grid_agrees_with_the_solver() -> None:
    """Same edge-clustered radial grid (the benchmark's MOL runs on it): lift, torque < 1 %."""
    from sim.squeeze import radial_grid, solve

    h0 = 40e-6
    args = (0.05, 0.075, h0, 8e-6, 2e-6, 11, 28000.0)
    sigma = 12 * 1.81e-5 * 2 * np.pi * 28000.0 * 0.075**2 / (101325.0 * h0**2)
    rho = radial_grid(0.05 / 0.075, 16, sigma)
    mol = mol_forces(*args, nth=16, periods=4, rtol=1e-6, rho=rho)
    more = mol_forces(*args, nth=16, periods=8, rtol=1e-6, rho=rho, y0=mol["state"])
    ours = solve(*args, nr=16, nth=16, nsteps=128, error_estimate=False, tol=1e-10)
    # continuing from the state equals integrating longer, and it converges to the solver
    assert abs(more["lift_N"] / ours.lift_N - 1) < 0.01
    assert abs(more["torque_Nm"] / ours.torque_Nm - 1) < 0.01
    assert abs(more["lift_N"] / ours.lift_N - 1) < abs(mol["lift_N"] / ours.lift_N - 1)
