"""TWR and amplitude maps, minima and control paths over the actuator phases (n = 3).

Numerics behind ``labctl map`` and ``labctl path`` (paper section 3.1-3.2, Figs. 5-9, Eq. 27).
The model is the plain, normalised modal model of :mod:`labctl.core.waves`: unit commanded force
amplitudes on all three actuators, actuator r applying ``g_r cos(w t - phi_r - lag_r)``, equal
modal receptances, ``(C, S) = (Q_c, Q_s)``. With ``c = sqrt(2/3)/2`` the wave amplitudes are::

    A_f = c sum_r g_r e^{-i(phi_r + lag_r)} e^{+i k theta_r}     (toward +theta)
    A_b = c sum_r g_r e^{-i(phi_r + lag_r)} e^{-i k theta_r}     (toward -theta)

with ``phi_1 = 0``. Amplitudes are in units of the force amplitude ("normalised"); the
*peak* amplitude is ``a = |A_f| + |A_b|`` (largest displacement anywhere on the ring over a
period, the ellipse's semi-major axis) and the *RMS* amplitude is ``sqrt(|A_f|^2 + |A_b|^2)``.

TWR = 0 needs one of the two complex sums to vanish: the three phasors close a triangle. For
each direction that has two mirror solutions (found in closed form, law of cosines) when the
gains satisfy the triangle inequality.

scipy is imported inside the functions that need it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np

from labctl.core.errors import InputError
from labctl.core.waves import (
    ActuatorModel,
    actuator_angles,
    check_wavenumber,
    direction,
    swr_inv,
    twr,
)

__all__ = [
    "EQ27",
    "Line",
    "Minimum",
    "PathProfile",
    "TwrMap",
    "compute_map",
    "find_minima",
    "ideal_twr",
    "path_profile",
    "path_summary",
]

_N = 3
_C = math.sqrt(2.0 / _N) / 2.0
_TWO_PI = 2.0 * math.pi


# --------------------------------------------------------------------------------------------
# Control lines
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Line:
    """A straight control path in the (phi2, phi3) plane.

    ``phi2 = (s2 u + c2) pi``, ``phi3 = (-s3 u + c3) pi`` for the control parameter u
    (nominally in [-1, 1]); coefficients in units of pi. The paper's symmetric form (Eqs. 27,
    28) has ``s2 = s3`` and ``c2 = c3``; a calibrated bench generally needs the general line.
    """

    s2: float
    c2: float
    s3: float
    c3: float

    def __post_init__(self) -> None:
        for name in ("s2", "c2", "s3", "c3"):
            v = float(getattr(self, name))
            if not math.isfinite(v):
                raise InputError(f"line coefficient {name} must be finite, got {v}")
            object.__setattr__(self, name, v)

    def phases(self, u: Any) -> tuple[Any, Any]:
        """Phases ``(phi2, phi3)`` in rad (not wrapped) at control value(s) u."""
        u = np.asarray(u, dtype=float)
        return (self.s2 * u + self.c2) * math.pi, (-self.s3 * u + self.c3) * math.pi

    @classmethod
    def symmetric(cls, s: float, c: float) -> Line:
        """The paper's form ``phi2 = (s u + c) pi``, ``phi3 = (-s u + c) pi``."""
        return cls(s, c, s, c)

    @classmethod
    def parse(cls, text: str) -> Line:
        """Parse ``"s2,c2,s3,c3"`` (or ``"s,c"`` for the symmetric form), units of pi.

        Each field is a decimal or a fraction, e.g. ``"1/3,1,1/3,1"`` is Eq. 27.

        Raises
        ------
        InputError
            On anything else, with the expected format.
        """
        hint = ("give four numbers 's2,c2,s3,c3' in units of pi, meaning "
                "phi2 = (s2 u + c2) pi, phi3 = (-s3 u + c3) pi; e.g. '1/3,1,1/3,1' (Eq. 27)")
        if not isinstance(text, str):
            raise InputError(f"line must be text, got {text!r}", hint=hint)
        fields = [f.strip() for f in text.split(",")]
        if len(fields) not in (2, 4):
            raise InputError(f"line {text!r} has {len(fields)} fields, expected 4 (or 2)",
                             hint=hint)
        values = []
        for f in fields:
            try:
                values.append(float(Fraction(f)))
            except (ValueError, ZeroDivisionError):
                raise InputError(f"line {text!r}: {f!r} is not a number or fraction",
                                 hint=hint) from None
        if len(values) == 2:
            return cls.symmetric(*values)
        return cls(*values)

    def __str__(self) -> str:
        return f"{self.s2:.6g},{self.c2:.6g},{self.s3:.6g},{self.c3:.6g}"


