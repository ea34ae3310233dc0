"""Squeeze-film simulator: lift and torque of the stator's wave on the air film (paper Eqs. 19-21).

Public API
----------
:func:`solve` one operating point -> :class:`SqueezeResult`;
:func:`radial_grid` the edge-clustered radial grid; :class:`SolverDidNotConverge`.

Model (details and validation in ``docs/simulator.md``): isothermal compressible Reynolds
equation on the annulus ``r_in <= r <= r_out``, ``p = p_a`` at both edges, periodic in theta, gap
``h = h0 - w(theta, t) R(r)`` with (the convention of docs/waves.md)
``w = Re{A_f e^{i(wt - k theta)} + A_b e^{i(wt + k theta)}}`` (A_f travels toward +theta).
``k = 0`` is uniform piston motion ``w = Re{(A_f + A_b) e^{iwt}}``.

Outputs are period averages at periodic steady state: lift ``F_L = int r (p - p_a) dr dtheta``
(Eq. 20, N, positive = pushes the rotor away from the stator), torque (Eq. 21)
``M = -int (h r / 2) dp/dtheta dr dtheta`` on a stationary rotor (N m, positive toward +theta,
counter-clockwise seen from the rotor). The Poiseuille shear pushes the rotor along the wave: a
forward wave (A_f, toward +theta) gives positive torque. With ``tangential_velocity=True`` the
traction of the stator surface's tangential bending velocity ``mu U_s / h`` is added (it opposes
the wave; the paper neglects it).

The numerical kernel is ``sim._squeeze`` (C); ``sim.squeeze_ref`` is the same scheme in NumPy.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from labctl.core.errors import CriterionNotMet, InputError
from sim import squeeze_ref
from sim.squeeze_ref import DiscreteProblem

SOLVER_VERSION = "squeeze-1"

#: smallest grids the solver accepts (coarser ones do not resolve the wave / edge layers)
MIN_NTH = 8
MIN_NR = 8
MIN_NSTEPS = 16


class SolverDidNotConverge(CriterionNotMet):
    """The periodic steady state (or one implicit time step) was not reached. Exit code 4.

    Attributes
    ----------
    diagnostics : dict
        ``periods`` used, ``residual`` reached (max |Delta Q| over one period), ``tol``,
        ``residual_history``, ``grid``, ``sigma``, ``status`` of the kernel.
    """

    def __init__(self, message: str, *, diagnostics: dict[str, Any], hint: str | None = None):
        super().__init__(message, hint=hint)
        self.diagnostics = diagnostics


@dataclass
class SqueezeResult:
    """Period-averaged squeeze-film forces at periodic steady state (SI units).

    Attributes
    ----------
    lift_N : float
        Eq. 20 over the whole annulus, N.
    torque_Nm : float
        Eq. 21 over the whole annulus (plus the tangential-velocity traction if requested),
        N m, positive toward +theta.
    mean_gauge_Pa : float
        lift / annulus area, Pa.
    converged : bool
        Always True for a returned result (failures raise :class:`SolverDidNotConverge`).
    wall_s : float
        Wall time of the whole call (including the error-estimate solve), s.
    periods : int
        Period-map evaluations (whole periods integrated) of the main solve.
    iterations : int
        Newton/ADI corrections summed over all time steps of the main solve.
    residual : float
        max |Q(tau + 2 pi) - Q(tau)| at the accepted state (Q = (p/p_a)^2).
    grid : dict
        ``nr`` radial intervals, ``nth`` theta nodes per wavelength, ``nsteps`` per period,
        ``edge_layer_m`` edge-layer width r_out sqrt(2/sigma), ``dr_min_m`` smallest spacing.
    error_estimate : float
        Relative discretisation error estimate, max of lift and torque (NaN if not computed).
    error_lift, error_torque : float
        The two relative estimates: Richardson (order 2) from a solve on a grid coarser by 2 in
        r, theta and time: ``|X - X_coarse| / (3 |X|)``. The torque estimate is 0 when the torque
        is zero by symmetry (a standing wave).
    sigma : float
        Squeeze number 12 mu omega r_out^2 / (p_a h0^2).
    torque_tangential_Nm : float
        The tangential-velocity part included in ``torque_Nm`` (0 unless requested).
    rho : ndarray
        Radial nodes r / r_out (nr + 1).
    mean_p : ndarray
        Period-mean p / p_a at the interior nodes, shape (nr - 1, nth).
    mean_h3p2 : ndarray
        Period mean of (h/h0)^3 (p/p_a)^2 at the interior nodes (validation identity).
    local_shear_Pa : ndarray
        Period- and theta-averaged Poiseuille shear -(h / 2r) dp/dtheta on the rotor at the
        interior radii ``rho[1:-1] * r_out``, Pa (positive toward +theta).
    state : dict
        The periodic states at tau = 0 (nondimensional Q = (p/p_a)^2 at the interior nodes)
        for a warm start of a neighbouring solve (``solve(..., initial=result)``): ``"rho"``,
        ``"q"`` of the main grid and ``"rho_c"``, ``"q_c"`` of the error estimate's coarse
        grid (absent without the estimate); ``"lu"``, ``"lu_c"``: (sigma, shape, the
        :class:`BlockTridiagonalLU` of S0) when the slow-mode preconditioner was used, which a
        warm-started neighbour on the same grid reuses (``REUSE_PRECOND``).
    """

    lift_N: float
    torque_Nm: float
    mean_gauge_Pa: float
    converged: bool
    wall_s: float
    periods: int
    iterations: int
    residual: float
    grid: dict
    error_estimate: float
    error_lift: float
    error_torque: float
    sigma: float
    torque_tangential_Nm: float = 0.0
    rho: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    mean_p: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)), repr=False)
    mean_h3p2: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)), repr=False)
    local_shear_Pa: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    state: dict = field(default_factory=dict, repr=False)

    def summary(self) -> dict[str, Any]:
        """JSON-ready scalars (no arrays)."""
        keys = ("lift_N", "torque_Nm", "mean_gauge_Pa", "converged", "wall_s", "periods",
                "iterations", "residual", "grid", "error_estimate", "error_lift",
                "error_torque", "sigma", "torque_tangential_Nm")
        return {key: getattr(self, key) for key in keys}


# ---------------------------------------------------------------------------------------------
# grid


def edge_layer_width(sigma: float) -> float:
    """Nondimensional edge-layer width sqrt(2 / sigma) (times r_out gives metres)."""
    return math.sqrt(2.0 / sigma)


def radial_grid(rho_in: float, nr: int, sigma: float, edge_fraction: float = 0.5) -> np.ndarray:
    """Radial nodes in [rho_in, 1] clustered at both edges (nondimensional, r / r_out).

    The nodes equidistribute the monitor ``1 + a (exp(-x/d) + exp(-(L - x)/d))`` with
    ``d = sqrt(2/sigma)`` the edge-layer width, ``L = 1 - rho_in``, and ``a`` chosen so that
    about ``edge_fraction`` of the intervals lie in the two edge layers.

    Parameters
    ----------
    rho_in : float
        r_in / r_out, in (0, 1).
    nr : int
        Number of intervals (nr + 1 nodes).
    sigma : float
        Squeeze number.
    edge_fraction : float
        Target share of intervals inside the edge layers (0 gives a uniform grid).

    Returns
    -------
    ndarray, shape (nr + 1,)
    """
    length = 1.0 - rho_in
    d = edge_layer_width(sigma)
    a = edge_fraction * length / (2.0 * d * (1.0 - edge_fraction)) if edge_fraction > 0 else 0.0

    def cumulative(x: np.ndarray) -> np.ndarray:
        return x + a * d * ((1.0 - np.exp(-x / d)) + (np.exp(-(length - x) / d)
                                                      - math.exp(-length / d)))

    target = np.linspace(0.0, 1.0, nr + 1) * float(cumulative(np.array(length)))
    lo = np.zeros(nr + 1)
    hi = np.full(nr + 1, length)
    for _ in range(64):  # bisection: robust, and 64 halvings reach machine precision
        mid = 0.5 * (lo + hi)
        below = cumulative(mid) < target
        lo = np.where(below, mid, lo)
        hi = np.where(below, hi, mid)
    x = 0.5 * (lo + hi)
    x[0], x[-1] = 0.0, length
    rho = rho_in + x
    rho[-1] = 1.0
    return rho


#: the same grid for the main solve, its error estimate and a table chain's neighbours: the
#: bisection costs ~1 ms, so keep the last few
_radial_grid_cached = functools.lru_cache(maxsize=32)(radial_grid)


def default_grid(sigma: float, amplitude_ratio: float, k: int) -> tuple[int, int, int]:
    """Default (nr, nth, nsteps) for lift and torque within ~1 % (see docs/simulator.md).

    ``amplitude_ratio`` = max |w R| / h0 (the peak gap closure).
    """
    del sigma, amplitude_ratio  # one grid covers the bench's range (docs/simulator.md table)
    return 32, (1 if k == 0 else 24), 48


# ---------------------------------------------------------------------------------------------
# input validation


def _finite(name: str, value: Any) -> None:
    if not np.all(np.isfinite(np.asarray(value, dtype=complex))):
        raise InputError(f"{name} = {value!r} is not a finite number",
                         hint=f"give {name} as a finite number in SI units")


def _positive(name: str, value: Any, unit: str) -> None:
    ok = isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool)
    if not ok:
        raise InputError(f"{name} = {value!r} is not a number ({unit})",
                         hint=f"give {name} as a positive number in {unit}")
    _finite(name, value)
    if value <= 0:
        raise InputError(f"{name} = {value!r} {unit} must be positive",
                         hint=f"give {name} > 0 in {unit}")


def _profile(radial_profile: Any, r_in: float, r_out: float) -> Callable[[np.ndarray], np.ndarray]:
    """Turn ``radial_profile`` into R(r) (metres in, dimensionless out)."""
    if radial_profile is None:
        return lambda r: np.ones_like(r)
    if callable(radial_profile):
        fn = radial_profile
    else:
        try:
            r_s, v_s = (np.asarray(a, dtype=float) for a in radial_profile)
        except (TypeError, ValueError) as exc:
            raise InputError(
                "radial_profile must be a callable R(r) or a pair (r_samples_m, R_samples)",
                hint="e.g. radial_profile=(np.linspace(r_in, r_out, 11), R_values)") from exc
        if r_s.ndim != 1 or r_s.shape != v_s.shape or r_s.size < 2:
            raise InputError("radial_profile: r and R samples must be 1-D arrays of equal length"
                             " >= 2", hint="pass (r_samples_m, R_samples)")
        if not (np.all(np.isfinite(r_s)) and np.all(np.isfinite(v_s))):
            raise InputError("radial_profile contains NaN or inf", hint="pass finite samples")
        if np.any(np.diff(r_s) <= 0):
            raise InputError("radial_profile: r samples must be strictly increasing",
                             hint="sort the samples by radius")
        tol = 1e-9 * r_out
        if r_s[0] > r_in + tol or r_s[-1] < r_out - tol:
            raise InputError(
                f"radial_profile covers r = {r_s[0]:g}..{r_s[-1]:g} m, not the whole annulus "
                f"{r_in:g}..{r_out:g} m", hint="sample R(r) from r_in to r_out")

        def fn(r: np.ndarray) -> np.ndarray:
            return np.interp(r, r_s, v_s)

    def checked(r: np.ndarray) -> np.ndarray:
        v = np.asarray(fn(r), dtype=float)
        if v.shape != r.shape or not np.all(np.isfinite(v)):
            raise InputError("radial_profile returned non-finite values or the wrong shape",
                             hint="R(r) must map an array of radii to finite values")
        return v

    return checked


def _as_amplitude(name: str, value: Any) -> complex:
    try:
        z = complex(value)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} = {value!r} is not a number (metres, real or complex)",
                         hint=f"give {name} in metres, e.g. 2e-6") from exc
    _finite(name, z)
    return z


@dataclass(frozen=True)
class _Setup:
    """Validated, nondimensionalised inputs."""

    r_in: float
    r_out: float
    h0: float
    k: int
    omega: float
    mu: float
    pa: float
    sigma: float
    af: complex  # / h0
    ab: complex
    profile: Callable[[np.ndarray], np.ndarray]
    closure: float  # max |R w| / h0


def _setup(r_in, r_out, h0, af, ab, k, freq, mu, pa, radial_profile) -> _Setup:
    for name, value, unit in (("r_in", r_in, "m"), ("r_out", r_out, "m"), ("h0", h0, "m"),
                              ("freq", freq, "Hz"), ("mu", mu, "Pa s"), ("pa", pa, "Pa")):
        _positive(name, value, unit)
    if r_in >= r_out:
        raise InputError(f"r_in = {r_in:g} m must be smaller than r_out = {r_out:g} m",
                         hint="the annulus is r_in < r < r_out")
    if isinstance(k, bool) or not isinstance(k, (int, np.integer, float)) or not (
            np.isfinite(k) and float(k) == int(k) and k >= 0):
        raise InputError(f"k = {k!r} must be a non-negative integer (nodal diameters)",
                         hint="the wave must be periodic around the annulus; k = 0 is piston "
                              "motion")
    k = int(k)
    af_c = _as_amplitude("af", af)
    ab_c = _as_amplitude("ab", ab)
    profile = _profile(radial_profile, r_in, r_out)
    r_check = np.linspace(r_in, r_out, 1001)
    rmax = float(np.max(np.abs(profile(r_check))))
    wmax = abs(af_c + ab_c) if k == 0 else abs(af_c) + abs(ab_c)
    closure = rmax * wmax / h0
    if closure >= 1.0:
        raise InputError(
            f"the gap closes: peak wave amplitude {rmax * wmax:g} m (|af| + |ab| times max R) "
            f">= h0 = {h0:g} m (parameters af, ab, h0)",
            hint="the squeeze film needs h > 0 everywhere: reduce af/ab or raise h0")
    omega = 2.0 * math.pi * freq
    sigma = 12.0 * mu * omega * r_out**2 / (pa * h0**2)
    return _Setup(float(r_in), float(r_out), float(h0), k, omega, float(mu), float(pa), sigma,
                  af_c / h0, ab_c / h0, profile, closure)


def _grid_counts(s: _Setup, nr, nth, nsteps) -> tuple[int, int, int]:
    dnr, dnth, dns = default_grid(s.sigma, s.closure, s.k)
    nr = dnr if nr is None else nr
    nth = dnth if nth is None else nth
    nsteps = dns if nsteps is None else nsteps
    for name, value in (("nr", nr), ("nth", nth), ("nsteps", nsteps)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise InputError(f"{name} = {value!r} must be a positive integer",
                             hint=f"omit {name} to use the default grid")
    if s.k == 0:
        nth = 1  # axisymmetric: one theta node
    elif nth < MIN_NTH:
        raise InputError(f"nth = {nth} theta nodes per wavelength are too few to resolve the "
                         f"wave (minimum {MIN_NTH})", hint="use nth >= 16 (default)")
    if nr < MIN_NR:
        raise InputError(f"nr = {nr} radial intervals are too few (minimum {MIN_NR})",
                         hint="use nr >= 32; the default clusters points at both edges")
    if nsteps < MIN_NSTEPS:
        raise InputError(f"nsteps = {nsteps} time steps per period are too few (minimum "
                         f"{MIN_NSTEPS})", hint="use nsteps >= 64 (default)")
    return int(nr), int(nth), int(nsteps)


def _discrete(s: _Setup, nr: int, nth: int, nsteps: int, n_wavelengths: int = 1,
              edge_fraction: float = 0.5) -> DiscreteProblem:
    rho = _radial_grid_cached(s.r_in / s.r_out, nr, s.sigma, edge_fraction).copy()
    layer = edge_layer_width(s.sigma)
    dr_min = float(np.min(np.diff(rho)))
    if dr_min > layer:
        raise InputError(
            f"nr = {nr} radial intervals do not resolve the edge layers (smallest spacing "
            f"{dr_min * s.r_out:.3g} m > layer width {layer * s.r_out:.3g} m)",
            hint="increase nr (the default grid resolves them)")
    r_m = rho * s.r_out
    r_node = s.profile(r_m)
    r_face = s.profile(0.5 * (r_m[1:] + r_m[:-1]))
    if s.k == 0:
        n_th_total, dtheta, dphi = 1, 2.0 * math.pi, 0.0
    else:
        n_th_total = nth * n_wavelengths
        dtheta = 2.0 * math.pi / (s.k * nth)
        dphi = 2.0 * math.pi / nth
    return DiscreteProblem(rho, r_node, r_face, n_th_total, dtheta, dphi, s.sigma, s.af, s.ab,
                           nsteps)


# ---------------------------------------------------------------------------------------------
# kernels and the periodic-steady-state driver


def c_kernel_available() -> bool:
    """True when the compiled kernel ``sim._squeeze`` can be imported."""
    try:
        from sim import _squeeze  # noqa: F401
    except ImportError:
        return False
    return True


def period_map(prob: DiscreteProblem, q: np.ndarray, n_periods: int = 1,
               inner_tol: float = 1e-11, inner_max: int = 30, kernel: str = "c",
               traj: np.ndarray | None = None, use_traj: bool = False):
    """Integrate whole periods from ``Q = q``: same contract as :func:`sim.squeeze_ref.period_map`.

    ``kernel`` is ``"c"`` (sim._squeeze, GIL released) or ``"numpy"`` (sim.squeeze_ref).
    ``traj`` (C-contiguous float64, shape ``(nsteps + 1,) + prob.shape``, in/out) and
    ``use_traj``: the trajectory predictor (see :func:`sim.squeeze_ref.period_map`).
    """
    if traj is not None and (traj.shape != (prob.nsteps + 1,) + prob.shape
                             or traj.dtype != np.float64 or not traj.flags.c_contiguous):
        raise ValueError("traj must be a C-contiguous float64 array of shape (nsteps + 1, "
                         "M - 1, nth)")
    if kernel == "numpy":
        return squeeze_ref.period_map(prob, q, n_periods, inner_tol, inner_max, traj, use_traj)
    if kernel != "c":
        raise InputError(f"kernel = {kernel!r} must be 'c' or 'numpy'")
    from sim import _squeeze

    qc = np.array(q, dtype=np.float64, order="C", copy=True)
    sums = {name: np.zeros_like(qc) for name in ("P", "H3Q", "PdH")}
    status, total, peak, res = _squeeze.period_map(
        np.ascontiguousarray(prob.rho, dtype=np.float64),
        np.ascontiguousarray(prob.r_node, dtype=np.float64),
        np.ascontiguousarray(prob.r_face, dtype=np.float64),
        qc, sums["P"], sums["H3Q"], sums["PdH"], int(prob.nth), float(prob.dtheta),
        float(prob.dphi), float(prob.sigma), float(prob.af.real), float(prob.af.imag),
        float(prob.ab.real), float(prob.ab.imag), int(prob.nsteps), int(n_periods),
        float(inner_tol), int(inner_max),
        *(() if traj is None else (traj, int(bool(use_traj)))))  # the plain call without
    stats = {"status": status, "inner_total": total, "inner_peak": peak, "inner_res": res}
    return qc, sums, stats


@dataclass
class SteadyState:
    """Outcome of :func:`periodic_steady_state` (nondimensional)."""

    q: np.ndarray
    sums: dict
    periods: int
    iterations: int
    residual: float
    history: list
    precond: Any = None  # the SlowModePreconditioner built (None without one)


def initial_state(prob: DiscreteProblem) -> np.ndarray:
    """Starting guess for Q at tau = 0: ambient pressure."""
    return np.ones(prob.shape)


def slow_mode_operator(prob: DiscreteProblem, q: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Period-mean flux response to a mass perturbation (the slow-mode model), in blocks.

    At large squeeze numbers the slowest modes of the period map are perturbations of the gas
    mass ``m = P H`` that stay nearly constant through a period (the mean pressure diffusing in
    from the open edges). A perturbation ``dm`` changes Q at level n by ``2 P^n dm / H^n``; with
    Boyle's law over the period (``P^n H^n = m``, the infinite-sigma anchor) that is
    ``2 m dm / (H^n)^2``, and the mass gained over one period is ``2 pi S dm`` with

        S = (1/N) sum_n A(H^n) diag(2 m / (H^n)^2),

    the period mean of the discrete operator of :func:`sim.squeeze_ref.apply_operator`
    (``m`` from the state ``q`` at tau = 0; ``dm = 0`` on both edges). ``m`` only scales the
    columns, ``S = S0 diag(m)``: without ``q`` this returns ``S0`` (``m = 1``), which
    :class:`SlowModePreconditioner` factorises once per solve.

    Returns
    -------
    lower, diag, upper : arrays (ni, nth), (ni, nth, nth), (ni, nth)
        S as a block-tridiagonal matrix over the radial index: row block i is
        ``lower[i] * dm[i-1] + diag[i] @ dm[i] + upper[i] * dm[i+1]`` (the radial couplings
        are diagonal in theta; ``lower[0]`` and ``upper[-1]`` multiply the edges' zeros).
    """
    g, wr, wt = squeeze_ref._geometry(prob)
    bn, bf = squeeze_ref.wave_phasors(prob)
    n = prob.nsteps
    tau = 2.0 * np.pi * np.arange(n) / n
    e_re, e_im = np.cos(tau)[:, None], np.sin(tau)[:, None]
    wn = e_re * bn.real - e_im * bn.imag  # (N, nth)
    wf = e_re * bf.real - e_im * bf.imag
    rn = prob.r_node[1:-1][None, :, None]
    hn = 1.0 - rn * wn[:, None, :]  # (N, ni, nth)
    hr = 1.0 - prob.r_face[None, :, None] * wn[:, None, :]  # (N, M, nth)
    ht = 1.0 - rn * wf[:, None, :]
    m = np.ones(prob.shape) if q is None else np.sqrt(q) * hn[0]
    v = 2.0 * m[None] / (hn * hn)  # dQ^n / dm
    cr = hr * hr * hr
    ct = ht * ht * ht
    ni, nth = prob.shape
    # radial face f (0..ni) between interior nodes f-1 (left) and f (right):
    # flux_f = crr_f dm_f - crl_f dm_{f-1}, row i = g_i (flux_{i+1} - flux_i)
    crl = np.zeros((ni + 1, nth))
    crr = np.zeros((ni + 1, nth))
    crl[1:] = np.mean(cr[:, 1:] * v, axis=0)
    crr[:-1] = np.mean(cr[:, :-1] * v, axis=0)
    crl *= wr
    crr *= wr
    gi = g[:, 0][:, None]
    lower = gi * crl[:-1]
    upper = gi * crr[1:]
    diag = np.zeros((ni, nth, nth))
    jj = np.arange(nth)
    diag[:, jj, jj] = -gi * (crl[1:] + crr[:-1])
    if nth > 1:  # theta face j+1/2: ft_j = ctr_j dm_{j+1} - ctl_j dm_j, row j += ft_j - ft_{j-1}
        ctl = wt * np.mean(ct * v, axis=0)
        ctr = wt * np.mean(ct * np.roll(v, -1, axis=2), axis=0)
        diag[:, jj, jj] += -ctl - np.roll(ctr, 1, axis=1)
        diag[:, jj, (jj + 1) % nth] += ctr
        diag[:, jj, (jj - 1) % nth] += np.roll(ctl, 1, axis=1)
    return lower, diag, upper


