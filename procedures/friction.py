"""Steady-speed friction fits (paper Eq. 29, Figs. 14-15) and the rotor's dead zone.

At steady speed w the rotor's torque balance (Eq. 29; docs/paper.md, docs/sweep.md) is

    c0 sign(w) + c1 w + c2 sign(w) w^2 = M(u)

with c0 the bearing's Coulomb friction [N m], c1 the viscous (air Couette) drag [N m s/rad]
and c2 the aerodynamic drag [N m s^2/rad^2]. Two fits of it are made here:

* **The paper's proxy** (section 4.2.2): SWR^-1 stands in for the torque,
  ``SWR^-1 = alpha0 + alpha1 w + alpha2 sign(w) w^2``, fitted per direction (the rotating
  points with w > 0, and those with w < 0, separately; alpha0 then carries the sign of the
  direction). :func:`drag_only` is the Fig. 15 dashed curve, ``alpha2 sign(w) w^2``: the
  paper's "preserving only the quadratic term" (no Coulomb, no viscous part). The fit is
  constrained to physical coefficients (``d alpha0, alpha1, alpha2 >= 0`` for direction d;
  :data:`PROXY_BOUNDS`, issue 15); the unconstrained least squares is kept as a diagnostic.
* **Physical units**: M(u) from a squeeze-film model for the wave measured at each u and
  the levitation gap where the model's lift carries the rotor's weight
  (:func:`levitation_torque`), then ordinary least squares for c0, c1, c2 over the rotating
  points of both directions (:func:`fit_physical`).

Uncertainties are the ordinary least-squares ones: ``cov = s^2 (X^T X)^-1`` with
``s^2 = RSS / (n - 3)``, i.e. they come from the scatter about the fit, not from an assumed
noise level; with n = 3 points there is no scatter estimate and the sigmas are NaN.
Systematic errors (a sensor gain error g biases |A|^2 and so M by ~2 g; a wrong rotor mass
moves the gap) are not in them.

Only numpy; the film model is passed in as a callable (procedures never import ``sim``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from labctl.core.errors import InputError

G_ACCEL = 9.80665
#: Gap search range for the levitation equilibrium, m.
GAP_RANGE_M = (0.5e-6, 5e-3)

#: ``film(af_m, ab_m, gap_m) -> (lift_N, torque_Nm)``, broadcasting over arrays.
FilmModel = Callable[[Any, Any, Any], tuple[Any, Any]]


# --------------------------------------------------------------------------------------------
# least squares
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LinearFit:
    """An ordinary least-squares fit ``y = X beta``.

    Attributes
    ----------
    coef, sigma : ndarray
        Coefficients and their standard uncertainties (NaN when n <= p).
    cov : ndarray
        Covariance of the coefficients, ``s^2 (X^T X)^-1``.
    n : int
        Points used.
    rms : float
        RMS residual (root of RSS / n), in the units of y.
    """

    coef: np.ndarray
    sigma: np.ndarray
    cov: np.ndarray
    n: int
    rms: float


def _ols(X: np.ndarray, y: np.ndarray) -> LinearFit:
    """Ordinary least squares with its covariance (:class:`LinearFit`)."""
    n, p = X.shape
    # scale the columns so the condition number reflects the data, not the units
    scale = np.sqrt(np.sum(X * X, axis=0))
    scale[scale == 0] = 1.0
    Xs = X / scale
    coef_s, _res, rank, sv = np.linalg.lstsq(Xs, y, rcond=None)
    if rank < p:
        raise InputError(f"Eq. 29 fit: the {n} points do not determine {p} coefficients "
                         "(degenerate speeds)", hint="measure more u values outside the dead "
                         "zone (--points, --u-min/--u-max)")
    coef = coef_s / scale
    resid = y - X @ coef
    rss = float(resid @ resid)
    # (X^T X)^-1 in the scaled basis from the SVD
    _u, s, vt = np.linalg.svd(Xs, full_matrices=False)
    inv = (vt.T / s**2) @ vt
    s2 = rss / (n - p) if n > p else math.nan
    cov = s2 * inv / np.outer(scale, scale)
    sigma = np.sqrt(np.abs(np.diag(cov))) if n > p else np.full(p, math.nan)
    return LinearFit(coef, sigma, cov, n, math.sqrt(rss / n))


def _nonneg_ls(X: np.ndarray, y: np.ndarray) -> tuple[LinearFit, tuple[bool, ...]]:
    """Least squares ``y = X beta`` subject to ``beta >= 0``, and which betas are at 0.

    Exact by enumeration of the active sets (p is 3 here: 8 sub-problems): the convex
    problem's optimum is the ordinary least squares on its free columns (those with
    beta > 0), which is feasible, and no feasible candidate has less RSS; so the feasible
    candidate of least RSS is the optimum (among equal RSS the one with more free columns).

    Uncertainties: for a free coefficient, the ordinary least-squares sigma of the model
    with the bound coefficients fixed at 0 (``s^2 = RSS / (n - p_free)``: conditional on
    the active set); for a coefficient at its bound NaN, since a symmetric sigma about a
    bound is meaningless (the caller says "at the bound" instead).
    """
    n, p = X.shape
    full = _ols(X, y)                       # raises when X does not determine beta
    if np.all(full.coef >= 0):
        return full, (False,) * p
    best: tuple[float, int, np.ndarray] | None = None
    for mask in range(1 << p):
        free = [j for j in range(p) if mask >> j & 1]
        beta = np.zeros(p)
        if free:
            beta[free] = np.linalg.lstsq(X[:, free], y, rcond=None)[0]
            if np.any(beta[free] < 0):
                continue
        resid = y - X @ beta
        rss = float(resid @ resid)
        if best is None or (rss, -len(free)) < (best[0], -int(np.sum(best[2] > 0))):
            best = (rss, mask, beta)
    assert best is not None                 # beta = 0 is always feasible
    rss, mask, beta = best
    free = [j for j in range(p) if mask >> j & 1]
    at_bound = tuple(not (mask >> j & 1) for j in range(p))
    sigma = np.full(p, math.nan)
    cov = np.full((p, p), math.nan)
    if free:
        sub = _ols(X[:, free], y)
        beta[free] = sub.coef
        if sub.n > len(free):
            sigma[free] = sub.sigma
            cov[np.ix_(free, free)] = sub.cov
    resid = y - X @ beta
    return LinearFit(beta, sigma, cov, n, math.sqrt(float(resid @ resid) / n)), at_bound


# --------------------------------------------------------------------------------------------
# the paper's proxy: SWR^-1 against speed, per direction
# --------------------------------------------------------------------------------------------
#: The proxy's physical bounds, per direction d: ``d alpha0 >= 0``, ``alpha1 >= 0``,
#: ``alpha2 >= 0``. Why: SWR^-1 is the torque divided by a positive amplitude factor
#: (``M = c_T(h) SWR^-1 (|A_f| + |A_b|)^2``), so it has the sign of M, and each term of the
#: steady torque balance is a dissipation that opposes the motion: the bearing's Coulomb
#: friction (power c0 |w|, so the intercept alpha0 has the sign of the direction), the
#: viscous air drag (c1 w^2: alpha1 >= 0) and the aerodynamic drag (c2 |w|^3: alpha2 >= 0).
#: None of them can push the rotor. With these signs SWR^-1 grows with |w| on each branch,
#: so the Fig. 15 curve cannot fold back; a negative unconstrained alpha1 (the amplitude
#: factor changes along u: docs/sweep.md) is the proxy's failure, not a physical drag.
PROXY_BOUNDS = "d alpha0 >= 0, alpha1 >= 0, alpha2 >= 0"
PROXY_NAMES = ("alpha0", "alpha1", "alpha2")
#: The run file's word that its ``proxy`` numbers are the constrained ones.
PROXY_NOTE = ("proxy: least squares constrained to physical coefficients "
              f"({PROXY_BOUNDS}) since issue 15; run files without proxy_fit_constrained "
              "stored the unconstrained fit under 'proxy'. proxy_unconstrained: the "
              "unconstrained fit, a diagnostic only")


@dataclass(frozen=True)
class ProxyFit:
    """``SWR^-1 = alpha0 + alpha1 w + alpha2 sign(w) w^2`` for one direction of rotation.

    Attributes
    ----------
    direction : int
        +1 (w > 0) or -1 (w < 0).
    alpha, sigma : tuple of 3 floats
        alpha0 [1], alpha1 [s/rad], alpha2 [s^2/rad^2] and their standard uncertainties
        (NaN for a coefficient at its bound, see ``at_bound``).
    n : int
        Rotating points of that direction used.
    rms : float
        RMS residual in SWR^-1.
    speed_range : tuple of 2 floats
        Smallest and largest |w| fitted, rad/s.
    constrained : bool
        Fitted within :data:`PROXY_BOUNDS` (False: the unconstrained diagnostic).
    at_bound : tuple of str
        Names of the coefficients held at their bound 0 by the constraint.
    """

    direction: int
    alpha: tuple[float, ...]
    sigma: tuple[float, ...]
    n: int
    rms: float
    speed_range: tuple[float, float]
    constrained: bool = False
    at_bound: tuple[str, ...] = ()

    @property
    def unphysical(self) -> tuple[str, ...]:
        """Names of the coefficients outside :data:`PROXY_BOUNDS` (wrong sign)."""
        signs = (self.direction, 1, 1)
        return tuple(n for n, a, g in zip(PROXY_NAMES, self.alpha, signs, strict=True)
                     if g * a < 0)

    def __call__(self, w: Any) -> np.ndarray:
        """The fitted SWR^-1 at speeds ``w`` (rad/s)."""
        w = np.asarray(w, float)
        a0, a1, a2 = self.alpha
        return a0 + a1 * w + a2 * np.sign(w) * w * w

    def as_dict(self) -> dict[str, Any]:
        out = {"alpha0": self.alpha[0], "alpha1": self.alpha[1], "alpha2": self.alpha[2],
               "alpha0_sigma": self.sigma[0], "alpha1_sigma": self.sigma[1],
               "alpha2_sigma": self.sigma[2], "points": self.n, "rms": self.rms,
               "speed_range_rad_s": list(self.speed_range), "constrained": self.constrained}
        if self.constrained:
            out["at_bound"] = list(self.at_bound)
        else:
            # the diagnostic: which coefficients have an unphysical sign (the constrained
            # fit's differ in sign from them: 0 at the bound)
            out["unphysical"] = list(self.unphysical)
            out["sign_differs"] = bool(self.unphysical)
        return out


def fit_proxy(speed: Any, swr_inv: Any, direction: int, *,
              constrained: bool = True) -> ProxyFit:
    """Fit the paper's Eq. 29 proxy to the points of one direction.

    With ``constrained`` (the default) the coefficients are kept within
    :data:`PROXY_BOUNDS` (non-negative least squares on the columns ``d, w, d w^2``); a
    coefficient held at 0 is named in ``at_bound`` and has a NaN sigma. Without it:
    ordinary least squares (the diagnostic, which may come out unphysical).

    Parameters
    ----------
    speed : array
        Steady speeds of the rotating points, rad/s (points of the other direction and
        stopped points must already be left out, or are ignored here by sign).
    swr_inv : array
        Signed inverse standing-wave ratio at those points.
    direction : int
        +1 or -1: which sign of speed to fit.

    Raises
    ------
    InputError
        Fewer than 3 rotating points in that direction.
    """
    w = np.asarray(speed, float)
    s = np.asarray(swr_inv, float)
    d = 1 if direction > 0 else -1
    sel = (np.sign(w) == d) & np.isfinite(w) & np.isfinite(s)
    n = int(np.sum(sel))
    if n < 3:
        raise InputError(f"Eq. 29 proxy fit, direction {d:+d}: {n} rotating points, need >= 3",
                         hint="widen the u range or add points (--points)")
    ws, ss = w[sel], s[sel]
    # columns for (d alpha0, alpha1, alpha2): all three >= 0 when physical
    X = np.stack([np.full(n, float(d)), ws, np.sign(ws) * ws * ws], axis=1)
    aw = np.abs(ws)
    rng = (float(aw.min()), float(aw.max()))
    if constrained:
        f, bound = _nonneg_ls(X, ss)
        names = tuple(nm for nm, b in zip(PROXY_NAMES, bound, strict=True) if b)
    else:
        f, names = _ols(X, ss), ()
    alpha = (d * float(f.coef[0]), float(f.coef[1]), float(f.coef[2]))
    return ProxyFit(d, alpha, tuple(float(v) for v in f.sigma), n, f.rms, rng,
                    constrained, names)


def drag_only(fit: ProxyFit, w: Any) -> np.ndarray:
    """The Fig. 15 dashed curve: only the quadratic (drag) term, ``alpha2 sign(w) w^2``."""
    w = np.asarray(w, float)
    return fit.alpha[2] * np.sign(w) * w * w


# --------------------------------------------------------------------------------------------
# physical units: M(u) from the film model at the levitation gap
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Levitation:
    """The film model's state for the measured waves at each u.

    Attributes
    ----------
    gap_m : ndarray
        Equilibrium gap (lift = m g), m; NaN where the rotor touches down.
    torque_nm : ndarray
        Film torque M at that gap (Eq. 21), N m, positive toward +theta; NaN where touched.
    touched : ndarray of bool
        No gap in :data:`GAP_RANGE_M` gives enough lift.
    """

    gap_m: np.ndarray
    torque_nm: np.ndarray
    touched: np.ndarray


def levitation_torque(film: FilmModel, af_m: Any, ab_m: Any, mass_kg: float, *,
                      g: float = G_ACCEL, gap_range: tuple[float, float] = GAP_RANGE_M,
                      grid_points: int = 96, iterations: int = 40) -> Levitation:
    """Gap where the film lifts the rotor, and the film torque there, for each wave.

    Parameters
    ----------
    film : callable
        ``film(af_m, ab_m, gap_m) -> (lift_N, torque_Nm)`` broadcasting over arrays (e.g.
        ``sim.film.film_forces`` with the stator and drive frequency bound by the caller).
        Lift must fall with the gap (it does for a squeeze film).
    af_m, ab_m : array
        Measured forward and backward wave amplitudes (complex or magnitudes), m.
    mass_kg : float
        Rotor mass, kg (the bench file's ``[rotor] mass_kg``).
    g : float
        Gravitational acceleration, m/s^2.
    gap_range : (float, float)
        Gaps searched, m.
    grid_points, iterations : int
        Log-spaced bracketing grid, then bisection steps in log(gap) (40 steps shrink the
        bracket below 1e-9 of a grid step).

    Returns
    -------
    Levitation
    """
    if not mass_kg > 0:
        raise InputError(f"rotor mass {mass_kg!r} kg must be > 0",
                         hint="set [rotor] mass_kg in the bench file")
    af = np.abs(np.atleast_1d(np.asarray(af_m))).astype(float)
    ab = np.abs(np.atleast_1d(np.asarray(ab_m))).astype(float)
    weight = mass_kg * g
    gaps = np.geomspace(gap_range[0], gap_range[1], grid_points)
    lift, _ = film(af[:, None], ab[:, None], gaps[None, :])
    lift = np.asarray(lift, float).reshape(af.size, gaps.size)
    above = lift >= weight
    touched = ~above[:, 0] | ~((af > 0) | (ab > 0))
    # first grid gap with too little lift (lift falls with the gap); all above -> last gap
    j = np.where(above.all(axis=1), gaps.size - 1, np.argmin(above, axis=1))
    j = np.clip(j, 1, gaps.size - 1)
    lo = np.log(gaps[j - 1])
    hi = np.log(gaps[j])
    ok = ~touched & ~above.all(axis=1)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        lm, _ = film(af, ab, np.exp(mid))
        up = np.asarray(lm, float) >= weight
        lo = np.where(up, mid, lo)
        hi = np.where(up, hi, mid)
    gap = np.where(ok, np.exp(0.5 * (lo + hi)), np.where(touched, math.nan, gaps[-1]))
    safe = np.where(np.isfinite(gap), gap, gaps[-1])
    _, torque = film(af, ab, safe)
    torque = np.where(touched, math.nan, np.asarray(torque, float))
    return Levitation(gap, torque, touched)


@dataclass(frozen=True)
class PhysicalFit:
    """Eq. 29 in physical units: ``c0 sign(w) + c1 w + c2 sign(w) w^2 = M``.

    Attributes
    ----------
    c0, c1, c2 : float
        N m, N m s/rad, N m s^2/rad^2.
    sigma : tuple of 3 floats
        Their standard uncertainties.
    cov : ndarray
        Covariance matrix (3 x 3).
    n : int
        Rotating points used.
    rms_nm : float
        RMS torque residual, N m.
    direction : int
        0 for the joint fit of both directions, else the direction fitted alone.
    """

    c0: float
    c1: float
    c2: float
    sigma: tuple[float, ...]
    cov: np.ndarray
    n: int
    rms_nm: float
    direction: int = 0

    def torque(self, w: Any) -> np.ndarray:
        """Friction plus drag torque at steady speed ``w`` (rad/s), N m."""
        w = np.asarray(w, float)
        return self.c0 * np.sign(w) + self.c1 * w + self.c2 * np.sign(w) * w * w

    def speed(self, torque_nm: Any) -> np.ndarray:
        """Steady speed for an applied torque (rad/s; 0 where |M| <= c0: no rotation)."""
        m = np.asarray(torque_nm, float)
        excess = np.maximum(np.abs(m) - self.c0, 0.0)
        if self.c2 > 0:
            w = (-self.c1 + np.sqrt(self.c1 ** 2 + 4 * self.c2 * excess)) / (2 * self.c2)
        else:
            w = excess / self.c1 if self.c1 > 0 else np.zeros_like(excess)
        return np.sign(m) * w

    def as_dict(self) -> dict[str, Any]:
        return {"c0_Nm": self.c0, "c1_Nms": self.c1, "c2_Nms2": self.c2,
                "c0_sigma_Nm": self.sigma[0], "c1_sigma_Nms": self.sigma[1],
                "c2_sigma_Nms2": self.sigma[2], "points": self.n, "rms_Nm": self.rms_nm}


def fit_physical(speed: Any, torque_nm: Any, direction: int = 0) -> PhysicalFit:
    """Least-squares c0, c1, c2 from steady speeds and the torques that drove them.

    Parameters
    ----------
    speed : array
        Steady speeds of rotating points, rad/s (stopped points must be left out).
    torque_nm : array
        Film torque at each point, N m (NaN points are ignored).
    direction : int
        0: both directions together (c0 sign(w) is odd, so each direction constrains it);
        +1 / -1: that direction alone.
    """
    w = np.asarray(speed, float)
    m = np.asarray(torque_nm, float)
    sel = np.isfinite(w) & np.isfinite(m) & (w != 0)
    if direction:
        sel &= np.sign(w) == (1 if direction > 0 else -1)
    n = int(np.sum(sel))
    if n < 3:
        raise InputError(f"Eq. 29 fit in physical units: {n} usable rotating points, need >= 3",
                         hint="widen the u range or add points (--points)")
    ws, ms = w[sel], m[sel]
    X = np.stack([np.sign(ws), ws, np.sign(ws) * ws * ws], axis=1)
    f = _ols(X, ms)
    c0, c1, c2 = (float(v) for v in f.coef)
    return PhysicalFit(c0, c1, c2, tuple(float(v) for v in f.sigma), f.cov, n, f.rms,
                       int(np.sign(direction)))


# --------------------------------------------------------------------------------------------
# dead zone
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DeadZone:
    """The u interval around u = 0 where the rotor does not turn (bearing stiction).

    Attributes
    ----------
    u : tuple of 2 floats or None
        Estimated limits: midway between the outermost stopped point and the first rotating
        point beyond it on each side (the true edge lies within half a grid step of it); an
        edge with no rotating point beyond it is the stopped point itself. None: no
        stopped point near u = 0.
    stopped_u : tuple of 2 floats or None
        The outermost stopped points of that interval.
    resolution : float
        Half the largest grid step around the edges, in u.
    by_pass : list of dict
        The same per pass (``pass``, ``u``, ``stopped_u``), for an up-and-down sweep whose
        passes approach each edge from rest and from rotation (stiction vs Coulomb: the
        hysteresis).
    """

    u: tuple[float, float] | None
    stopped_u: tuple[float, float] | None
    resolution: float
    by_pass: list[dict[str, Any]] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {"dead_zone_u": list(self.u) if self.u else None,
                "stopped_u": list(self.stopped_u) if self.stopped_u else None,
                "resolution_u": self.resolution, "by_pass": self.by_pass}


def _zone(u: np.ndarray, stopped: np.ndarray) -> tuple[tuple[float, float] | None,
                                                        tuple[float, float] | None, float]:
    """Dead zone of one set of points (any order): the run of stopped points nearest u = 0."""
    order = np.argsort(u)
    us, st = u[order], stopped[order]
    if not st.any():
        return None, None, math.nan
    # the contiguous run of stopped points (in u) closest to u = 0
    runs: list[tuple[int, int]] = []
    i = 0
    while i < us.size:
        if st[i]:
            j = i
            while j + 1 < us.size and st[j + 1]:
                j += 1
            runs.append((i, j))
            i = j + 1
        else:
            i += 1

    def dist(r: tuple[int, int]) -> float:
        a, b = us[r[0]], us[r[1]]
        return 0.0 if a <= 0 <= b else min(abs(a), abs(b))

    a, b = min(runs, key=dist)
    lo = 0.5 * (us[a] + us[a - 1]) if a > 0 else float(us[a])
    hi = 0.5 * (us[b] + us[b + 1]) if b + 1 < us.size else float(us[b])
    steps = np.diff(us)
    res = 0.5 * float(np.max(steps)) if steps.size else math.nan
    return (float(lo), float(hi)), (float(us[a]), float(us[b])), res


def dead_zone(u: Any, speed: Any, stop_speed_rad_s: float,
              passes: Sequence[int] | np.ndarray | None = None) -> DeadZone:
    """Find the dead zone: stopped points (|w| <= ``stop_speed_rad_s``) around u = 0.

    With several passes (an up-and-down sweep) the reported zone is the widest one (the
    union of the passes' zones): approached from rest, an edge shows the breakaway torque,
    approached from rotation only the Coulomb friction; the controller must overcome the
    first. Each pass's own zone is in ``by_pass``.
    """
    u = np.asarray(u, float)
    w = np.asarray(speed, float)
    stopped = np.abs(w) <= stop_speed_rad_s
    p = np.zeros(u.size, int) if passes is None else np.asarray(passes, int)
    by_pass = []
    lows, highs, slo, shi, res = [], [], [], [], []
    for k in sorted(set(p.tolist())):
        sel = p == k
        zu, zs, r = _zone(u[sel], stopped[sel])
        by_pass.append({"pass": k, "u": list(zu) if zu else None,
                        "stopped_u": list(zs) if zs else None})
        if zu is not None and zs is not None:
            lows.append(zu[0])
            highs.append(zu[1])
            slo.append(zs[0])
            shi.append(zs[1])
            res.append(r)
    if not lows:
        return DeadZone(None, None, math.nan, by_pass)
    return DeadZone((min(lows), max(highs)), (min(slo), max(shi)), max(res), by_pass)


# --------------------------------------------------------------------------------------------
# everything a sweep gives
# --------------------------------------------------------------------------------------------
@dataclass
class FrictionResult:
    """The fits of one sweep (see :func:`fit_sweep`)."""

    dead_zone: DeadZone
    used: np.ndarray                     # bool per point: rotating, steady (fit points)
    proxy: dict[int, ProxyFit | None]    # constrained to PROXY_BOUNDS
    physical: PhysicalFit | None
    physical_by_direction: dict[int, PhysicalFit | None]
    levitation: Levitation | None
    notes: list[str] = field(default_factory=list)
    #: the ordinary least-squares proxy fits: a diagnostic only (may be unphysical)
    proxy_unconstrained: dict[int, ProxyFit | None] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """JSON-able: dead zone, proxy fits per direction, physical fits (SI units)."""
        def key(d: int) -> str:
            return "+1" if d > 0 else "-1"

        out: dict[str, Any] = {
            "dead_zone_u": list(self.dead_zone.u) if self.dead_zone.u else None,
            "dead_zone": self.dead_zone.as_dict(),
            "fit_points": int(np.sum(self.used)),
            "proxy": {key(d): (f.as_dict() if f is not None else None)
                      for d, f in self.proxy.items()},
            # the stored proxy numbers changed with issue 15: say so (older run files have
            # neither key, and their "proxy" is the unconstrained fit)
            "proxy_fit_constrained": True,
            "proxy_fit_note": PROXY_NOTE,
            "proxy_unconstrained": {key(d): (f.as_dict() if f is not None else None)
                                    for d, f in self.proxy_unconstrained.items()},
            "physical": self.physical.as_dict() if self.physical is not None else None,
            "physical_by_direction": {key(d): (f.as_dict() if f is not None else None)
                                      for d, f in self.physical_by_direction.items()},
            "notes": list(self.notes),
        }
        if self.levitation is not None:
            gap = self.levitation.gap_m[np.isfinite(self.levitation.gap_m)]
            out["gap_range_m"] = [float(gap.min()), float(gap.max())] if gap.size else None
        return out

    def entry(self, **extra: Any) -> dict[str, Any] | None:
        """The bench-state ``friction`` value (None without a physical fit): c0, c1, c2 and
        their sigmas (N m, N m s, N m s^2), ``dead_zone_u``, the proxy fits, ``method``."""
        f = self.physical
        if f is None:
            return None
        return {"c0": f.c0, "c1": f.c1, "c2": f.c2, "c0_sigma": f.sigma[0],
                "c1_sigma": f.sigma[1], "c2_sigma": f.sigma[2],
                "units": {"c0": "N m", "c1": "N m s/rad", "c2": "N m s^2/rad^2"},
                "dead_zone_u": list(self.dead_zone.u) if self.dead_zone.u else None,
                "method": "Eq. 29, film torque at the levitation gap, least squares",
                "proxy": {("+1" if d > 0 else "-1"): (p.as_dict() if p is not None else None)
                          for d, p in self.proxy.items()},
                "proxy_fit_constrained": True,
                **extra}


def fit_sweep(data: dict[str, Any], stop_speed_rad_s: float, *,
              film: FilmModel | None = None, mass_kg: float | None = None) -> FrictionResult:
    """Dead zone, the proxy fit per direction and (with ``film``) the physical fit.

    Parameters
    ----------
    data : dict of arrays
        The sweep's points (``u``, ``speed``, ``steady``, ``pass_index``, ``swr_inv``,
        ``A_f``, ``A_b``).
    stop_speed_rad_s : float
        |w| at or below this counts as stopped.
    film : callable, optional
        Squeeze-film model ``film(af_m, ab_m, gap_m) -> (lift_N, torque_Nm)``; without it
        only the proxy is fitted.
    mass_kg : float, optional
        Rotor mass for the levitation gap (required with ``film``).

    A fit that cannot be made (too few rotating points) is None, with the reason in
    ``notes``; only points that reached steady state are fitted.
    """
    u = np.asarray(data["u"], float)
    w = np.asarray(data["speed"], float)
    steady = np.asarray(data.get("steady", np.ones(u.size, bool)), bool)
    passes = np.asarray(data.get("pass_index", np.zeros(u.size, int)), int)
    notes: list[str] = []
    dz = dead_zone(u, w, stop_speed_rad_s, passes)
    if dz.u is None:
        notes.append("no stopped point near u = 0: the dead zone is narrower than the grid")
    if not steady.all():
        bad = ", ".join(f"{v:+.3f}" for v in u[~steady])
        notes.append(f"not steady within the timeout (left out of the fits): u = {bad}")
    used = steady & (np.abs(w) > stop_speed_rad_s) & np.isfinite(w)
    proxy: dict[int, ProxyFit | None] = {}
    free: dict[int, ProxyFit | None] = {}
    swr = np.asarray(data["swr_inv"], float)
    for d in (1, -1):
        try:
            proxy[d] = fit_proxy(w[used], swr[used], d)
            diag = fit_proxy(w[used], swr[used], d, constrained=False)
        except InputError as exc:
            proxy[d] = free[d] = None
            notes.append(exc.message)
            continue
        free[d] = diag
        if diag.unphysical:
            vals = ", ".join(f"{nm} = {diag.alpha[PROXY_NAMES.index(nm)]:.3g}"
                             for nm in diag.unphysical)
            notes.append(f"proxy fit, direction {d:+d}: the unconstrained least squares "
                         f"gives {vals} (unphysical); the proxy reported is constrained "
                         f"({PROXY_BOUNDS}), the unconstrained one is kept as a diagnostic "
                         "(proxy_unconstrained)")
    lev = None
    phys = None
    by_dir: dict[int, PhysicalFit | None] = {}
    if film is not None:
        if mass_kg is None:
            raise InputError("the physical Eq. 29 fit needs the rotor mass ([rotor] mass_kg)")
        lev = levitation_torque(film, data["A_f"], data["A_b"], float(mass_kg))
        if np.any(lev.touched & used):
            notes.append("the film model does not lift the rotor at some rotating points "
                         "(touch-down): left out of the physical fit")
        ok = used & np.isfinite(lev.torque_nm)
        try:
            phys = fit_physical(w[ok], lev.torque_nm[ok])
        except InputError as exc:
            notes.append(exc.message)
        for d in (1, -1):
            try:
                by_dir[d] = fit_physical(w[ok], lev.torque_nm[ok], d)
            except InputError:
                by_dir[d] = None
    return FrictionResult(dz, used, proxy, phys, by_dir, lev, notes, free)