#: The paper's control path, Eq. 27: phi2 = pi u/3 + pi, phi3 = -pi u/3 + pi.
EQ27 = Line(1 / 3, 1.0, 1 / 3, 1.0)


# --------------------------------------------------------------------------------------------
# Model core
# --------------------------------------------------------------------------------------------


def _coefficients(k: int, gains: Any, phase_lags: Any) -> tuple[np.ndarray, np.ndarray,
                                                                ActuatorModel]:
    """Per-actuator coefficients b_r with ``A = sum_r b_r e^{-i phi_r}`` for A_f and A_b."""
    check_wavenumber(_N, k)
    act = ActuatorModel(tuple(np.ravel(gains)), tuple(np.ravel(phase_lags)))
    if act.n != _N:
        raise InputError(f"wave maps are for n = 3 actuators; got {act.n} gains/phase lags",
                         hint="give three gains and three phase lags, e.g. --gains 1,0.8,0.6")
    if not any(act.gains):
        raise InputError("all actuator gains are zero: nothing is excited")
    g = np.asarray(act.gains)
    lag = np.asarray(act.phase_lags)
    th = actuator_angles(_N)
    base = _C * g * np.exp(-1j * lag)
    return base * np.exp(1j * k * th), base * np.exp(-1j * k * th), act


#: Relative imbalance ``| |A_f| - |A_b| | / (|A_f| + |A_b|)`` below which a model point is taken
#: as exactly standing (TWR 1, SWR^-1 0, direction 0): rounding otherwise gives random +-1
#: directions along the standing-wave diagonal of an equal-gain map.
STANDING_TOL = 1e-12