def block_tridiagonal_matvec(lower: np.ndarray, diag: np.ndarray, upper: np.ndarray,
                             x: np.ndarray) -> np.ndarray:
    """``S x`` for the blocks of :func:`slow_mode_operator` (x of shape (ni, nth))."""
    out = np.einsum("ijk,ik->ij", diag, x)
    out[1:] += lower[1:] * x[:-1]
    out[:-1] += upper[:-1] * x[1:]
    return out


class BlockTridiagonalLU:
    """Block Thomas factorisation of a block-tridiagonal matrix with diagonal off-blocks.

    No pivoting between blocks: ``-S`` is a weighted diffusion operator (weakly diagonally
    dominant, strictly in the rows next to the edges), for which block elimination is stable.
    Cost: ni inversions of nth x nth blocks (~1 ms for 31 x 32), a solve 2 ni block products.
    NumPy only: the solver needs no SciPy (whose import costs ~0.4 s per process).
    """

    def __init__(self, lower: np.ndarray, diag: np.ndarray, upper: np.ndarray):
        ni = diag.shape[0]
        self.lower = lower
        self.inv = np.empty_like(diag)
        self.cprime = np.empty_like(diag)  # M_i^-1 U_i
        for i in range(ni):
            block = diag[i] if i == 0 else diag[i] - lower[i][:, None] * self.cprime[i - 1]
            self.inv[i] = np.linalg.inv(block)
            self.cprime[i] = self.inv[i] * upper[i][None, :]

    def solve(self, b: np.ndarray) -> np.ndarray:
        """x with S x = b (b of shape (ni, nth))."""
        ni = b.shape[0]
        y = np.empty_like(b)
        y[0] = self.inv[0] @ b[0]
        for i in range(1, ni):
            y[i] = self.inv[i] @ (b[i] - self.lower[i] * y[i - 1])
        for i in range(ni - 2, -1, -1):
            y[i] -= self.cprime[i] @ y[i + 1]
        return y


