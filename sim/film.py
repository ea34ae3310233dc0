"""Squeeze-film lift and torque for the emulator: the solver's table, and an analytic surrogate.

The emulator's plant asks one function, :func:`film_forces`, for the period-averaged lift
and torque of the stator's k wave on the rotor. Within the range of the Reynolds solver's
shipped table (``sim/table.py``) the answer is the solver's; outside it, it is this
module's surrogate: the isothermal Reynolds
equation (paper Eq. 19) expanded to second order in the wave amplitude, with the radial
edge layers resolved exactly by a 1-D boundary-value problem (no strip approximation), and
the pressure-rise limit of infinite squeeze number for the finite-amplitude correction of
the lift. docs/bench.md ("Squeeze film") carries the derivation; the short form:

* Gap ``h = h0 - w``, ``w = Re{A_f e^{i(wt - k theta)} + A_b e^{i(wt + k theta)}}``
  (docs/waves.md), radial mode shape ``R(r) = 1``. Write ``p = p_a (1 + p1 + p2)`` and, for one
  wave of amplitude ``|A| = eps h0``, ``p1 = eps Re{Pi(r) e^{i(wt -+ k theta)}}``. Linearising
  Eq. 19 gives, with ``beta^2 = 12 mu w / (p_a h0^2)``,

      Pi'' + Pi'/r - (k^2/r^2 + i beta^2) Pi = -i beta^2,     Pi(r_in) = Pi(r_out) = 0.

  Away from the edges ``Pi = i s/(1 + i s)``, ``s = 12 mu w/(p_a h0^2 kappa^2)``,
  ``kappa = k/r`` (strip theory, docs/simulator.md "Theory anchors"); the edge layers are
  ~ ``1/(kappa sqrt(1 + i s))`` wide.
* Period and theta average of Eq. 19 (R = 1, so h does not depend on r) is exactly
  ``d/dr(r d/dr <<h^3 p^2>>) = 0`` with ``p = p_a`` at both edges, hence
  ``<<H^3 P^2>> = <<H^3>>`` at every radius. At second order this fixes the mean pressure
  rise ``<<p2>> = eps^2 (3 Re Pi - |Pi|^2 / 2) / 2`` (-> 1.25 eps^2 in the interior at large
  s, the anchor of docs/simulator.md), and forward and backward waves add (cross terms vary as
  ``e^{2ik theta}`` and integrate to zero over the annulus).
* Lift (Eq. 20) ``F_L = c_L(h0) (|A_f|^2 + |A_b|^2) f(eps)``, with
  ``c_L = (pi p_a / h0^2) int (3 Re Pi - |Pi|^2/2) r dr`` and the finite-amplitude factor
  ``f(eps) = [sqrt((1 + 1.5 eps^2)/(1 - eps^2)) - 1] / (1.25 eps^2)``, the exact
  infinite-squeeze-number interior pressure of a travelling wave of amplitude eps
  (``eps^2 = (|A_f|^2 + |A_b|^2)/h0^2``); f -> 1 for small waves and grows without bound as
  the wave crest approaches the rotor.
* Torque (Eq. 21) ``M = c_T(h0) (|A_f|^2 - |A_b|^2)``,
  ``c_T = (pi k p_a / (2 h0)) int Im(Pi) r dr`` (> 0: a forward wave pushes the rotor toward
  +theta). In the interior this is the strip-theory shear (docs/simulator.md)
  ``tau = p_a h0 kappa eps^2 s/(4(1+s^2))`` integrated as ``int tau r dA``; with
  kappa = k/r_mean and no edges it is ``tau * area * r_mean``. The rotor's own Couette drag
  is the plant's c1, not here.

Only numpy at module level.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

MU_AIR = 1.81e-5      # Pa s
P_AMBIENT = 101325.0  # Pa
#: radial grid points of the edge-layer BVP (clustered at both edges)
N_RADIAL = 401
#: a wave whose rms amplitude reaches this fraction of the gap is treated as this large
EPS_MAX = 0.95


def _radial_grid(r_in: float, r_out: float, n: int = N_RADIAL) -> np.ndarray:
    """Grid clustered at both edges: dr/dx = W (1 - 0.95 cos 2 pi x), 20x finer at the edges."""
    x = np.linspace(0.0, 1.0, n)
    return r_in + (r_out - r_in) * (x - 0.95 * np.sin(2.0 * np.pi * x) / (2.0 * np.pi))


def _trapezoid(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Trapezoidal integral along the last axis (np.trapz/np.trapezoid differ by version)."""
    return 0.5 * np.sum((y[..., 1:] + y[..., :-1]) * np.diff(x), axis=-1)