def _figures(f: np.ndarray, b: np.ndarray, scale: float
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """TWR, SWR^-1 and direction from magnitudes, with rounding-level results snapped.

    ``scale`` is the largest possible amplitude (``c sum g``): points with ``|A_f| + |A_b|``
    below ``STANDING_TOL * scale`` excite nothing (TWR and SWR^-1 NaN, direction 0), points
    with rounding-level imbalance are exactly standing.
    """
    tw, sw, dr = np.asarray(twr(f, b)), np.asarray(swr_inv(f, b)), np.asarray(direction(f, b))
    total = f + b
    null = total <= STANDING_TOL * scale
    standing = (np.abs(f - b) <= STANDING_TOL * total) & ~null
    tw = np.where(null, np.nan, np.where(standing, 1.0, tw))
    sw = np.where(null, np.nan, np.where(standing, 0.0, sw))
    return tw, sw, np.where(null | standing, 0, dr).astype(int)


def wave_sums(bf: np.ndarray, bb: np.ndarray, phi2: Any, phi3: Any) -> tuple[Any, Any]:
    """``(A_f, A_b) = (sum_r bf_r e^{-i phi_r}, sum_r bb_r e^{-i phi_r})`` with phi_1 = 0.

    Unit drive amplitudes; ``bf``, ``bb`` are per-actuator coefficients (see
    :func:`minima_from_coefficients`). Broadcasts over phi2, phi3 (rad).
    """
    e2 = np.exp(-1j * np.asarray(phi2, dtype=float))
    e3 = np.exp(-1j * np.asarray(phi3, dtype=float))
    return bf[0] + bf[1] * e2 + bf[2] * e3, bb[0] + bb[1] * e2 + bb[2] * e3


# --------------------------------------------------------------------------------------------
# Maps
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TwrMap:
    """TWR and amplitude over the (phi2, phi3) torus.

    All 2-D arrays are indexed ``[i2, i3]``: row i2 is ``phi2[i2]``, column i3 is
    ``phi3[i3]`` (so for an image with phi2 on the x axis, plot the transpose).

    Attributes
    ----------
    phi2, phi3 : ndarray (R,)
        Grid phases in rad, ``2 pi j / R``, j = 0..R-1 (2 pi excluded).
    twr : ndarray (R, R)
        Travelling wave ratio (NaN where both waves vanish, e.g. all-in-phase drive with
        equal gains and lags).
    swr_inv : ndarray (R, R)
        Signed inverse SWR, sign = direction.
    amplitude : ndarray (R, R)
        Peak amplitude ``a = |A_f| + |A_b|`` in the normalised model (unit forces).
    rms : ndarray (R, R)
        ``sqrt(|A_f|^2 + |A_b|^2)``, normalised.
    direction : ndarray (R, R) of int8
        +1 / -1 / 0 (see :func:`labctl.core.waves.direction`).

    Rounding-level results are snapped (``STANDING_TOL`` = 1e-12): points that excite nothing
    (``a < 1e-12 c sum g``, e.g. the all-in-phase null) get TWR = SWR^-1 = NaN, direction 0;
    points with imbalance below 1e-12 relative are exactly standing (TWR 1, SWR^-1 0, dir 0).
    k : int
    gains, phase_lags : tuple of float
        Actuator gains and lags (rad) the map was computed for.
    """

    phi2: np.ndarray
    phi3: np.ndarray
    twr: np.ndarray
    swr_inv: np.ndarray
    amplitude: np.ndarray
    rms: np.ndarray
    direction: np.ndarray
    k: int
    gains: tuple[float, ...]
    phase_lags: tuple[float, ...]


def compute_map(k: int, gains: Any = (1.0, 1.0, 1.0), phase_lags: Any = (0.0, 0.0, 0.0),
                resolution: int = 181) -> TwrMap:
    """TWR/amplitude map over ``phi2, phi3 in [0, 2 pi)`` (Figs. 5, 6, 8), phi1 = 0.

    Parameters
    ----------
    k : int
        Wavenumber (k mod 3 != 0).
    gains : sequence of 3 float
        Actuator gains (>= 0).
    phase_lags : sequence of 3 float
        Actuator phase lags (rad).
    resolution : int
        Points per axis, 8..4001 (memory grows as resolution^2: ~1 GB at 4001).

    Returns
    -------
    TwrMap
        Indexed ``[i2, i3]``.
    """
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) \
            or not 8 <= resolution <= 4001:
        raise InputError(f"map resolution must be an integer in 8..4001, got {resolution!r}",
                         hint="181 (2 degree steps) is plenty for display")
    bf, bb, act = _coefficients(k, gains, phase_lags)
    phi = _TWO_PI * np.arange(resolution) / resolution
    e = np.exp(-1j * phi)
    # Separable sums: A = b1 + b2 e^{-i phi2}[:, None] + b3 e^{-i phi3}[None, :].
    f = np.abs(bf[0] + bf[1] * e[:, None] + bf[2] * e[None, :])
    b = np.abs(bb[0] + bb[1] * e[:, None] + bb[2] * e[None, :])
    tw, sw, dr = _figures(f, b, float(np.abs(bf).sum()))
    return TwrMap(
        phi2=phi, phi3=phi.copy(), twr=tw, swr_inv=sw, amplitude=f + b,
        rms=np.hypot(f, b), direction=dr.astype(np.int8), k=int(k),
        gains=act.gains, phase_lags=act.phase_lags,
    )


# --------------------------------------------------------------------------------------------
# Minima
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Minimum:
    """A minimum of TWR over (phi2, phi3).

    Attributes
    ----------
    phi2, phi3 : float
        Phases in rad, wrapped to [0, 2 pi).
    twr : float
        TWR there (~1e-16 for an exact travelling-wave point).
    direction : int
        Direction of the wave excited there (+1 toward +theta).
    amplitude : float
        Peak amplitude ``a = |A_f| + |A_b|`` (normalised model).
    strong : bool
        The larger-amplitude minimum of its direction.
    residual : float
        Closure error of the triangle: ``min(|A_f|, |A_b|) / (c sum_r g_r)``, the smaller
        wave relative to the largest amplitude the gains can produce (~1e-16 when exact).
    """

    phi2: float
    phi3: float
    twr: float
    direction: int
    amplitude: float
    strong: bool
    residual: float = 0.0


def _wrap(p: float) -> float:
    w = math.fmod(p, _TWO_PI)
    if w < 0:
        w += _TWO_PI
    return 0.0 if w >= _TWO_PI else w


def _torus_close(a: tuple[float, float], b: tuple[float, float], tol: float) -> bool:
    return all(abs(math.remainder(x - y, _TWO_PI)) < tol for x, y in zip(a, b, strict=True))