class SlowModePreconditioner:
    """Approximate inverse of ``I - dPhi/dQ`` (period map Phi) from the slow-mode model.

    With the model of :func:`slow_mode_operator` the slow modes gain ``2 pi S dm`` of mass per
    period, so the mass correction that cancels a period residual ``f`` (in Q) is
    ``dm = -(2 pi S)^-1 H f / (2 P)``; fast modes are left to the period map itself (they decay
    within a period). ``__call__(x, f)`` returns ``f + (2 P / H) dm`` (all at tau = 0, S for
    the mass of ``x``; one factorisation of ``S0`` per problem, ~1-2 ms). It is
    exact for neither, and only a preconditioner: the accepted state is still the fixed point
    of the period map to ``tol``.
    """

    def __init__(self, prob: DiscreteProblem, lu: BlockTridiagonalLU | None = None):
        bn, _ = squeeze_ref.wave_phasors(prob)
        self.h = 1.0 - prob.r_node[1:-1, None] * bn.real[None, :]  # H at tau = 0
        # S0: S = S0 diag(m); a neighbour's factorisation may be passed (REUSE_PRECOND)
        self.lu = BlockTridiagonalLU(*slow_mode_operator(prob)) if lu is None else lu

    def __call__(self, x: np.ndarray, f: np.ndarray) -> np.ndarray:
        p = np.sqrt(x)
        m = p * self.h  # the mass of the state x: S's columns scale with it
        dm = self.lu.solve(self.h * f / (2.0 * p)) / (2.0 * np.pi * m)
        return f - (2.0 * p / self.h) * dm