def _pi_profiles(gaps: np.ndarray, omega: float, k: int, r: np.ndarray, mu: float,
                 p_a: float) -> np.ndarray:
    """Solve the first-order radial BVP for every gap at once (Thomas algorithm, vectorised).

    Returns ``Pi`` of shape (len(gaps), len(r)), zero at both ends.
    """
    beta2 = 12.0 * mu * omega / (p_a * gaps ** 2)          # (G,)
    n = len(r)
    ri = r[1:-1]
    hm = r[1:-1] - r[:-2]
    hp = r[2:] - r[1:-1]
    # second derivative and first derivative on a non-uniform grid (3-point, 2nd order)
    a2 = 2.0 / (hm * (hm + hp))
    c2 = 2.0 / (hp * (hm + hp))
    b2 = -(a2 + c2)
    a1 = -hp / (hm * (hm + hp))
    c1 = hm / (hp * (hm + hp))
    b1 = -(a1 + c1)
    lower = (a2 + a1 / ri)[None, :] + 0j                   # coefficient of Pi_{j-1}
    upper = (c2 + c1 / ri)[None, :] + 0j                   # of Pi_{j+1}
    diag = (b2 + b1 / ri - k ** 2 / ri ** 2)[None, :] - 1j * beta2[:, None]
    rhs = np.broadcast_to(-1j * beta2[:, None], diag.shape).astype(complex)
    m = n - 2
    cp = np.empty_like(diag)
    dp = np.empty_like(diag)
    cp[:, 0] = upper[:, 0] / diag[:, 0]
    dp[:, 0] = rhs[:, 0] / diag[:, 0]
    for j in range(1, m):
        den = diag[:, j] - lower[:, j] * cp[:, j - 1]
        cp[:, j] = upper[:, j] / den
        dp[:, j] = (rhs[:, j] - lower[:, j] * dp[:, j - 1]) / den
    x = np.empty_like(diag)
    x[:, -1] = dp[:, -1]
    for j in range(m - 2, -1, -1):
        x[:, j] = dp[:, j] - cp[:, j] * x[:, j + 1]
    out = np.zeros((len(gaps), n), complex)
    out[:, 1:-1] = x
    return out