def _triangle_points(b: np.ndarray) -> list[tuple[float, float]] | None:
    """(phi2, phi3) with ``b1 + b2 e^{-i phi2} + b3 e^{-i phi3} = 0``, or None if impossible.

    Law of cosines on the triangle with sides m_r = |b_r|: the second side makes an angle
    alpha with the first, ``cos alpha = (m3^2 - m1^2 - m2^2)/(2 m1 m2)``, two signs of alpha
    (evaluated in a cancellation-free half-angle form).
    """
    m1, m2, m3 = (float(x) for x in np.abs(b))
    if min(m1, m2, m3) == 0:
        return None
    # Half-angle form, free of cancellation (acos of the law-of-cosines value loses digits):
    # 1 - cos a = p/(2 m1 m2), 1 + cos a = q/(2 m1 m2) with
    p = (m1 + m2 - m3) * (m1 + m2 + m3)
    q = (m3 - m1 + m2) * (m3 + m1 - m2)
    # On the triangle-inequality boundary the two mirror solutions merge; rounding of the
    # gains alone moves them apart by sqrt(eps) ~ 1e-8 rad, so treat p, q at rounding level
    # as zero (the solutions then coincide and are de-duplicated).
    tol = 1e-14 * (m1 + m2 + m3) ** 2
    if p < -tol or q < -tol:
        return None  # triangle inequality violated: no TWR = 0 point
    p = 0.0 if p < tol else p
    q = 0.0 if q < tol else q
    a = 2.0 * math.atan2(math.sqrt(p), math.sqrt(q))
    beta = np.angle(b)
    m = (m1, m2, m3)
    out = []
    for alpha in (a, -a):
        gamma = np.angle(-(m[0] + m[1] * np.exp(1j * alpha)))
        # w2 = m2 e^{i(beta1 + alpha)} = b2 e^{-i phi2}  =>  phi2 = beta2 - beta1 - alpha.
        out.append((beta[1] - beta[0] - alpha, beta[2] - beta[0] - gamma))
    return out


def _newton_polish(b: np.ndarray, p: tuple[float, float]) -> tuple[float, float]:
    """A few Newton steps on the complex sum (2 real equations in phi2, phi3)."""
    x = np.array(p, dtype=float)
    for _ in range(4):
        t2 = b[1] * np.exp(-1j * x[0])
        t3 = b[2] * np.exp(-1j * x[1])
        r = b[0] + t2 + t3
        J = np.array([[(-1j * t2).real, (-1j * t3).real], [(-1j * t2).imag, (-1j * t3).imag]])
        if abs(np.linalg.det(J)) < 1e-10 * np.abs(b).max() ** 2:
            break  # degenerate triangle (collinear phasors): the closed form is already exact
        x = x - np.linalg.solve(J, [r.real, r.imag])
    return float(x[0]), float(x[1])


def _grid_local_minima(tw: np.ndarray) -> list[tuple[int, int]]:
    """Cells not larger than any of their 8 periodic neighbours (NaN cells excluded)."""
    t = np.where(np.isfinite(tw), tw, np.inf)
    is_min = np.isfinite(t)
    for d2 in (-1, 0, 1):
        for d3 in (-1, 0, 1):
            if d2 or d3:
                is_min &= t <= np.roll(np.roll(t, d2, axis=0), d3, axis=1)
    return [tuple(ix) for ix in np.argwhere(is_min)]