#: squeeze numbers above which the slow-mode preconditioner is used (below it the slowest
#: modes decay within a few periods and the model, built on Boyle's law, does not help:
#: measured at 30 um, sigma 2.4e3, closure 0.9, it took 23 periods against 17 without)
PRECOND_MIN_SIGMA = 3000.0
#: inexact periods: step tolerance = max(inner_tol, INEXACT_FACTOR * last period residual),
#: at most INEXACT_MAX (1e-3 saved more corrections but cost Anderson periods at closure 0.9)
INEXACT_FACTOR = 1e-5
INEXACT_MAX = 1e-6
#: the first period of the "precond" driver is integrated at the step tolerance INEXACT_MAX
#: too (no start is a periodic state to 1e-6, and the period is never the accepted one)
FIRST_PERIOD_INEXACT = True
#: periods after which a preconditioned iteration that has not converged drops the model
#: (plain Anderson from there; never needed on the bench's range, a safety net)
PRECOND_GIVE_UP = 60


def periodic_steady_state(prob: DiscreteProblem, *, tol: float = 1e-9, max_periods: int = 400,
                          accel: str = "precond", depth: int = 8, kernel: str = "c",
                          inner_tol: float | None = None, inner_max: int = 40,
                          q0: np.ndarray | None = None,
                          precond_lu: BlockTridiagonalLU | None = None) -> SteadyState:
    """Fixed point ``Q = Phi(Q)`` of the period map, accelerated.

    Parameters
    ----------
    prob : DiscreteProblem
    tol : float
        Accept when max |Phi(Q) - Q| <= tol (Q = (p/p_a)^2), on a period integrated with the
        step tolerance ``inner_tol``.
    max_periods : int
        Period-map evaluations allowed before :class:`SolverDidNotConverge`.
    accel : {"precond", "anderson", "none"}
        ``"precond"`` (default): Anderson acceleration (type II, ``depth`` last differences,
        safeguarded to Q > 0) of the period map preconditioned by the slow-mode model
        (:class:`SlowModePreconditioner`, for sigma >= ``PRECOND_MIN_SIGMA``), inexact periods
        while far from the fixed point (step tolerance ``max(inner_tol, 1e-5 residual)``, at
        most 1e-6; the first period at 1e-6, ``FIRST_PERIOD_INEXACT``) and each step started
        from the previous period's trajectory. The same fixed
        point as ``"anderson"`` (the previous solver: plain Anderson, exact periods, linear
        extrapolation) to the tolerance; ``"none"`` is period-after-period integration.
    kernel : {"c", "numpy"}
    inner_tol, inner_max
        Step-iteration tolerance (default tol / 20, at most 1e-11) and cap.
    q0 : array, optional
        Starting state (default ambient pressure), e.g. a neighbouring solution.
    precond_lu : BlockTridiagonalLU, optional
        A factorisation of the slow-mode operator S0 to precondition with (a neighbour's, same
        grid and sigma) instead of building one; only the iterations change.
    """
    if accel not in ("precond", "anderson", "none"):
        raise InputError(f"accel = {accel!r} must be 'precond', 'anderson' or 'none'")
    if inner_tol is None:
        inner_tol = min(1e-11, tol / 20.0)
    x = initial_state(prob) if q0 is None else np.array(q0, dtype=float)
    new = accel == "precond"
    precond = None
    use_pc = new and prob.sigma >= PRECOND_MIN_SIGMA
    traj = np.empty((prob.nsteps + 1,) + prob.shape) if new else None
    use_traj = False
    history: list[float] = []
    d_f: list[np.ndarray] = []
    d_g: list[np.ndarray] = []
    f_prev = g_prev = None
    last_good: np.ndarray | None = None
    restarted = False
    iterations = 0
    for periods in range(1, max_periods + 1):
        step_tol = inner_tol
        if new and history:
            step_tol = max(inner_tol, min(INEXACT_MAX, INEXACT_FACTOR * history[-1]))
        elif new and FIRST_PERIOD_INEXACT:
            step_tol = max(inner_tol, INEXACT_MAX)
        g, sums, stats = period_map(prob, x, 1, step_tol, inner_max, kernel, traj, use_traj)
        iterations += stats["inner_total"]
        if stats["status"] != squeeze_ref.STATUS_OK:
            if new and last_good is None and q0 is not None and not restarted:
                # the given start (a neighbour, a coarser grid) is too far: start from ambient
                history.append(float("inf"))
                x = initial_state(prob)
                restarted = True
                continue
            if new and last_good is not None and x is not last_good:
                # an extrapolated state the steps cannot follow: restart from the last period
                history.append(float("inf"))
                x = last_good
                d_f.clear()
                d_g.clear()
                f_prev = g_prev = None
                use_traj = False
                continue
            why = {1: f"a time step's Newton/ADI iteration missed {step_tol:g} in {inner_max} "
                      "corrections", 2: "the pressure became non-positive or non-finite"}
            raise SolverDidNotConverge(
                f"squeeze-film solver failed in period {periods}: "
                f"{why.get(stats['status'], 'kernel error')}",
                diagnostics={"periods": periods, "status": stats["status"],
                             "inner_res": stats["inner_res"], "residual_history": history,
                             "grid": _grid_dict(prob), "sigma": prob.sigma},
                hint="refine the grid (nsteps, nr), or reduce the amplitude")
        use_traj = new
        last_good = g
        f = g - x
        res = float(np.max(np.abs(f)))
        history.append(res)
        if res <= tol and step_tol <= inner_tol:
            return SteadyState(x, sums, periods, iterations, res, history, precond)
        if accel == "none" or depth <= 0:
            x = g
            continue
        if use_pc and periods >= PRECOND_GIVE_UP:
            use_pc = False
            d_f.clear()
            d_g.clear()
            f_prev = g_prev = None
        if use_pc:
            if precond is None:
                precond = SlowModePreconditioner(prob, precond_lu)
            f = precond(x, f)
            g = x + f
        if f_prev is not None:
            d_f.append(f - f_prev)
            d_g.append(g - g_prev)
            if len(d_f) > depth:
                d_f.pop(0)
                d_g.pop(0)
        f_prev, g_prev = f, g
        if d_f:
            mat_f = np.stack([v.ravel() for v in d_f], axis=1)
            gamma = np.linalg.lstsq(mat_f, f.ravel(), rcond=1e-12)[0]
            x_new = g - (np.stack([v.ravel() for v in d_g], axis=1) @ gamma).reshape(g.shape)
        else:
            x_new = g
        # safeguard: a mixed state must stay physical (Q > 0); else restart plainly
        if not (np.all(np.isfinite(x_new)) and np.min(x_new) > 0.05):
            x_new = g if (np.all(np.isfinite(g)) and np.min(g) > 0.05) else last_good
            d_f.clear()
            d_g.clear()
            f_prev = g_prev = None
        x = x_new
    raise SolverDidNotConverge(
        f"squeeze-film solver did not reach periodic steady state in {max_periods} periods "
        f"(residual {history[-1]:.3g} > tol {tol:.3g})",
        diagnostics={"periods": max_periods, "residual": history[-1], "tol": tol,
                     "residual_history": history, "grid": _grid_dict(prob),
                     "sigma": prob.sigma, "status": 0},
        hint="raise max_periods or tol, or refine the grid")


