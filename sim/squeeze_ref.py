"""NumPy implementation of the squeeze-film discretisation: the executable spec of ``squeeze.c``.

Everything here is nondimensional (see ``docs/simulator.md``): ``P = p/p_a``, ``Q = P**2``,
``H = h/h0``, ``tau = omega t``, ``rho = r/r_out``, and the Reynolds equation (paper Eq. 19) reads

    sigma rho d(P H)/dtau = d/drho(rho H^3 dQ/drho)/2 + (1/rho) d/dtheta(H^3 dQ/dtheta)/2,

with ``sigma = 12 mu omega r_out^2 / (p_a h0^2)``, ``Q = 1`` at ``rho_in`` and ``rho = 1`` and
periodic in theta. ``H = 1 - R(rho) W(theta, tau)``, ``W = Re{e^{i tau} B(phi)}``,
``B(phi) = a_f e^{-i phi} + a_b e^{+i phi}``, ``phi = k theta`` (a_f, a_b: amplitudes / h0).

Space: vertex-centred finite volumes on a (non-uniform) radial grid ``rho_0..rho_M`` and a uniform
periodic theta grid of ``nth`` nodes; fluxes in conservative form with ``H^3`` evaluated at the
face and ``P dP = dQ/2`` (the arithmetic face mean of P, exactly), so the period average of the
discrete equation is a discrete Laplace equation for ``<H^3 Q>`` (the piston identity holds to
solver tolerance). Time: Crank-Nicolson on ``(P H)_t = A(H) Q``; each step solved by Newton on the
pointwise nonlinearity ``P = sqrt(Q)``, the linear correction by an approximately factorised ADI
operator ``(D - dt/2 A_r) D^-1 (D - dt/2 A_th)`` (tridiagonal solves in rho, periodic tridiagonal
in theta), iterated until the CN residual is below ``inner_tol`` (defect correction, so the ADI
factorisation error does not enter the converged step). The Newton diagonal
``D = H / (2 sqrt(Q))`` is taken at the step's first iterate and kept through its corrections (a
chord iteration: the step starts within ~1e-4 of its solution, so D changes by less than that,
the corrections converge as fast, measured on the table's range, and the converged step is the
same: the residual is always the exact one).

:func:`period_map` integrates whole periods; ``sim._squeeze.period_map`` does exactly the same
arithmetic in C (tests compare them to ~1e-12).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: status codes shared with the C kernel
STATUS_OK = 0
STATUS_INNER_NOT_CONVERGED = 1
STATUS_NONPOSITIVE = 2  # Q <= 0 or not finite in an inner iterate
MAX_SHIFTS = 32
#: the frozen Newton diagonal of a step is refreshed once the corrections since it was taken add
#: up to this relative change of Q (sum over corrections of max|delta| / min Q), as in squeeze.c
CHORD_DRIFT = 1e-2


@dataclass(frozen=True)
class DiscreteProblem:
    """One nondimensional discretised squeeze-film problem (inputs of the period map).

    Attributes
    ----------
    rho : (M+1,) float array
        Radial nodes ``r/r_out`` including both edges, strictly increasing.
    r_node : (M+1,) float array
        Radial mode shape R at the nodes (dimensionless, 1 = the tapered annulus).
    r_face : (M,) float array
        R at the radial faces (midpoints between nodes).
    nth : int
        Theta nodes in the domain (1 for axisymmetric piston motion, k = 0).
    dtheta : float
        Theta spacing in radians.
    dphi : float
        Wave phase spacing ``k * dtheta`` in radians.
    sigma : float
        Squeeze number ``12 mu omega r_out^2 / (p_a h0^2)``.
    af, ab : complex
        Forward / backward amplitude divided by h0.
    nsteps : int
        Time steps per period.
    """

    rho: np.ndarray
    r_node: np.ndarray
    r_face: np.ndarray
    nth: int
    dtheta: float
    dphi: float
    sigma: float
    af: complex
    ab: complex
    nsteps: int

    @property
    def shape(self) -> tuple[int, int]:
        """Shape of the unknown array ``Q``: (interior radial nodes, theta nodes)."""
        return (self.rho.size - 2, self.nth)


def wave_phasors(prob: DiscreteProblem) -> tuple[np.ndarray, np.ndarray]:
    """Complex spatial amplitude B at the theta nodes and at the theta faces (j + 1/2)."""
    phi_n = np.arange(prob.nth) * prob.dphi
    phi_f = phi_n + 0.5 * prob.dphi
    bn = prob.af * np.exp(-1j * phi_n) + prob.ab * np.exp(1j * phi_n)
    bf = prob.af * np.exp(-1j * phi_f) + prob.ab * np.exp(1j * phi_f)
    return bn, bf


def _levels(prob: DiscreteProblem, n: int, bn: np.ndarray, bf: np.ndarray):
    """Gap at time level n: H at the nodes, H^3 at radial faces and at theta faces."""
    tau = 2.0 * np.pi * n / prob.nsteps
    e_re, e_im = np.cos(tau), np.sin(tau)
    wn = e_re * bn.real - e_im * bn.imag  # Re(e^{i tau} B) at theta nodes
    wf = e_re * bf.real - e_im * bf.imag
    rn = prob.r_node[1:-1, None]
    hn = 1.0 - rn * wn[None, :]
    hr = 1.0 - prob.r_face[:, None] * wn[None, :]  # (M, nth)
    ht = 1.0 - rn * wf[None, :]  # (M-1, nth): face j+1/2
    return hn, hr * hr * hr, ht * ht * ht, wf


def _geometry(prob: DiscreteProblem):
    rho = prob.rho
    g = 1.0 / (prob.sigma * rho[1:-1] * 0.5 * (rho[2:] - rho[:-2]))  # 1/(sigma rho_i V_i)
    wr = 0.25 * (rho[1:] + rho[:-1]) / (rho[1:] - rho[:-1])  # rho_face / (2 drho)
    wt = 1.0 / (2.0 * prob.sigma * rho[1:-1] ** 2 * prob.dtheta**2)
    return g[:, None], wr[:, None], wt[:, None]


def apply_operator(q: np.ndarray, cr: np.ndarray, ct: np.ndarray, g: np.ndarray) -> np.ndarray:
    """``A(H) Q``: conservative 5-point operator, Q = 1 on both radial edges.

    ``cr`` (M, nth) are the radial face coefficients ``wr_f H^3``, ``ct`` (M-1, nth) the theta
    face coefficients ``wt_i H^3`` (face j + 1/2), ``g`` (M-1, 1) = 1/(sigma rho_i V_i).
    """
    qf = np.empty((q.shape[0] + 2, q.shape[1]))
    qf[0] = 1.0
    qf[-1] = 1.0
    qf[1:-1] = q
    flux = cr * (qf[1:] - qf[:-1])  # radial flux at faces f = 0..M-1
    out = g * (flux[1:] - flux[:-1])
    ft = ct * (np.roll(q, -1, axis=1) - q)  # theta flux at face j+1/2
    out += ft - np.roll(ft, 1, axis=1)
    return out


def solve_tridiag_columns(lo: np.ndarray, di: np.ndarray, up: np.ndarray,
                          rhs: np.ndarray) -> np.ndarray:
    """Thomas algorithm along axis 0 for every column at once (lo[0], up[-1] ignored)."""
    n = di.shape[0]
    cp = np.empty_like(di)
    x = np.empty_like(rhs)
    inv = 1.0 / di[0]
    cp[0] = up[0] * inv
    x[0] = rhs[0] * inv
    for i in range(1, n):
        inv = 1.0 / (di[i] - lo[i] * cp[i - 1])
        cp[i] = up[i] * inv
        x[i] = (rhs[i] - lo[i] * x[i - 1]) * inv
    for i in range(n - 2, -1, -1):
        x[i] = x[i] - cp[i] * x[i + 1]
    return x


def solve_periodic_rows(lo: np.ndarray, di: np.ndarray, up: np.ndarray,
                        rhs: np.ndarray) -> np.ndarray:
    """Periodic tridiagonal solve along axis 1 for every row at once (n >= 3).

    Row j: ``lo_j x_{j-1} + di_j x_j + up_j x_{j+1} = rhs_j`` with cyclic indices. Two Thomas
    solves on the first n-1 unknowns (same factorisation), then the last unknown closes the cycle.
    """
    n = di.shape[1]
    m = n - 1
    cp = np.empty((di.shape[0], m))
    u = np.empty((di.shape[0], m))
    v = np.empty((di.shape[0], m))
    inv = 1.0 / di[:, 0]
    cp[:, 0] = up[:, 0] * inv
    u[:, 0] = rhs[:, 0] * inv
    v[:, 0] = -lo[:, 0] * inv
    for j in range(1, m):
        inv = 1.0 / (di[:, j] - lo[:, j] * cp[:, j - 1])
        cp[:, j] = up[:, j] * inv
        u[:, j] = (rhs[:, j] - lo[:, j] * u[:, j - 1]) * inv
        vr = -up[:, m - 1] if j == m - 1 else 0.0
        v[:, j] = (vr - lo[:, j] * v[:, j - 1]) * inv
    for j in range(m - 2, -1, -1):
        u[:, j] = u[:, j] - cp[:, j] * u[:, j + 1]
        v[:, j] = v[:, j] - cp[:, j] * v[:, j + 1]
    xl = ((rhs[:, m] - up[:, m] * u[:, 0] - lo[:, m] * u[:, m - 1])
          / (di[:, m] + up[:, m] * v[:, 0] + lo[:, m] * v[:, m - 1]))
    x = np.empty_like(rhs)
    x[:, :m] = u + xl[:, None] * v
    x[:, m] = xl
    return x


def adi_shifts(d: np.ndarray, di_r: np.ndarray, di_t: np.ndarray) -> np.ndarray:
    """Peaceman-Rachford shift cycle for the step's linear system ``(D + X + Y) delta = R``.

    One correction with shift r applies ``((r + 1/2) D + Y)^-1 2 r D ((r + 1/2) D + X)^-1``
    (r = 1/2 is the plain factorisation ``(D + X) D^-1 (D + Y)``). The eigenvalues of
    ``D^-1 (D/2 + X)`` and ``D^-1 (D/2 + Y)`` lie in [1/2, beta_x], [1/2, beta_y] (Gershgorin).
    For commuting operators a shift r damps an error mode by
    ``|r - lx| |r - ly| / ((r + lx) (r + ly))``: modes beyond the smaller bound are damped by
    the other factor, so geometric shifts over [1/2, min(beta_x, beta_y)], about one per factor
    e, suffice (one per e^2 converged too, but took ~15 % more corrections at sigma 50-1000).
    One shift (the plain factorisation) when one direction is not stiff (large squeeze
    numbers); several where both are (small squeeze numbers, fine grids).
    """
    alpha = 0.5
    beta = alpha + 2.0 * min(float(np.max(di_r / d)), float(np.max(di_t / d)))
    count = min(MAX_SHIFTS, max(1, int(np.ceil(np.log(beta / alpha)))))
    return alpha * (beta / alpha) ** ((np.arange(count) + 0.5) / count)


def period_map(prob: DiscreteProblem, q: np.ndarray, n_periods: int = 1,
               inner_tol: float = 1e-11, inner_max: int = 30,
               traj: np.ndarray | None = None, use_traj: bool = False):
    """Integrate ``n_periods`` periods from ``Q(tau=0) = q``.

    Parameters
    ----------
    prob : DiscreteProblem
    q : (M-1, nth) array
        Initial ``Q = P^2`` at the interior nodes (not modified).
    n_periods : int
        Whole periods to integrate; the period sums refer to the LAST period.
    inner_tol : float
        Stop the Newton/ADI iteration of a step when max |CN residual| <= inner_tol. A negative
        value means "exactly ``inner_max`` corrections per step, no test" (fixed-count mode).
    inner_max : int
        Maximum corrections per step.
    traj : (nsteps + 1, M-1, nth) array, optional
        Trajectory store, modified in place: on return ``traj[n]`` is Q at level n of the last
        period integrated (``traj[nsteps]`` its end state).
    use_traj : bool
        Predict each step's start from the trajectory ``traj`` holds on entry (a previous
        period from a nearby state): ``Q^{n+1} ~ traj[n+1] + (Q^n - traj[n])``, instead of the
        linear extrapolation from levels n-1, n (from the second period of a call on, the
        previous period's trajectory is used whenever ``traj`` is given). Changes only the
        iteration's starting point (the converged step is the same to ``inner_tol``); near
        periodic steady state it starts each step within the period-to-period change and saves
        corrections.

    Returns
    -------
    q_end : array
        Q after the last period.
    sums : dict of arrays, each (M-1, nth)
        Over the time levels n = 0..N-1 of the last period: ``"P"`` sum of P, ``"H3Q"`` sum of
        H^3 Q, ``"PdH"`` sum of P (H_{j+1/2} - H_{j-1/2}) (the torque integrand).
    stats : dict
        ``status`` (0 ok, 1 inner iteration did not converge, 2 Q <= 0 / not finite),
        ``inner_total`` corrections done, ``inner_peak`` largest in one step,
        ``inner_res`` largest final step residual.
    """
    q = np.array(q, dtype=float, copy=True)
    g, wr, wt = _geometry(prob)
    bn, bf = wave_phasors(prob)
    rn = prob.r_node[1:-1, None]
    dt = 2.0 * np.pi / prob.nsteps
    half = 0.5 * dt
    fixed = inner_tol < 0
    stats = {"status": STATUS_OK, "inner_total": 0, "inner_peak": 0, "inner_res": 0.0}
    sums = {}
    q_prev = q
    for _period in range(n_periods):
        sums = {name: np.zeros_like(q) for name in ("P", "H3Q", "PdH")}
        hn, cr0, ct0, wf = _levels(prob, 0, bn, bf)
        cr, ct = wr * cr0, wt * ct0
        for n in range(prob.nsteps):
            p = np.sqrt(q)
            sums["P"] += p
            sums["H3Q"] += hn * hn * hn * q
            sums["PdH"] += p * (-rn * (wf - np.roll(wf, 1))[None, :])
            cst = hn * p + half * apply_operator(q, cr, ct, g)
            h1, cr1, ct1, wf1 = _levels(prob, n + 1, bn, bf)
            cr, ct = wr * cr1, wt * ct1
            # radial system coefficients without the Newton diagonal D (fixed during the step)
            lo_r = -half * g * cr[:-1]
            up_r = -half * g * cr[1:]
            di_r = half * g * (cr[:-1] + cr[1:])
            lo_t = -half * np.roll(ct, 1, axis=1)
            up_t = -half * ct
            di_t = half * (ct + np.roll(ct, 1, axis=1))
            # initial guess: from the stored trajectory, else linear extrapolation from levels
            # n-1, n (plain Q^n at n = 0); Q^n itself if the guess is not positive
            if traj is not None and (use_traj or _period > 0):
                qn = traj[n + 1] + (q - traj[n])
            else:
                qn = q.copy() if n == 0 else 2.0 * q - q_prev
            if not np.min(qn) > 0.0:
                qn = q.copy()
            if traj is not None:
                traj[n] = q  # the old level n is not needed any more
            it = 0
            refresh, drift = True, 0.0
            while True:
                pq = np.sqrt(qn)
                res = cst + half * apply_operator(qn, cr, ct, g) - h1 * pq
                rmax = float(np.max(np.abs(res)))
                if fixed:
                    if it == inner_max:
                        break
                elif rmax <= inner_tol:
                    break
                elif it == inner_max or not np.isfinite(rmax):
                    stats["status"] = STATUS_INNER_NOT_CONVERGED
                    break
                if refresh:
                    # the Newton diagonal is frozen through the step's corrections (chord
                    # corrections on the exact residual: the C kernel factorises each shift's
                    # tridiagonal systems once per diagonal and reuses them) until CHORD_DRIFT
                    d = h1 / (2.0 * pq)
                    refresh = False
                if it == 0:
                    shifts = adi_shifts(d, di_r, di_t) if prob.nth > 1 else np.array([0.5])
                r = shifts[it % shifts.size]
                y = solve_tridiag_columns(lo_r, (r + 0.5) * d + di_r, up_r, res)
                if prob.nth > 1:
                    delta = solve_periodic_rows(lo_t, (r + 0.5) * d + di_t, up_t,
                                                (2.0 * r) * d * y)
                else:
                    delta = y  # one dimension: r = 1/2 is the exact Newton correction
                qn = qn + delta
                it += 1
                if not (np.all(np.isfinite(qn)) and np.min(qn) > 0.0):
                    stats["status"] = STATUS_NONPOSITIVE
                    break
                drift += float(np.max(np.abs(delta))) / float(np.min(qn))
                if drift > CHORD_DRIFT:
                    refresh, drift = True, 0.0
            stats["inner_total"] += it
            stats["inner_peak"] = max(stats["inner_peak"], it)
            stats["inner_res"] = max(stats["inner_res"], rmax)
            if stats["status"] != STATUS_OK:
                return qn, sums, stats
            q_prev, q, hn, wf = q, qn, h1, wf1
        if traj is not None:
            traj[prob.nsteps] = q
    return q, sums, stats