def _refine_local_minima(bf: np.ndarray, bb: np.ndarray, resolution: int
                         ) -> list[tuple[float, float]]:
    """Local minima of TWR: grid seeds, then bounded L-BFGS-B on a smooth objective.

    The objective ``|A_small|^2 / |A_large|^2`` (which wave is small fixed by the seed) equals
    TWR^2 near a minimum and, unlike TWR = min/max, is smooth there.
    """
    from scipy.optimize import minimize

    phi = _TWO_PI * np.arange(resolution) / resolution
    h = _TWO_PI / resolution
    f, b = wave_sums(bf, bb, phi[:, None], phi[None, :])
    tw = twr(f, b)
    found: list[tuple[float, float]] = []
    for i2, i3 in _grid_local_minima(tw):
        small_is_f = abs(f[i2, i3]) <= abs(b[i2, i3])
        cs, cl = (bf, bb) if small_is_f else (bb, bf)

        def obj(x: np.ndarray, cs: np.ndarray = cs, cl: np.ndarray = cl
                ) -> tuple[float, np.ndarray]:
            # f = |s|^2/|l|^2 with s, l = c1 + c2 e^{-i phi2} + c3 e^{-i phi3};
            # d|s|^2/dphi_j = 2 Re(conj(s) (-i c_j e^{-i phi_j})). Analytic gradient: the optimum
            # is then located to ~1e-10 rad instead of ~1e-8 with finite differences.
            e = np.exp(-1j * x)
            s = cs[0] + cs[1] * e[0] + cs[2] * e[1]
            l = cl[0] + cl[1] * e[0] + cl[2] * e[1]
            s2, l2 = abs(s) ** 2, abs(l) ** 2
            if l2 == 0:
                return 1.0, np.zeros(2)
            ds = 2 * np.real(np.conj(s) * (-1j) * cs[1:] * e)
            dl = 2 * np.real(np.conj(l) * (-1j) * cl[1:] * e)
            return s2 / l2, (ds * l2 - s2 * dl) / (l2 * l2)

        x = np.array([phi[i2], phi[i3]])
        for _ in range(5):  # re-centre the box if the optimum sits on its edge
            bounds = [(x[0] - 2 * h, x[0] + 2 * h), (x[1] - 2 * h, x[1] + 2 * h)]
            res = minimize(obj, x, jac=True, method="L-BFGS-B", bounds=bounds,
                           options={"ftol": 1e-16, "gtol": 1e-14, "maxiter": 500})
            on_edge = np.any(np.isclose(res.x, [lo for lo, _ in bounds], atol=1e-9 * h)) \
                or np.any(np.isclose(res.x, [hi for _, hi in bounds], atol=1e-9 * h))
            x = res.x
            if not on_edge:
                break
        p = (_wrap(float(x[0])), _wrap(float(x[1])))
        if not any(_torus_close(p, q, 1e-5) for q in found):
            found.append(p)
    return found


def _make_minimum(bf: np.ndarray, bb: np.ndarray, p: tuple[float, float]) -> Minimum | None:
    af, ab = wave_sums(bf, bb, p[0], p[1])
    fa, fb = abs(complex(af)), abs(complex(ab))
    amp = fa + fb
    if not amp > 1e-9 * (np.abs(bf).sum()):
        return None  # both waves vanish (all-in-phase null): TWR undefined, nothing excited
    r = float(twr(fa, fb))
    return Minimum(phi2=_wrap(p[0]), phi3=_wrap(p[1]), twr=r, direction=int(direction(fa, fb)),
                   amplitude=amp, strong=False, residual=min(fa, fb) / float(np.abs(bf).sum()))


def find_minima(k: int, gains: Any = (1.0, 1.0, 1.0), phase_lags: Any = (0.0, 0.0, 0.0),
                seed_resolution: int = 96) -> list[Minimum]:
    """Every travelling-wave point (TWR = 0) over (phi2, phi3), or the local minima of TWR.

    TWR = 0 where one of ``sum_r g_r e^{-i(phi_r + lag_r)} e^{+-i k theta_r}`` vanishes: the
    three phasors close a triangle. If the gains satisfy the triangle inequality each direction
    has two mirror solutions, located in closed form (law of cosines) and polished by Newton
    steps on the complex sum: ``|A_vanishing|/|A_dominant|`` ~ 1e-16, phases to ~1e-12 rad or
    better. Points where *both* waves vanish are excluded (TWR is NaN and nothing is excited):
    with equal gains one solution per direction is the all-in-phase null
    ``phi_r + lag_r = lag_1``, so only two minima remain (Fig. 5).

    If the gains violate the triangle inequality (e.g. 1, 0.3, 0.3) no TWR = 0 point exists;
    the function then returns the true local minima of TWR, seeded from a grid of
    ``seed_resolution`` points per axis and refined by a bounded optimiser (L-BFGS-B), each with
    its nonzero TWR.

    Parameters
    ----------
    k : int
        Wavenumber.
    gains : sequence of 3 float
        Actuator gains, all > 0.
    phase_lags : sequence of 3 float
        Actuator phase lags (rad).
    seed_resolution : int
        Seed grid for the no-triangle case, 16..1000.

    Returns
    -------
    list of Minimum
        Sorted strong first (one per direction: the larger amplitude of that direction), then
        by direction (+1 first), then by decreasing amplitude.
    """
    bf, bb, act = _coefficients(k, gains, phase_lags)
    if min(act.gains) <= 0:
        raise InputError(f"find_minima needs all gains > 0, got {act.gains}",
                         hint="with a dead actuator the minima form lines, not points")
    return minima_from_coefficients(bf, bb, seed_resolution)