def _grid_dict(prob: DiscreteProblem) -> dict:
    return {"nr": int(prob.rho.size - 1), "nth": int(prob.nth), "nsteps": int(prob.nsteps)}


# ---------------------------------------------------------------------------------------------
# forces


def _forces(s: _Setup, prob: DiscreteProblem, ss: SteadyState, n_wavelengths: int,
            tangential_velocity: bool, plate_thickness: float) -> tuple[float, float, float]:
    """Dimensional (lift N, Poiseuille torque N m, tangential torque N m), whole annulus."""
    rho = prob.rho
    n = prob.nsteps
    vol = 0.5 * (rho[2:] - rho[:-2])  # radial trapezoid weights of the interior nodes
    w_rho = (rho[1:-1] * vol)[:, None]
    copies = (s.k / n_wavelengths) if s.k > 0 else 1.0  # sectors in the full annulus
    mean_p = ss.sums["P"] / n
    lift = s.pa * s.r_out**2 * prob.dtheta * copies * float(np.sum(w_rho * (mean_p - 1.0)))
    torque = (0.5 * s.h0 * s.pa * s.r_out**2 * copies
              * float(np.sum(w_rho * ss.sums["PdH"] / n)))
    tang = 0.0
    if tangential_velocity and s.k > 0:
        tang = copies * _tangential_torque(s, prob, plate_thickness)
    return lift, torque, tang


