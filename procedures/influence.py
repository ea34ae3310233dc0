"""The actuators' influence on the ring's waves, identified on the bench, and what follows from it.

At a fixed drive frequency the ring is linear: the forward and backward wave amplitudes are

    A_f = sum_r bf_r a_r e^{-i phi_r},    A_b = sum_r bb_r a_r e^{-i phi_r}

for drive amplitudes a_r (fraction of full scale) and phases phi_r (NOTES.md convention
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

import numpy as np

from labctl.errors import InputError
from labctl.wavemap import Line, ideal_twr, minima_from_coefficients, wave_sums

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


def drive_vector(amplitudes: np.ndarray, phases: np.ndarray) -> np.ndarray:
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
class WavePoint:
    """A travelling-wave point: phases (rad) where the unwanted wave vanishes."""

    phi2: float
    phi3: float
    direction: int  # +1: A_b = 0 (wave toward +theta); -1: A_f = 0
    amplitude: float  # predicted |A| of the wanted wave (m) at unit drive
    strong: bool


def travelling_points(infl: Influence) -> list[WavePoint]:
    """Every TWR = 0 point of the identified bench at equal unit drive amplitudes.

    Uses the closed-form triangle solution of :func:`labctl.wavemap.minima_from_coefficients`
    on the identified coefficients (strong points first).
    """
    out = []
    for m in minima_from_coefficients(infl.bf, infl.bb):
        out.append(WavePoint(m.phi2, m.phi3, m.direction, m.amplitude, m.strong))
    return out


def newton_step(infl: Influence, phases: tuple[float, float], unwanted: complex,
                direction: int, amplitude: float) -> tuple[float, float]:
    """One Newton step of (phi2, phi3) that drives the measured unwanted wave to zero.

    The Jacobian comes from the identified coefficients; the residual is the *measured*
    complex amplitude of the wave that should vanish (A_b for direction +1, A_f for -1).
    """
    b = infl.bb if direction > 0 else infl.bf
    t2 = amplitude * b[1] * np.exp(-1j * phases[0])
    t3 = amplitude * b[2] * np.exp(-1j * phases[1])
    J = np.array([[(-1j * t2).real, (-1j * t3).real], [(-1j * t2).imag, (-1j * t3).imag]])
    step = np.linalg.solve(J, [unwanted.real, unwanted.imag])
    return float(phases[0] - step[0]), float(phases[1] - step[1])


def phase_sigma(infl: Influence, phases: tuple[float, float], direction: int,
                amplitude: float, sigma_a: float) -> tuple[float, float]:
    """Standard errors (rad) of a point's phases from the noise ``sigma_a`` (m) of its residual."""
    b = infl.bb if direction > 0 else infl.bf
    t2 = amplitude * b[1] * np.exp(-1j * phases[0])
    t3 = amplitude * b[2] * np.exp(-1j * phases[1])
    J = np.array([[(-1j * t2).real, (-1j * t3).real], [(-1j * t2).imag, (-1j * t3).imag]])
    Ji = np.linalg.inv(J)
    cov = (sigma_a**2 / 2.0) * (Ji @ Ji.T)  # complex sigma splits evenly over re and im
    return float(math.sqrt(cov[0, 0])), float(math.sqrt(cov[1, 1]))


def line_through(plus: tuple[float, float], minus: tuple[float, float],
                 infl: Influence, samples: int = 201) -> Line:
    """The Eq. 28 line with u = +1 at ``plus`` and u = -1 at ``minus``.

    Phases are defined modulo 2 pi, so four straight lines join the two points on the torus.
    The one chosen keeps the largest minimum predicted RMS amplitude along the way: it crosses
    the strong standing-wave region and never the weak all-in-phase corner, where the ring
    (and with it the levitation) would collapse.
    """
    candidates: list[tuple[float, float, Line]] = []
    u = np.linspace(-1.0, 1.0, samples)
    for d2 in (-TWO_PI, 0.0, TWO_PI):
        for d3 in (-TWO_PI, 0.0, TWO_PI):
            m2, m3 = minus[0] + d2, minus[1] + d3
            if abs(plus[0] - m2) > TWO_PI or abs(plus[1] - m3) > TWO_PI:
                continue
            line = Line(s2=(plus[0] - m2) / TWO_PI, c2=(plus[0] + m2) / TWO_PI,
                        s3=-(plus[1] - m3) / TWO_PI, c3=(plus[1] + m3) / TWO_PI)
            p2, p3 = line.phases(u)
            af, ab = wave_sums(infl.bf, infl.bb, p2, p3)
            worst = float(np.min(np.sqrt(np.abs(af) ** 2 + np.abs(ab) ** 2)))
            candidates.append((worst, math.hypot(line.s2, line.s3), line))
    best = max(c[0] for c in candidates)
    # Symmetric benches have equivalent lines (the ideal bench has three); among those within
    # 1% of the best, take the shortest, which on the ideal bench is Eq. 27.
    near = [c for c in candidates if c[0] >= 0.99 * best]
    return _normalised(min(near, key=lambda c: c[1])[2])


def _normalised(line: Line) -> Line:
    """Shift offsets into [0, 2) (phases mod 2 pi) without changing the phases it produces."""
    c2 = line.c2 % 2.0
    c3 = line.c3 % 2.0
    return Line(s2=line.s2, c2=c2, s3=line.s3, c3=c3)


def symmetric_fit(line: Line) -> tuple[float, float]:
    """Least-squares (s, c) of the paper's symmetric form through the line's end points.

    phi2 = (s u + c) pi, phi3 = (-s u + c) pi fitted to phi2(+-1), phi3(+-1) of ``line``.
    """
    p2p, p3p = line.phases(1.0)
    p2m, p3m = line.phases(-1.0)
    c = (p2p + p3p + p2m + p3m) / (4 * math.pi)
    s = (p2p - p3p - p2m + p3m) / (4 * math.pi)
    return float(s), float(c)


def ideal_swr(u: np.ndarray, k: int = 11) -> np.ndarray:
    """Signed SWR^-1 of the ideal bench along Eq. 27 as a function of u, +1 forward at u = +1."""
    t = ideal_twr(np.asarray(u, float), k)
    return np.sign(u) * (1 - t) / (1 + t)


def line_swr(infl: Influence, line: Line, v: np.ndarray) -> np.ndarray:
    """Predicted signed SWR^-1 along ``line`` at parameter values ``v``."""
    p2, p3 = line.phases(np.asarray(v, float))
    af, ab = wave_sums(infl.bf, infl.bb, p2, p3)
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