def minima_from_coefficients(bf: Any, bb: Any, seed_resolution: int = 96) -> list[Minimum]:
    """:func:`find_minima` for any linear bench: ``A_f = sum_r bf_r e^{-i phi_r}``, likewise A_b.

    ``bf``, ``bb`` (3 complex each) are the per-actuator coefficients of the forward and
    backward waves for unit drive amplitudes with phase 0; the plain modal model gives them
    from gains and lags, a calibration identifies them on the bench (any units: amplitudes
    in the result are in the units of the coefficients). Same accuracy and ordering as
    :func:`find_minima`.
    """
    bf = np.asarray(bf, dtype=complex).ravel()
    bb = np.asarray(bb, dtype=complex).ravel()
    if bf.shape != (_N,) or bb.shape != (_N,):
        raise InputError(f"expected 3 forward and 3 backward coefficients, got {bf.size}, "
                         f"{bb.size}")
    if not 16 <= int(seed_resolution) <= 1000:
        raise InputError(f"seed_resolution must be in 16..1000, got {seed_resolution}")
    points: list[tuple[float, float]] = []
    tri_f = _triangle_points(bf)
    tri_b = _triangle_points(bb)
    if tri_f is not None and tri_b is not None:
        for b, tri in ((bf, tri_f), (bb, tri_b)):
            for p in tri:
                points.append(_newton_polish(b, p))
    else:
        points = _refine_local_minima(bf, bb, int(seed_resolution))
    minima: list[Minimum] = []
    for p in points:
        m = _make_minimum(bf, bb, p)
        if m is not None and not any(_torus_close((m.phi2, m.phi3), (q.phi2, q.phi3), 1e-7)
                                     for q in minima):
            minima.append(m)
    out = []
    for d in (+1, -1, 0):
        group = sorted((m for m in minima if m.direction == d), key=lambda m: -m.amplitude)
        out += [Minimum(**{**m.__dict__, "strong": i == 0 and d != 0})
                for i, m in enumerate(group)]
    return sorted(out, key=lambda m: (not m.strong, -m.direction, -m.amplitude))


# --------------------------------------------------------------------------------------------
# Paths
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PathProfile:
    """The wave along a control line (Figs. 7, 9).

    Attributes
    ----------
    u : ndarray (P,)
        Control values.
    phi2, phi3 : ndarray (P,)
        Phases (rad, as given by the line, not wrapped).
    A_f, A_b : ndarray (P,) complex
        Wave amplitudes, normalised model.
    twr, swr_inv : ndarray (P,)
    direction : ndarray (P,) int
    peak : ndarray (P,)
        Peak amplitude ``a = |A_f| + |A_b|`` (ellipse semi-major axis; the paper's "maximal
        amplitude").
    rms : ndarray (P,)
        ``sqrt(|A_f|^2 + |A_b|^2)`` (sets the wave part of the lift).
    peak_change_pct, rms_change_pct : ndarray (P,)
        ``100 (x(u)/x(0) - 1)``, relative to the value at u = 0 (evaluated even if 0 is not
        among ``u``); NaN if that value is 0.
    line : Line
    k : int
    gains, phase_lags : tuple of float
    """

    u: np.ndarray
    phi2: np.ndarray
    phi3: np.ndarray
    A_f: np.ndarray
    A_b: np.ndarray
    twr: np.ndarray
    swr_inv: np.ndarray
    direction: np.ndarray
    peak: np.ndarray
    rms: np.ndarray
    peak_change_pct: np.ndarray
    rms_change_pct: np.ndarray
    line: Line
    k: int
    gains: tuple[float, ...]
    phase_lags: tuple[float, ...]