def _tangential_torque(s: _Setup, prob: DiscreteProblem, thickness: float) -> float:
    """Torque of the traction mu U_s / h in one domain, U_s = -(t/2) d^2 (w R)/(dx dt).

    With x = r theta, phi = k theta: U_s = -(t/2) (omega h0 k / r) R Re{i e^{i tau} B'(phi)},
    B' = dB/dphi; torque = int r (mu U_s / h) r dr dtheta (trapezoid in r over all nodes,
    periodic sums in theta and tau: the integrand is smooth and periodic there).
    """
    rho = prob.rho
    phi = np.arange(prob.nth) * prob.dphi
    bp = -1j * prob.af * np.exp(-1j * phi) + 1j * prob.ab * np.exp(1j * phi)
    b = prob.af * np.exp(-1j * phi) + prob.ab * np.exp(1j * phi)
    m = max(prob.nsteps, 64)
    tau = 2.0 * np.pi * np.arange(m) / m
    e = np.exp(1j * tau)[:, None]
    wav = np.real(e * b[None, :])  # (m, nth)
    dwav = np.real(1j * e * bp[None, :])
    r_node = prob.r_node
    h = 1.0 - r_node[None, :, None] * wav[:, None, :]  # (m, nr+1, nth)
    integrand = np.mean(r_node[None, :, None] * dwav[:, None, :] / h, axis=0)  # (nr+1, nth)
    f = rho[:, None] * integrand
    radial = np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(rho)[:, None], axis=0)  # trapezoid
    total = float(np.sum(radial)) * prob.dtheta
    return -s.mu * 0.5 * thickness * s.omega * s.k * s.r_out**2 * total


# ---------------------------------------------------------------------------------------------
# the public entry point


