"""The actuators' influence on the ring's waves, identified on the bench, and what follows from it.

At a fixed drive frequency the ring is linear: the forward and backward wave amplitudes are

    A_f = sum_r bf_r a_r e^{-i phi_r},    A_b = sum_r bb_r a_r e^{-i phi_r}

for drive amplitudes a_r (fraction of full scale) and phases phi_r (docs/waves.md convention
f_r = a_r cos(w t - phi_r)). The six complex coefficients ``bf``, ``bb`` (metres per unit
drive) hold everything the calibration needs: actuator gains and phase lags, the doublet's
split and orientation, and the modal receptances. They are estimated by linear least squares
from captures at known drives (unbiased; the magnitude of a vanishing wave is not, so the
search drives the complex A to zero, never |A|).

This module is pure numerics (no bench): the procedure in :mod:`procedures.calibrate` feeds it
captures.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from labctl.core.errors import InputError
from labctl.core.wavemap import Line, ideal_twr

if TYPE_CHECKING:  # pragma: no cover
    from numpy.typing import ArrayLike

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class Influence:
    """Identified coefficients: ``A_f = bf . d``, ``A_b = bb . d`` with ``d_r = a_r e^{-i phi_r}``.

    Attributes
    ----------
    bf, bb : ndarray of complex, shape (3,)
        Forward / backward wave amplitude (m) per unit drive of each actuator.
    sigma : float
        Estimated noise of one wave amplitude (m, complex standard deviation) from the fit
        residual; NaN when the fit has no redundancy.
    captures : int
        Number of captures the fit used.
    """

    bf: np.ndarray
    bb: np.ndarray
    sigma: float
    captures: int

    def waves(self, amplitudes: np.ndarray, phases: np.ndarray) -> tuple[complex, complex]:
        """Predicted (A_f, A_b) in metres for drive amplitudes and phases (rad)."""
        d = np.asarray(amplitudes, float) * np.exp(-1j * np.asarray(phases, float))
        return complex(self.bf @ d), complex(self.bb @ d)

    @property
    def strength(self) -> np.ndarray:
        """Per-actuator influence ``sqrt(|bf_r|^2 + |bb_r|^2)`` (m per unit drive)."""
        return np.sqrt(np.abs(self.bf) ** 2 + np.abs(self.bb) ** 2)

    def coefficient_sigma(self) -> float:
        """Standard error of one coefficient (m per unit drive), assuming unit-norm drives."""
        return self.sigma / math.sqrt(max(self.captures / 3.0, 1.0))


def drive_vector(amplitudes: ArrayLike, phases: ArrayLike) -> np.ndarray:
    """``d_r = a_r e^{-i phi_r}``: the drive as the complex phasors the ring responds to."""
    return np.asarray(amplitudes, float) * np.exp(-1j * np.asarray(phases, float))


def fit_influence(drives: np.ndarray, a_f: np.ndarray, a_b: np.ndarray) -> Influence:
    """Least-squares fit of the influence coefficients to captures.

    Parameters
    ----------
    drives : array (m, 3) of complex
        Drive phasors ``a_r e^{-i phi_r}`` of each capture (see :func:`drive_vector`).
    a_f, a_b : arrays (m,) of complex
        Measured forward / backward wave amplitudes (m) of each capture.

    Returns
    -------
    Influence
        With ``sigma`` from the residual (``sqrt(RSS / (2 (m - 3)))`` per complex amplitude)
        when m > 3.
    """
    D = np.asarray(drives, dtype=complex)
    if D.ndim != 2 or D.shape[1] != 3 or D.shape[0] < 3:
        raise InputError(f"need at least 3 captures of 3 drive phasors, got shape {D.shape}")
    if np.linalg.matrix_rank(D) < 3:
        raise InputError("the identification drives are linearly dependent: the influence of "
                         "each actuator cannot be separated")
    y = np.column_stack([np.asarray(a_f, complex), np.asarray(a_b, complex)])
    coef, *_ = np.linalg.lstsq(D, y, rcond=None)
    resid = y - D @ coef
    m = D.shape[0]
    sigma = (math.sqrt(float(np.sum(np.abs(resid) ** 2)) / (2 * (m - 3))) if m > 3
             else float("nan"))
    return Influence(bf=coef[:, 0], bb=coef[:, 1], sigma=sigma, captures=m)


@dataclass(frozen=True)
class DrivePoint:
    """A travelling-wave drive: per-channel amplitudes (fraction of full scale) and phases (rad).

    ``direction`` +1 cancels A_b (a wave toward +theta), -1 cancels A_f. ``wanted`` is the
    predicted magnitude (m) of the remaining wave.
    """

    amplitudes: tuple[float, float, float]
    phases: tuple[float, float, float]
    direction: int
    wanted: float

    @property
    def drive(self) -> np.ndarray:
        return drive_vector(self.amplitudes, self.phases)

    @classmethod
    def from_drive(cls, d: np.ndarray, direction: int, wanted: float) -> DrivePoint:
        d = np.asarray(d, complex) * np.exp(-1j * np.angle(d[0]))  # actuator 1: phase 0
        amps = tuple(float(v) for v in np.abs(d))
        phases = tuple(float((-np.angle(v)) % TWO_PI) if abs(v) > 0 else 0.0 for v in d)
        return cls(amps, (0.0, phases[1], phases[2]), direction, wanted)  # type: ignore[arg-type]


def _coeffs(infl: Influence, direction: int) -> tuple[np.ndarray, np.ndarray]:
    """(unwanted, wanted) coefficients for a direction."""
    return (infl.bb, infl.bf) if direction > 0 else (infl.bf, infl.bb)


def _best_at(u: np.ndarray, w: np.ndarray, a1: float, a_cap: float, samples: int
             ) -> tuple[float, np.ndarray] | None:
    """Strongest wanted wave with actuator 1 at ``a1`` and channels 2, 3 within ``a_cap``."""
    alpha = a1 * (w[0] - w[2] * u[0] / u[2])
    beta = w[1] - w[2] * u[1] / u[2]
    c_centre = -u[0] * a1 / u[1]          # |z3| <= cap  <=>  |z2 - c_centre| <= c_radius
    c_radius = a_cap * abs(u[2]) / abs(u[1])
    t = np.linspace(0.0, TWO_PI, samples, endpoint=False)
    cand = np.concatenate([a_cap * np.exp(1j * t), c_centre + c_radius * np.exp(1j * t)])
    z3 = -(u[0] * a1 + u[1] * cand) / u[2]
    ok = (np.abs(cand) <= a_cap * (1 + 1e-9)) & (np.abs(z3) <= a_cap * (1 + 1e-9))
    if not np.any(ok):
        return None
    cand, z3 = cand[ok], z3[ok]
    mag = np.abs(alpha + beta * cand)
    i = int(np.argmax(mag))
    return float(mag[i]), np.array([a1, cand[i], z3[i]])


def best_point(infl: Influence, direction: int, a_max: float, samples: int = 1440
               ) -> DrivePoint:
    """The strongest drive that cancels the unwanted wave with every channel within ``a_max``.

    For a given amplitude a1 of actuator 1 (phase 0, the reference), the unwanted wave
    ``u1 a1 + u2 z2 + u3 z3 = 0`` leaves one complex freedom: ``z3 = -(u1 a1 + u2 z2)/u3``.
    The wanted wave is then ``alpha + beta z2``, and its magnitude is largest on the boundary
    of the feasible set ``|z2| <= a_max``, ``|z3| <= a_max`` (an intersection of two disks in
    the z2 plane), which is sampled densely; a1 itself is scanned over (0, a_max]. The
    phase-only solutions of Fig. 8 (all amplitudes equal) are the special case where every
    constraint is active; when the actuators' influences violate the triangle inequality
    there is none, but this solution exists, with the strong actuator driven below the others.
    """
    u, w = _coeffs(infl, direction)
    if abs(u[2]) == 0 or abs(u[1]) == 0:
        raise InputError("an actuator has no influence on the unwanted wave: cannot cancel it")
    best: tuple[float, np.ndarray] | None = None
    grid = np.linspace(a_max / 40, a_max, 40)
    for a1 in grid:
        got = _best_at(u, w, float(a1), a_max, samples)
        if got is not None and (best is None or got[0] > best[0]):
            best = got
    if best is None:
        raise InputError(f"no drive within {a_max:g} of full scale cancels the "
                         f"{'backward' if direction > 0 else 'forward'} wave",
                         hint="check the actuators' influence (labctl calibrate reports it)")
    step = grid[1] - grid[0]
    for a1 in np.linspace(max(best[1][0].real - step, step / 10), min(best[1][0].real + step,
                                                                      a_max), 41):
        got = _best_at(u, w, float(a1), a_max, samples)
        if got is not None and got[0] > best[0]:
            best = got
    return DrivePoint.from_drive(best[1], direction, best[0])


def correct_point(infl: Influence, point: DrivePoint, unwanted: complex, a_cap: float
                  ) -> DrivePoint:
    """Cancel a *measured* unwanted wave by the smallest change of channels 2 and 3.

    The unwanted wave is linear in the complex drives, so the minimum-norm change
    ``dz = -r conj(u_23) / |u_23|^2`` removes the residual r exactly if the identified
    coefficients are right, and shrinks it by their relative error otherwise. Amplitudes stay
    within ``a_cap``: a channel the step would push past it is held at the cap.
    """
    u, w = _coeffs(infl, point.direction)
    d = point.drive.astype(complex)
    r = complex(unwanted)
    new = d.copy()
    new[1:] += -r * np.conj(u[1:]) / float(np.sum(np.abs(u[1:]) ** 2))
    # A channel pushed past the cap stays at the cap (its phase still moves) and the other
    # one cancels the rest: predicted residual r + u . (new - d) = 0.
    for i, j in ((1, 2), (2, 1)):
        if abs(new[i]) > a_cap:
            new[i] *= a_cap / abs(new[i])
            new[j] = d[j] - (r + u[i] * (new[i] - d[i])) / u[j]
    if np.all(np.abs(new) <= a_cap * (1 + 1e-9)):
        return DrivePoint.from_drive(new, point.direction, float(abs(w @ new)))
    return point  # no admissible correction: keep the point (its TWR is reported as measured)


def point_sigma(infl: Influence, point: DrivePoint, sigma_a: float) -> dict[str, float]:
    """Standard errors of a point's drive (phase rad, amplitude fraction) from a residual noise
    ``sigma_a`` (m): the minimum-norm correction maps it through ``1/|u_23|``."""
    u, _ = _coeffs(infl, point.direction)
    sz = sigma_a / math.sqrt(float(np.sum(np.abs(u[1:]) ** 2)))
    amps = np.asarray(point.amplitudes)
    return {"phi2": sz / max(amps[1], 1e-12) / math.sqrt(2),
            "phi3": sz / max(amps[2], 1e-12) / math.sqrt(2),
            "a2": sz / math.sqrt(2), "a3": sz / math.sqrt(2)}


@dataclass(frozen=True)
class ControlLine:
    """The calibrated path: phases on an Eq. 28 line, amplitudes linear in u between the ends."""

    line: Line
    amp_plus: tuple[float, float, float]
    amp_minus: tuple[float, float, float]

    def drive(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Amplitudes and phases (each (N, 3)) at line parameters ``v`` in [-1, 1]."""
        v = np.atleast_1d(np.asarray(v, float))
        p2, p3 = self.line.phases(v)
        phases = np.stack([np.zeros_like(v), p2, p3], axis=1)
        t = ((v + 1) / 2)[:, None]
        amps = (1 - t) * np.asarray(self.amp_minus) + t * np.asarray(self.amp_plus)
        return amps, phases

    def waves(self, infl: Influence, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        amps, phases = self.drive(v)
        d = amps * np.exp(-1j * phases)
        return d @ infl.bf, d @ infl.bb


def line_through(plus: DrivePoint, minus: DrivePoint, infl: Influence,
                 samples: int = 201) -> ControlLine:
    """The Eq. 28 line with u = +1 at ``plus`` and u = -1 at ``minus``.

    Phases are defined modulo 2 pi, so several straight lines join the two points on the
    torus. The one chosen keeps the largest minimum predicted RMS amplitude along the way: it
    crosses the strong standing-wave region and never the weak all-in-phase corner, where the
    ring (and with it the levitation) would collapse. Among lines within 10 % of the best
    (symmetric benches have several; the ideal bench three) the shortest is taken, which on
    the ideal bench is Eq. 27.
    """
    candidates: list[tuple[float, float, ControlLine]] = []
    u = np.linspace(-1.0, 1.0, samples)
    pp, pm = plus.phases[1:], minus.phases[1:]
    for d2 in (-TWO_PI, 0.0, TWO_PI):
        for d3 in (-TWO_PI, 0.0, TWO_PI):
            m2, m3 = pm[0] + d2, pm[1] + d3
            if abs(pp[0] - m2) > TWO_PI or abs(pp[1] - m3) > TWO_PI:
                continue
            line = Line(s2=(pp[0] - m2) / TWO_PI, c2=(pp[0] + m2) / TWO_PI,
                        s3=-(pp[1] - m3) / TWO_PI, c3=(pp[1] + m3) / TWO_PI)
            cl = ControlLine(line, plus.amplitudes, minus.amplitudes)
            af, ab = cl.waves(infl, u)
            worst = float(np.min(np.sqrt(np.abs(af) ** 2 + np.abs(ab) ** 2)))
            candidates.append((worst, math.hypot(line.s2, line.s3), cl))
    best = max(c[0] for c in candidates)
    near = [c for c in candidates if c[0] >= 0.9 * best]
    chosen = min(near, key=lambda c: c[1])[2]
    return ControlLine(_normalised(chosen.line), chosen.amp_plus, chosen.amp_minus)


def _normalised(line: Line) -> Line:
    """Shift offsets into [0, 2) (phases mod 2 pi) without changing the phases it produces."""
    c2 = line.c2 % 2.0
    c3 = line.c3 % 2.0
    return Line(s2=line.s2, c2=c2, s3=line.s3, c3=c3)


def symmetric_fit(line: Line) -> tuple[float, float, float]:
    """Least-squares (s, c) of the paper's symmetric form through the line's end points.

    phi2 = (s u + c) pi, phi3 = (-s u + c) pi fitted to phi2(+-1), phi3(+-1) of ``line``,
    each end point taken modulo 2 pi in whichever representative fits best (the symmetric form
    is for comparison with the paper's Eq. 28, whatever torus line the calibration uses).

    Returns
    -------
    (s, c, rms) : rms residual of the four phases, rad.
    """
    p2p, p3p = line.phases(1.0)
    p2m, p3m = line.phases(-1.0)
    best: tuple[float, float, float, float] | None = None
    shifts = (-TWO_PI, 0.0, TWO_PI)
    for a in shifts:
        for b in shifts:
            for c_ in shifts:
                q2p, q3p, q2m, q3m = p2p, p3p + a, p2m + b, p3m + c_
                c = (q2p + q3p + q2m + q3m) / (4 * math.pi)
                s = (q2p - q3p - q2m + q3m) / (4 * math.pi)
                pred = np.array([s + c, -s + c, -s + c, s + c]) * math.pi
                rms = float(np.sqrt(np.mean((pred - [q2p, q3p, q2m, q3m]) ** 2)))
                key = (round(rms, 9), abs(s))
                if best is None or key < (round(best[2], 9), abs(best[0])):
                    best = (s, c % 2.0, rms, 0.0)
    assert best is not None
    return float(best[0]), float(best[1]), float(best[2])


def ideal_swr(u: np.ndarray, k: int = 11) -> np.ndarray:
    """Signed SWR^-1 of the ideal bench along Eq. 27 as a function of u, +1 forward at u = +1."""
    t = ideal_twr(np.asarray(u, float), k)
    return np.sign(u) * (1 - t) / (1 + t)


def line_swr(infl: Influence, line: ControlLine, v: np.ndarray) -> np.ndarray:
    """Predicted signed SWR^-1 along ``line`` at parameter values ``v``."""
    af, ab = line.waves(infl, v)
    fa, fb = np.abs(af), np.abs(ab)
    return (fa - fb) / (fa + fb)


def remap(swr_of_v: np.ndarray, v: np.ndarray, u: np.ndarray, k: int = 11) -> np.ndarray:
    """The remap v(u) so that SWR^-1 along the line follows the ideal Fig. 7a curve.

    ``swr_of_v`` is SWR^-1 measured or predicted at ``v`` (increasing v from -1 to +1). The
    inverse is taken on its monotone envelope (noise cannot fold it) and u = +-1 map to the
    line's ends. Matching signed SWR^-1 matches TWR too, since |SWR^-1| = (1-TWR)/(1+TWR).
    """
    v = np.asarray(v, float)
    s = np.maximum.accumulate(np.asarray(swr_of_v, float))
    s = s + np.arange(s.size) * 1e-12  # strictly increasing for interpolation
    target = ideal_swr(np.asarray(u, float), k)
    out = np.interp(target, s, v)
    out = np.where(np.asarray(u) >= 1.0, 1.0, np.where(np.asarray(u) <= -1.0, -1.0, out))
    return out