def path_profile(k: int, line: Line = EQ27, u: Any = None, gains: Any = (1.0, 1.0, 1.0),
                 phase_lags: Any = (0.0, 0.0, 0.0), points: int = 201) -> PathProfile:
    """TWR, direction and amplitudes along a control line.

    Parameters
    ----------
    k : int
        Wavenumber.
    line : Line
        Control path; default Eq. 27.
    u : array_like, optional
        Control values; default ``points`` values evenly over [-1, 1].
    gains, phase_lags : sequence of 3 float
        Actuator gains and lags (rad).
    points : int
        Number of u values if ``u`` is not given (>= 2).

    Returns
    -------
    PathProfile
    """
    bf, bb, act = _coefficients(k, gains, phase_lags)
    if u is None:
        if isinstance(points, bool) or not isinstance(points, (int, np.integer)) or points < 2:
            raise InputError(f"points must be an integer >= 2, got {points!r}")
        u = np.linspace(-1.0, 1.0, int(points))
    u = np.atleast_1d(np.asarray(u, dtype=float))
    if u.ndim != 1 or u.size == 0 or not np.all(np.isfinite(u)):
        raise InputError("u must be a non-empty 1-D array of finite control values")
    phi2, phi3 = line.phases(u)
    af, ab = wave_sums(bf, bb, phi2, phi3)
    f, b = np.abs(af), np.abs(ab)
    peak, rms = f + b, np.hypot(f, b)
    f0, b0 = (abs(complex(z)) for z in wave_sums(bf, bb, *line.phases(0.0)))
    p0, r0 = f0 + b0, math.hypot(f0, b0)
    with np.errstate(invalid="ignore", divide="ignore"):
        pk = 100.0 * (peak / p0 - 1.0) if p0 > 0 else np.full_like(peak, np.nan)
        rm = 100.0 * (rms / r0 - 1.0) if r0 > 0 else np.full_like(rms, np.nan)
    tw, sw, dr = _figures(f, b, float(np.abs(bf).sum()))
    return PathProfile(
        u=u, phi2=phi2, phi3=phi3, A_f=af, A_b=ab, twr=tw, swr_inv=sw,
        direction=dr, peak=peak, rms=rms, peak_change_pct=pk, rms_change_pct=rm,
        line=line, k=int(k), gains=act.gains, phase_lags=act.phase_lags,
    )


def ideal_twr(u: Any, k: int = 11) -> Any:
    """TWR along Eq. 27 on the ideal bench (equal gains, no lags): the Fig. 7(a) curve.

    With ``delta = pi u / 3`` the drive is ``(1, -e^{-i delta}, -e^{+i delta})``; for
    k mod 3 = 2 (k = 11) the two sums are real: ``A_f ~ 1 + 2 cos(pi (1 - u)/3)`` and
    ``A_b ~ 1 + 2 cos(pi (1 + u)/3)`` (k mod 3 = 1 swaps them, which leaves TWR unchanged).
    For ``|u| <= 1``::

        TWR(u) = cos(pi/3 + pi |u|/6) / cos(pi/3 - pi |u|/6),

    1 at u = 0 and 0 at u = +-1 (u = +1 forward for k = 11). The peak amplitude is
    ``sqrt(2/3) (1 + cos(pi u/3))``. Outside [-1, 1] the min/max form is used.

    Parameters
    ----------
    u : array_like
        Control values.
    k : int
        Wavenumber (only validated; TWR is the same for every k mod 3 != 0).
    """
    check_wavenumber(_N, k)
    u = np.asarray(u, dtype=float)
    f = np.abs(1.0 + 2.0 * np.cos(np.pi * (1.0 - u) / 3.0))
    b = np.abs(1.0 + 2.0 * np.cos(np.pi * (1.0 + u) / 3.0))
    au = np.abs(u)
    closed = np.cos(np.pi / 3 + np.pi * au / 6) / np.cos(np.pi / 3 - np.pi * au / 6)
    out = np.where(au <= 1.0, closed, np.minimum(f, b) / np.maximum(f, b))
    return out[()] if out.ndim == 0 else out


def path_summary(prof: PathProfile) -> dict[str, Any]:
    """Figures of merit of a path (JSON-able): TWR at u = -1, 0, +1, SWR^-1 at the ends, the
    least TWR, and the range of the peak and RMS amplitude changes (% of their value at
    u = 0)."""
    return {
        "twr_at": {"-1": float(prof.twr[0]), "0": float(np.interp(0, prof.u, prof.twr)),
                   "1": float(prof.twr[-1])},
        "swr_inv_at": {"-1": float(prof.swr_inv[0]), "1": float(prof.swr_inv[-1])},
        "min_twr": float(np.nanmin(prof.twr)),
        "peak_change_pct": {"min": float(np.nanmin(prof.peak_change_pct)),
                            "max": float(np.nanmax(prof.peak_change_pct))},
        "rms_change_pct": {"min": float(np.nanmin(prof.rms_change_pct)),
                           "max": float(np.nanmax(prof.rms_change_pct))},
    }