def solve(r_in: float, r_out: float, h0: float, af: complex, ab: complex, k: int, freq: float,
          mu: float = 1.81e-5, pa: float = 101325.0, nr: int | None = None,
          nth: int | None = None, radial_profile: Any = None, tangential_velocity: bool = False,
          tol: float = 1e-9, *, nsteps: int | None = None, error_estimate: bool = True,
          plate_thickness: float = 5e-3, full_annulus: bool = False, max_periods: int = 400,
          accel: str = "precond", kernel: str = "c",
          edge_fraction: float = 0.5, initial: SqueezeResult | None = None) -> SqueezeResult:
    """Period-averaged squeeze-film lift and torque at periodic steady state.

    Parameters
    ----------
    r_in, r_out : float
        Annulus radii, m (0 < r_in < r_out).
    h0 : float
        Mean gap, m.
    af, ab : complex or float
        Forward / backward wave amplitudes, m:
        ``w = Re{af e^{i(wt - k th)} + ab e^{i(wt + k th)}}``.
    k : int
        Nodal diameters (>= 0); 0 = piston motion of amplitude ``af + ab``.
    freq : float
        Excitation frequency, Hz.
    mu, pa : float
        Gas viscosity (Pa s) and ambient pressure (Pa).
    nr, nth, nsteps : int, optional
        Radial intervals (edge-clustered grid), theta nodes per wavelength, time steps per
        period. Defaults from :func:`default_grid` (~1 % on lift and torque).
    radial_profile : callable or (r_samples, R_samples), optional
        Radial mode shape R(r) (default 1: the tapered annulus), sampled values interpolated
        linearly.
    tangential_velocity : bool
        Add the traction of the stator surface's tangential bending velocity for a plate of
        ``plate_thickness`` (m).
    tol : float
        Periodic-steady-state tolerance on max |Delta Q| over one period.
    error_estimate : bool
        Also solve on a grid coarser by 2 (about 1/8 of the cost) for a Richardson estimate.
    full_annulus : bool
        Solve all k wavelengths instead of one (for validation: identical result).
    max_periods, accel, kernel
        Driver controls (see :func:`periodic_steady_state`).
    edge_fraction : float
        Share of radial intervals in the edge layers (:func:`radial_grid`); 0 = uniform grid.
    initial : SqueezeResult, optional
        A neighbouring solution (e.g. the previous node of a table) whose periodic states
        start this solve's iterations (interpolated if the grids differ; with the error
        estimate, the main grid starts from the neighbour's state plus the coarse grid's change
        from the neighbour to this point). Only the start changes: the result is the same
        fixed point to the tolerance ``tol``.

    Returns
    -------
    SqueezeResult

    Raises
    ------
    labctl.core.errors.InputError
        Invalid parameter (the message names it).
    SolverDidNotConverge
        Periodic steady state not reached (diagnostics attached).
    """
    t0 = time.perf_counter()
    s = _setup(r_in, r_out, h0, af, ab, k, freq, mu, pa, radial_profile)
    _positive("tol", tol, "(dimensionless)")
    if tangential_velocity:
        _positive("plate_thickness", plate_thickness, "m")
    nr_, nth_, ns_ = _grid_counts(s, nr, nth, nsteps)
    n_wl = s.k if (full_annulus and s.k > 0) else 1
    if not (isinstance(edge_fraction, (int, float)) and 0.0 <= edge_fraction < 0.95):
        raise InputError(f"edge_fraction = {edge_fraction!r} must be in [0, 0.95)",
                         hint="0 gives a uniform radial grid, 0.5 is the default")
    prob = _discrete(s, nr_, nth_, ns_, n_wl, edge_fraction)
    prob_c = _coarse_problem(s, nr_, nth_, ns_, edge_fraction) if error_estimate else None
    warm = initial.state if (initial is not None and accel == "precond" and n_wl == 1) else {}
    state: dict[str, np.ndarray] = {"rho": prob.rho}
    q0 = _transfer(warm["q"], warm["rho"], prob) if "q" in warm else None
    ss_c = None
    if prob_c is not None:
        # the error estimate's coarse solve first: its state (interpolated) starts the main
        # solve unless a neighbour's does
        q0_c = _transfer(warm["q_c"], warm["rho_c"], prob_c) if "q_c" in warm else None
        ss_c = periodic_steady_state(prob_c, tol=tol, max_periods=max_periods, accel=accel,
                                     kernel=kernel, q0=q0_c,
                                     precond_lu=_neighbour_lu(warm, "lu_c", prob_c))
        state.update(rho_c=prob_c.rho, q_c=ss_c.q)
        if ss_c.precond is not None:
            state["lu_c"] = (prob_c.sigma, prob_c.shape, ss_c.precond.lu)
        if q0 is None and accel == "precond" and n_wl == 1:
            q0 = _transfer(ss_c.q, prob_c.rho, prob)
        elif q0 is not None and q0_c is not None:
            # the neighbour's fine state plus the coarse grid's change from the neighbour
            # to this point: the grids' own difference cancels
            dq = _transfer_delta(ss_c.q - q0_c, prob_c.rho, prob)
            if dq is not None and np.min(q0 + dq) > 0.05:
                q0 = q0 + dq
    ss = periodic_steady_state(prob, tol=tol, max_periods=max_periods, accel=accel,
                               kernel=kernel, q0=q0, precond_lu=_neighbour_lu(warm, "lu", prob))
    state["q"] = ss.q
    if ss.precond is not None:
        state["lu"] = (prob.sigma, prob.shape, ss.precond.lu)
    lift, torque, tang = _forces(s, prob, ss, n_wl, tangential_velocity, plate_thickness)
    err_l = err_t = float("nan")
    if error_estimate:
        err_l, err_t = _richardson(s, prob_c, ss_c, lift, torque)
    area = math.pi * (s.r_out**2 - s.r_in**2)
    layer = edge_layer_width(s.sigma) * s.r_out
    grid = {"nr": nr_, "nth": nth_, "nsteps": ns_, "edge_layer_m": layer,
            "dr_min_m": float(np.min(np.diff(prob.rho))) * s.r_out}
    return SqueezeResult(
        lift_N=lift, torque_Nm=torque + tang, mean_gauge_Pa=lift / area, converged=True,
        wall_s=time.perf_counter() - t0, periods=ss.periods, iterations=ss.iterations,
        residual=ss.residual, grid=grid,
        error_estimate=max(err_l, err_t) if error_estimate else float("nan"),
        error_lift=err_l, error_torque=err_t, sigma=s.sigma, torque_tangential_Nm=tang,
        rho=prob.rho, mean_p=ss.sums["P"] / prob.nsteps, mean_h3p2=ss.sums["H3Q"] / prob.nsteps,
        local_shear_Pa=_local_shear(s, prob, ss), state=state)