def film_coefficients(gap_m: Any, stator: dict[str, Any], *, freq_hz: float | None = None,
                      mu: float = MU_AIR, p_a: float = P_AMBIENT
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Second-order lift and torque coefficients ``c_L(h0)``, ``c_T(h0)``.

    ``lift = c_L (|A_f|^2 + |A_b|^2) f(eps)`` and ``torque = c_T (|A_f|^2 - |A_b|^2)``.

    Parameters
    ----------
    gap_m : array_like
        Mean gaps h0, m (> 0).
    stator : dict
        ``k``, ``r_in_m``, ``r_out_m`` and ``nominal_freq_Hz`` (used when ``freq_hz`` is None).
    freq_hz : float, optional
        Wave (drive) frequency, Hz.
    mu, p_a : float
        Air viscosity (Pa s) and ambient pressure (Pa).

    Returns
    -------
    c_L : ndarray, N/m^2 (lift per m^2 of squared amplitude)
    c_T : ndarray, N m/m^2 = N/m (torque per m^2 of squared amplitude)
    """
    gaps = np.atleast_1d(np.asarray(gap_m, dtype=float))
    if np.any(~np.isfinite(gaps)) or np.any(gaps <= 0):
        raise ValueError(f"film gaps must be finite and > 0 m, got {gap_m!r}")
    f = float(stator["nominal_freq_Hz"] if freq_hz is None else freq_hz)
    omega = 2.0 * math.pi * f
    k = int(stator["k"])
    r = _radial_grid(float(stator["r_in_m"]), float(stator["r_out_m"]))
    uniq, inv = np.unique(gaps, return_inverse=True)
    pi_r = _pi_profiles(uniq, omega, k, r, mu, p_a)
    lift_int = _trapezoid((3.0 * pi_r.real - 0.5 * np.abs(pi_r) ** 2) * r, r)
    torque_int = _trapezoid(pi_r.imag * r, r)
    c_l = math.pi * p_a / uniq ** 2 * lift_int
    c_t = 0.5 * math.pi * k * p_a / uniq * torque_int
    shape = np.shape(gap_m)
    return c_l[inv].reshape(shape), c_t[inv].reshape(shape)


def amplitude_factor(eps2: Any) -> np.ndarray:
    """Finite-amplitude lift factor ``f(eps)`` for ``eps^2 = (|A_f|^2+|A_b|^2)/h0^2``.

    ``[sqrt((1 + 1.5 eps^2)/(1 - eps^2)) - 1] / (1.25 eps^2)``: 1 at eps -> 0 (series
    ``1 + 0.875 eps^2 + ...``), eps clipped at :data:`EPS_MAX`.
    """
    e2 = np.clip(np.asarray(eps2, dtype=float), 0.0, EPS_MAX ** 2)
    small = e2 < 1e-6
    safe = np.where(small, 1e-6, e2)
    full = (np.sqrt((1.0 + 1.5 * safe) / (1.0 - safe)) - 1.0) / (1.25 * safe)
    return np.where(small, 1.0 + 0.875 * e2, full)


def film_forces(af_m: Any, ab_m: Any, gap_m: Any, stator: dict[str, Any], *,
                freq_hz: float | None = None, mu: float = MU_AIR, p_a: float = P_AMBIENT
                ) -> tuple[Any, Any]:
    """Period-averaged squeeze-film lift and torque on the rotor.

    Inside the range of the Reynolds solver's table shipped for this geometry and fluid
    (``sim/data/film_table_default.h5``: gaps 5-200 um, peak closure (|A_f|+|A_b|)/h0 <= 0.9;
    interpolation within 0.5 % of direct solves, docs/simulator.md) the values are the
    solver's; elsewhere (other geometries, gaps or amplitudes outside the table) they are the
    second-order surrogate of this module, which agrees with the solver to a few % at small
    amplitude and is the only model at very large gaps.

    Parameters
    ----------
    af_m, ab_m : complex or array_like
        Forward (toward +theta) and backward physical wave amplitudes of the k wave, m.
    gap_m : float or array_like
        Mean gap h0 between stator and rotor, m (> 0). Broadcast against the amplitudes.
    stator : dict
        The bench's ``[stator]`` table (``k``, ``r_in_m``, ``r_out_m``,
        ``nominal_freq_Hz``).
    freq_hz : float, optional
        Drive frequency (default: the stator's nominal one), Hz.
    mu, p_a : float
        Air viscosity (Pa s) and ambient pressure (Pa).

    Returns
    -------
    lift_N : float or ndarray
        Eq. 20, N, positive pushes the rotor away from the stator.
    torque_Nm : float or ndarray
        Eq. 21 on a stationary rotor, N m, positive toward +theta (a forward wave gives
        positive torque; a standing wave none).
    """
    lift, torque = surrogate_forces(af_m, ab_m, gap_m, stator, freq_hz=freq_hz, mu=mu,
                                    p_a=p_a)
    table = _matching_table(stator, mu, p_a)
    if table is not None:
        f = float(freq_hz if freq_hz is not None else stator["nominal_freq_Hz"])
        lt, tt = table.forces(af_m, ab_m, gap_m, freq_hz=f, outside="nan")
        lift = np.where(np.isnan(lt), lift, lt)
        torque = np.where(np.isnan(tt), torque, tt)
    if np.ndim(lift) == 0:
        return float(lift), float(torque)
    return lift, torque


_TABLES: dict[tuple, Any] = {}


def _matching_table(stator: dict[str, Any], mu: float, p_a: float) -> Any:
    """The shipped solver table if it was computed for this geometry and fluid, else None."""
    key = (float(stator["r_in_m"]), float(stator["r_out_m"]), int(stator["k"]), float(mu),
           float(p_a))
    if key not in _TABLES:
        from labctl.core.errors import InputError
        from sim.table import default_table

        table = default_table()
        try:
            table.check_matches({"r_in": key[0], "r_out": key[1], "k": key[2]},
                                {"mu": key[3], "pa": key[4]})
        except InputError:
            table = None  # another geometry or fluid: the surrogate holds everywhere
        _TABLES[key] = table
    return _TABLES[key]


def surrogate_forces(af_m: Any, ab_m: Any, gap_m: Any, stator: dict[str, Any], *,
                     freq_hz: float | None = None, mu: float = MU_AIR, p_a: float = P_AMBIENT
                     ) -> tuple[Any, Any]:
    """The analytic surrogate alone (same arguments and returns as :func:`film_forces`)."""
    af2 = np.abs(np.asarray(af_m)) ** 2
    ab2 = np.abs(np.asarray(ab_m)) ** 2
    gaps = np.asarray(gap_m, dtype=float)
    c_l, c_t = film_coefficients(gaps, stator, freq_hz=freq_hz, mu=mu, p_a=p_a)
    total = af2 + ab2
    lift = c_l * total * amplitude_factor(total / gaps ** 2)
    torque = c_t * (af2 - ab2)
    if np.ndim(lift) == 0:
        return float(lift), float(torque)
    return lift, torque