#: start a warm solve's slow-mode preconditioner from its neighbour's factorisation of S0 (same
#: grid and squeeze number) instead of building its own
REUSE_PRECOND = True


def _neighbour_lu(warm: dict, key: str, prob: DiscreteProblem) -> BlockTridiagonalLU | None:
    """The neighbour's S0 factorisation when it was made for this grid and squeeze number."""
    if not REUSE_PRECOND or key not in warm:
        return None
    sigma, shape, lu = warm[key]
    return lu if (shape == prob.shape and sigma == prob.sigma) else None


def _transfer(q: np.ndarray, rho: np.ndarray, prob: DiscreteProblem,
              check: bool = True) -> np.ndarray | None:
    """A state ``q`` on radial nodes ``rho`` (one wavelength) moved onto ``prob``'s grid.

    Linear interpolation in rho (Q = 1 at both edges), trigonometric in theta; None when the
    domains do not match (a full annulus) or the result is not a usable start (Q <= 0.05).
    """
    if q.shape[1] == prob.nth:
        q_th = q
    elif prob.nth > 1 and q.shape[1] > 1 and prob.nth % q.shape[1] == 0:
        coef = np.fft.rfft(q, axis=1)
        q_th = np.fft.irfft(coef * (prob.nth / q.shape[1]), n=prob.nth, axis=1)
    else:
        return None
    if q.shape[0] == prob.shape[0] and np.array_equal(rho, prob.rho):
        out = q_th
    else:
        full = np.vstack([np.ones((1, q_th.shape[1])), q_th, np.ones((1, q_th.shape[1]))])
        out = np.stack([np.interp(prob.rho[1:-1], rho, full[:, j])
                        for j in range(q_th.shape[1])], axis=1)
    out = np.ascontiguousarray(out)
    return out if (not check or (np.all(np.isfinite(out)) and np.min(out) > 0.05)) else None


def _transfer_delta(dq: np.ndarray, rho: np.ndarray, prob: DiscreteProblem) -> np.ndarray | None:
    """A change of state (zero on both edges) moved onto ``prob``'s grid like :func:`_transfer`."""
    moved = _transfer(dq + 1.0, rho, prob, check=False)
    return None if moved is None else moved - 1.0


def _local_shear(s: _Setup, prob: DiscreteProblem, ss: SteadyState) -> np.ndarray:
    """Theta- and period-averaged Poiseuille shear at the interior radii, Pa."""
    if s.k == 0:
        return np.zeros(prob.rho.size - 2)
    extent = prob.nth * prob.dtheta
    pdh = ss.sums["PdH"].sum(axis=1) / prob.nsteps
    return s.h0 * s.pa * pdh / (2.0 * prob.rho[1:-1] * s.r_out * extent)


def _coarse_problem(s: _Setup, nr: int, nth: int, ns: int,
                    edge_fraction: float) -> DiscreteProblem | None:
    """The error estimate's grid, coarser by 2 in r, theta and time (None if it cannot
    resolve the edge layers: no estimate)."""
    nr_c = max(nr // 2, MIN_NR)
    nth_c = 1 if s.k == 0 else max(nth // 2, MIN_NTH)
    ns_c = max(ns // 2, MIN_NSTEPS)
    try:
        return _discrete(s, nr_c, nth_c, ns_c, 1, edge_fraction)
    except InputError:
        return None


def _richardson(s: _Setup, prob_c: DiscreteProblem | None, ss_c: SteadyState | None,
                lift: float, torque: float) -> tuple[float, float]:
    """Relative error estimates of lift and torque from a grid coarser by 2 (order 2)."""
    if prob_c is None or ss_c is None:
        return float("nan"), float("nan")
    lift_c, torque_c, _ = _forces(s, prob_c, ss_c, 1, False, 0.0)
    err_l = abs(lift - lift_c) / (3.0 * abs(lift)) if lift != 0 else float("inf")
    # torque that vanishes by symmetry (standing wave) is exact: compare with the lift x lever
    scale = abs(lift) * s.r_out * 1e-9
    if abs(torque) <= scale and abs(torque_c) <= scale:
        err_t = 0.0
    else:
        err_t = abs(torque - torque_c) / (3.0 * max(abs(torque), scale))
    return err_l, err_t


@dataclass(frozen=True)
class Equilibrium:
    """Where the film's lift balances a rotor's weight (``labctl sim lift-curve``).

    Attributes
    ----------
    h_m : float
        Equilibrium gap, m (NaN if the weight is outside the lift curve's range).
    stiffness_N_per_m : float
        Film stiffness -dF_L/dh at the equilibrium, N/m (NaN without an equilibrium).
    note : str
        Why there is no equilibrium in range ("" when there is one).
    """

    h_m: float
    stiffness_N_per_m: float
    note: str = ""


def levitation_equilibrium(gaps: Any, lift: Any, weight: float, **solver: Any) -> Equilibrium:
    """The gap where the lift equals ``weight`` (N), from a lift curve and the solver.

    Parameters
    ----------
    gaps, lift : array
        Increasing gaps (m) and the lift at each (N), e.g. from :func:`solve`.
    weight : float
        The rotor's weight m g, N.
    **solver
        :func:`solve` arguments other than ``h0`` (geometry, wave, fluid, grid).
    """
    gaps = np.asarray(gaps, float)
    lift = np.asarray(lift, float)
    # lift falls with the gap: bracket m g, then refine with a root solve on the solver itself
    above = np.nonzero(lift >= weight)[0]
    if above.size == 0:
        return Equilibrium(math.nan, math.nan,
                           f"the weight {weight:.4g} N exceeds the largest lift {lift.max():.4g} N")
    if above[-1] == gaps.size - 1:
        return Equilibrium(math.nan, math.nan, f"the weight {weight:.4g} N is below the lift at "
                           f"--h-max ({lift[-1]:.4g} N)")
    from scipy.optimize import brentq

    i = int(above[-1])

    def excess(log_h: float) -> float:
        return solve(h0=math.exp(log_h), error_estimate=False, **solver).lift_N - weight

    h_eq = math.exp(brentq(excess, math.log(gaps[i]), math.log(gaps[i + 1]), xtol=1e-6))
    d = 0.01 * h_eq
    up = solve(h0=h_eq + d, error_estimate=False, **solver).lift_N
    dn = solve(h0=h_eq - d, error_estimate=False, **solver).lift_N
    return Equilibrium(h_eq, -(up - dn) / (2 * d))
