"""Laser-vibrometer scan processing (paper section 4.2.1, Figs. 11-13): which wave is in the ring.

Pipeline, per actuator-phase setting (one file, or one labelled group of a file):

1. **Per point** the complex displacement amplitude ``W_j`` at the drive frequency, in the
   phasor convention of ``docs/waves.md`` (``w(t) = Re(W e^{iwt})``), with its standard error
   ``sigma_j = sqrt(E|dW|^2)``: a least-squares sine fit (:func:`labctl.core.waves.phasor_fit`) on
   time data, the window-corrected spectral line on spectra, the interpolated line on FRF /
   cross spectra. Velocity and acceleration are integrated (``W = V/(i w)``, ``-A/w^2``).
2. **Geometry**: ``theta = atan2(y - yc, x - xc) - theta0`` (counter-clockwise about +z, 0 at
   actuator 1), ``r = |(x, y) - centre|``; points off the annulus are refused; points are
   grouped into scan radii where the sorted radii jump by more than ``radius_tol``.
3. **Per radius** a weighted least-squares fit of the circumferential expansion
   ``W(theta) = sum_{m=-M..M} B_m e^{-i m theta}`` (m > 0: wave of wavenumber m toward +theta,
   m < 0: toward -theta). It is the wavenumber spectrum for unequally spaced points and gaps,
   and its covariance carries the cost of the gaps. ``A_f = B_k``, ``A_b = B_{-k}``,
   ``C = A_f + A_b``, ``S = -i (A_f - A_b)`` (the projection onto cos k theta, sin k theta),
   then TWR, signed SWR^-1 and direction from :mod:`labctl.core.waves`. ``M`` is chosen so that the
   neighbours k +- 1 are always in the model (they must be separated from k, not absorbed
   into it) and the variance inflation of A_f, A_b by the gaps stays small; a scan that cannot
   separate k from k +- 1 (VIF > ``VIF_MAX``) is refused.
4. **Cross-check**: the direct ellipse fit (Halir-Flusser, :func:`labctl.core.waves.fit_ellipse`) of
   the points ``(Re W_j, Im W_j)`` (Fig. 12). For display only: it is biased at low SNR and
   degenerate for a standing wave; the reported numbers come from step 3.
5. **Across settings** with control values u: TWR(u), SWR^-1(u) against the wave model's
   prediction along the control line (:func:`labctl.core.wavemap.path_profile`, Fig. 13).

This module never imports ``sim`` (layering rule); file reading is in :mod:`labctl.core.scanio`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from labctl.core.errors import InputError
from labctl.core.scanio import NO_PHASE, PHASE_KINDS, ScanFile, ScanRecord, read_scan
from labctl.core.waves import (
    EllipseFit,
    direction,
    fit_ellipse,
    modal_from_waves,
    phasor_fit,
    rayleigh_mean_factor,
    swr_inv,
    twr,
)

if TYPE_CHECKING:  # pragma: no cover
    from labctl.core.sink import RunSink

__all__ = [
    "VIF_MAX",
    "VIF_WARN",
    "Geometry",
    "PointAmplitudes",
    "RingFit",
    "ScanResult",
    "SettingResult",
    "estimate_frequency",
    "fit_ring",
    "group_radii",
    "point_amplitude",
    "process_scan",
    "data_unit",
    "process_paths",
    "summary",
    "write_result",
]

#: Variance inflation of A_f / A_b (relative to a full, equally spaced ring of the same number
#: of points) above which the scan cannot separate k from k +- 1: refused.
VIF_MAX = 25.0
#: Variance inflation above which a warning says the gaps widened the uncertainty.
VIF_WARN = 2.0
_TWO_PI = 2.0 * math.pi


# --------------------------------------------------------------------------------------------
# Geometry
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Geometry:
    """Ring geometry in the scan's coordinate system (metres, radians).

    Attributes
    ----------
    centre : (float, float)
        Ring centre (m); default the coordinate origin.
    theta0 : float
        Scan-coordinate angle (counter-clockwise from +x about +z, rad) of actuator 1, i.e.
        where the stator's theta = 0 lies.
    r_in, r_out : float
        Annulus radii (m).
    margin : float
        Tolerance on the annulus edges (m).
    clockwise : bool
        The scan's +z points away from the rotor side (theta then runs clockwise in the scan
        coordinates): mirrors theta. Getting this wrong reverses every direction.
    """

    centre: tuple[float, float] = (0.0, 0.0)
    theta0: float = 0.0
    r_in: float = 0.050
    r_out: float = 0.075
    margin: float = 0.5e-3
    clockwise: bool = False

    def polar(self, x: Any, y: Any) -> tuple[np.ndarray, np.ndarray]:
        """Radius (m) and stator angle theta in [0, 2 pi) of scan points."""
        dx = np.asarray(x, dtype=float) - self.centre[0]
        dy = np.asarray(y, dtype=float) - self.centre[1]
        ang = np.arctan2(dy, dx)
        th = (self.theta0 - ang) if self.clockwise else (ang - self.theta0)
        return np.hypot(dx, dy), np.mod(th, _TWO_PI)


def group_radii(r: Any, tol: float = 0.5e-3) -> np.ndarray:
    """Group points into scan radii: a new group wherever the sorted radii jump by > ``tol``.

    Returns
    -------
    ndarray of int
        Group label per point, 0 for the smallest radius.
    """
    r = np.asarray(r, dtype=float)
    order = np.argsort(r, kind="stable")
    jumps = np.diff(r[order]) > tol
    labels_sorted = np.concatenate([[0], np.cumsum(jumps)])
    out = np.empty(r.size, dtype=int)
    out[order] = labels_sorted
    return out


def _circle_centre(x: np.ndarray, y: np.ndarray) -> tuple[float, float] | None:
    """Algebraic (Kasa) circle fit centre, or None if ill-posed."""
    if x.size < 3:
        return None
    A = np.column_stack([x, y, np.ones_like(x)])
    b = x * x + y * y
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    if np.linalg.cond(A) > 1e10:
        return None
    return float(sol[0] / 2), float(sol[1] / 2)


# --------------------------------------------------------------------------------------------
# Per point
# --------------------------------------------------------------------------------------------


def _window_gain(window: str, delta: float) -> float:
    """Amplitude response of an amplitude-normalised window at ``delta`` bins off centre."""
    d = float(delta)
    if window == "rect":
        return abs(float(np.sinc(d)))
    if window == "hann":
        return 1.0 if abs(d) < 1e-12 else abs(float(np.sinc(d)) / (1.0 - d * d))
    if window == "flattop":
        return 1.0  # flat to ~0.01 dB within half a bin
    raise InputError(f"unknown window {window!r}", hint="use hann, flattop or rect")


def _convert(X: complex, sig: float, quantity: str, omega: float | None, where: str
             ) -> tuple[complex, float]:
    """Velocity/acceleration phasors -> displacement (V = i w W, A = -w^2 W)."""
    if quantity in ("displacement", "unknown"):
        return X, sig
    if omega is None:
        raise InputError(f"{where}: {quantity} data need the drive frequency to give "
                         "displacements", hint="pass --freq F (Hz) or '# freq_Hz' in the CSV")
    if quantity == "velocity":
        return X / (1j * omega), sig / omega
    return -X / omega ** 2, sig / omega ** 2


def point_amplitude(rec: ScanRecord, freq_hz: float | None, where: str = "",
                    window: str | None = None) -> tuple[complex, float, list[str]]:
    """Complex displacement amplitude at the drive frequency of one record, with its error.

    Parameters
    ----------
    rec : ScanRecord
        A record of a phase-referenced kind (time, spectrum, frf, cross, phasor).
    freq_hz : float or None
        Drive frequency (Hz); needed except for displacement phasors.
    where : str
        Prefix for messages (file, point).
    window : str, optional
        Window of spectrum data (``hann``, ``flattop``, ``rect``) if the file does not say.

    Returns
    -------
    (W, sigma, notes)
        ``W`` in m (or m per reference unit for FRF / cross spectra), ``sigma`` =
        ``sqrt(E|dW|^2)`` (NaN when it cannot be estimated), notes for the user.
    """
    notes: list[str] = []
    scale = rec.unit.scale
    omega = None if freq_hz is None else _TWO_PI * freq_hz
    sgn = -1.0 if rec.direction < 0 else 1.0  # -Z records: displacement toward -z
    if rec.kind == "phasor":
        X = complex(rec.data[0]) * scale
        sig = float(rec.sigma) * scale if rec.sigma is not None else math.nan
    elif rec.kind == "time":
        if omega is None:
            raise InputError(f"{where}: time data need the drive frequency",
                             hint="pass --freq F (Hz), or let it be estimated")
        fit = phasor_fit(rec.abscissa, np.asarray(rec.data, dtype=float) * scale, omega)
        X, sig = fit.X, fit.sigma
    elif rec.kind in ("spectrum", "frf", "cross"):
        f = np.asarray(rec.abscissa, dtype=float)
        S = np.asarray(rec.data, dtype=complex) * scale
        if freq_hz is None:
            raise InputError(f"{where}: spectral data need the drive frequency")
        if f.size < 2 or not (f[0] - 0.5 * (f[1] - f[0]) <= freq_hz <= f[-1] + 0.5 *
                              (f[-1] - f[-2])):
            raise InputError(f"{where}: the drive frequency {freq_hz:.6g} Hz is outside the "
                             f"data's range {f[0]:.6g}..{f[-1]:.6g} Hz",
                             hint="pass --freq with the drive frequency")
        df = float(f[1] - f[0])
        pos = (freq_hz - f[0]) / df
        if rec.kind == "spectrum":
            j0 = int(np.clip(round(pos), 0, f.size - 1))
            delta = pos - j0
            win = rec.window or window
            if win is None:
                win = "hann"
                if abs(delta) > 0.05:
                    notes.append("spectrum window not stated: Hann assumed for the off-bin "
                                 "amplitude correction (TWR and direction do not depend on it)")
            g = _window_gain(win, delta)
            X = S[j0] / g
            # Noise per line from lines outside the main lobe (white noise is flat).
            far = np.r_[max(0, j0 - 23):max(0, j0 - 3), min(f.size, j0 + 4):min(f.size, j0 + 24)]
            sig = float(np.sqrt(np.mean(np.abs(S[far]) ** 2)) / g) if far.size >= 4 \
                else math.nan
        else:
            j = int(np.clip(math.floor(pos), 0, f.size - 2))
            a = pos - j
            X = complex((1 - a) * S[j] + a * S[j + 1])
            # Neighbouring lines of an FRF follow the resonance, not the noise, and no
            # coherence is at hand: leave the error to the ring fit's residual.
            sig = math.nan
    else:
        raise InputError(f"{where}: {rec.kind} data cannot be used")  # filtered earlier
    X, sig = _convert(complex(X) * sgn, sig, rec.unit.quantity, omega, where)
    return X, sig, notes


def estimate_frequency(records: Sequence[ScanRecord], nominal_hz: float | None = None) -> float:
    """Drive frequency (Hz) common to all records of a scan.

    Time data: the peak of the summed periodogram of all points, refined to a fraction of the
    bin by maximising the summed discrete-time Fourier power. Spectra: the peak of the summed
    line power, interpolated between bins for spectra (Hann formula). FRF / cross: the bin
    nearest ``nominal_hz`` if given, else the peak of the summed |H|^2.

    Raises
    ------
    InputError
        If no frequency can be found (phasor data without ``# freq_Hz``).
    """
    kinds = {r.kind for r in records}
    if kinds <= {"phasor"}:
        raise InputError("the drive frequency is unknown for complex-amplitude data",
                         hint="pass --freq F (Hz) or write '# freq_Hz: F' in the CSV")
    rec0 = records[0]
    if rec0.kind == "time":
        t = np.asarray(rec0.abscissa, dtype=float)
        dt = float(np.median(np.diff(t)))
        X = np.array([np.asarray(r.data, float) - np.mean(r.data) for r in records
                      if r.kind == "time" and len(r.data) == t.size])
        n = t.size
        nfft = 1 << int(math.ceil(math.log2(4 * n)))
        P = np.sum(np.abs(np.fft.rfft(X * np.hanning(n), nfft, axis=1)) ** 2, axis=0)
        P[0] = 0.0
        j = int(np.argmax(P))
        f0 = j / (nfft * dt)
        binw = 1.0 / (nfft * dt)
        tt = t - t[0]

        def power(f: float) -> float:
            # Exact least-squares explained power of a sine + offset at f, summed over the
            # points (the maximum-likelihood frequency for white noise; a plain DTFT peak is
            # pulled by the negative-frequency image on short records).
            ph = 2.0 * math.pi * f * tt
            Q, _ = np.linalg.qr(np.column_stack([np.cos(ph), np.sin(ph), np.ones_like(ph)]))
            return -float(np.sum((X @ Q) ** 2))

        from scipy.optimize import minimize_scalar

        res = minimize_scalar(power, bounds=(f0 - binw, f0 + binw), method="bounded",
                              options={"xatol": 1e-6 * binw})
        return float(res.x)
    f = np.asarray(rec0.abscissa, dtype=float)
    S = np.array([np.asarray(r.data, complex) for r in records if len(r.data) == f.size])
    P = np.sum(np.abs(S) ** 2, axis=0)
    if rec0.kind in ("frf", "cross") and nominal_hz is not None and f[0] <= nominal_hz <= f[-1]:
        return float(f[int(np.argmin(np.abs(f - nominal_hz)))])
    j = int(np.argmax(P))
    if rec0.kind == "spectrum" and 0 < j < f.size - 1:
        a = math.sqrt(P[j])
        right = math.sqrt(P[j + 1]) >= math.sqrt(P[j - 1])
        b = math.sqrt(P[j + 1] if right else P[j - 1])
        d = (2 * b - a) / (a + b)  # Hann two-line interpolation
        return float(f[j] + (d if right else -d) * (f[1] - f[0]))
    return float(f[j])


# --------------------------------------------------------------------------------------------
# Per radius
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RingFit:
    """Wavenumber decomposition of one scan radius.

    Amplitudes are physical (m, or m per reference unit for FRF / cross data) at that radius.

    Attributes
    ----------
    radius : float
        Mean radius (m).
    n_points : int
    m : ndarray of int
        Wavenumbers of the fitted expansion, -M..M (m > 0 toward +theta).
    B : ndarray complex
        Coefficients of ``W(theta) = sum B_m e^{-i m theta}``.
    B_sigma : ndarray
        Their standard errors ``sqrt(E|dB|^2)``.
    k : int
        Working wavenumber.
    A_f, A_b : complex
        ``B_k``, ``B_{-k}``.
    sigma_f, sigma_b : float
    C, S : complex
        Projection onto cos k theta and sin k theta.
    twr, twr_sigma, twr_floor : float
        TWR, its linearised standard error, and the mean TWR noise alone gives for a pure
        travelling wave (``0.886 sigma_small / |A_dominant|``).
    swr_inv, swr_inv_sigma : float
    direction : int
    k_dominant : int
        ``|m|`` with the largest doublet power ``|B_m|^2 + |B_-m|^2``.
    contamination_pct : float
        ``100 sqrt(sum_{|m| != k} |B_m|^2 / sum_m |B_m|^2)``: RMS share of the response not in
        the k doublet (amplitude, not energy).
    contamination_floor_pct : float
        What noise alone contributes to ``contamination_pct`` (from the covariance).
    contaminants : list of (int, float)
        The three largest other wavenumbers (signed m) and their amplitude in % of the RMS
        response.
    residual_pct : float
        RMS of the fit residual relative to the RMS response (wavenumbers beyond M, noise).
    chi2_red : float
        Reduced chi^2 of the weighted fit (NaN when unweighted). Covariances are scaled by
        ``max(1, chi2_red)``.
    vif : float
        Variance inflation of A_f, A_b by gaps and unequal spacing (1 = full equal ring).
    coverage_deg, max_gap_deg : float
        Angular coverage ``360 - largest gap`` and the largest gap between neighbours.
    ellipse : EllipseFit or None
        Direct ellipse fit of (Re W, Im W) (None if degenerate, e.g. a standing wave).
    ellipse_note : str
    theta, W, sigma, points : ndarray
        The points of this radius (theta in rad, sorted).
    warnings : list of str
    """

    radius: float
    n_points: int
    m: np.ndarray
    B: np.ndarray
    B_sigma: np.ndarray
    k: int
    A_f: complex
    A_b: complex
    sigma_f: float
    sigma_b: float
    C: complex
    S: complex
    twr: float
    twr_sigma: float
    twr_floor: float
    swr_inv: float
    swr_inv_sigma: float
    direction: int
    k_dominant: int
    contamination_pct: float
    contamination_floor_pct: float
    contaminants: list[tuple[int, float]]
    residual_pct: float
    chi2_red: float
    vif: float
    coverage_deg: float
    max_gap_deg: float
    ellipse: EllipseFit | None
    ellipse_note: str
    theta: np.ndarray
    W: np.ndarray
    sigma: np.ndarray
    points: np.ndarray
    warnings: list[str] = field(default_factory=list)

    def model(self, theta: Any) -> np.ndarray:
        """The fitted expansion ``sum B_m e^{-i m theta}`` at angles ``theta`` (rad)."""
        th = np.asarray(theta, dtype=float)
        return np.exp(-1j * np.multiply.outer(th, self.m)) @ self.B


def _vif(theta: np.ndarray, M: int, k: int) -> float:
    m = np.arange(-M, M + 1)
    A = np.exp(-1j * np.outer(theta, m))
    G = A.conj().T @ A
    try:
        cov = np.linalg.inv(G)
    except np.linalg.LinAlgError:
        return math.inf
    ik, imk = M + k, M - k
    v = theta.size * max(cov[ik, ik].real, cov[imk, imk].real)
    return float(v) if np.isfinite(v) and v > 0 else math.inf


def _gaps(theta: np.ndarray) -> float:
    th = np.sort(np.mod(theta, _TWO_PI))
    d = np.diff(np.r_[th, th[0] + _TWO_PI])
    return float(d.max())


def fit_ring(theta: Any, W: Any, sigma: Any, k: int, *, where: str = "",
             points: Any = None, m_max: int | None = None) -> RingFit:
    """Least-squares wavenumber decomposition of the complex amplitudes on one circle.

    Model ``W(theta) = sum_{m=-M..M} B_m e^{-i m theta}``, weights ``1/sigma_j^2`` when every
    sigma is finite and > 0 (else unweighted, the noise then estimated from the residual).
    ``M`` starts at ``min(2k, (N - 4) // 2, (0.75 N - 1) // 2)`` (a quarter of the points, at
    least 3, left as residual degrees of freedom), never below ``k + 1`` (k +- 1 must be in
    the model to be separated from k), and is lowered while the variance inflation of A_f,
    A_b exceeds ``VIF_WARN`` (a wide model on a gappy ring inflates it).

    Parameters
    ----------
    theta : array_like (N,)
        Stator angles (rad).
    W : array_like (N,) complex
        Complex amplitudes.
    sigma : array_like (N,)
        Their standard errors ``sqrt(E|dW|^2)`` (NaN if unknown).
    k : int
        Working wavenumber (>= 1).
    where : str
        Names the radius in messages.
    points : array_like, optional
        Point ids (for messages and output).
    m_max : int, optional
        Force the largest wavenumber M.

    Raises
    ------
    InputError
        Too few points, or a coverage that cannot separate k from k +- 1.
    """
    th = np.mod(np.asarray(theta, dtype=float), _TWO_PI)
    Wv = np.asarray(W, dtype=complex)
    sg = np.asarray(sigma, dtype=float)
    pts = np.arange(th.size) if points is None else np.asarray(points)
    order = np.argsort(th, kind="stable")
    th, Wv, sg, pts = th[order], Wv[order], sg[order], pts[order]
    N = th.size
    need = 2 * (k + 1) + 1 + 3
    if N < need:
        raise InputError(f"{where}: only {N} points; separating k = {k} from k +- 1 needs at "
                         f"least {need} points on the circle",
                         hint="scan more points per radius (>= 4k is comfortable)")
    warnings: list[str] = []
    # Up to 2k, keeping a quarter of the points as residual degrees of freedom (the noise
    # and chi^2 estimates need them) but never dropping k +- 1.
    M_top = max(k + 1, min(2 * k, (N - 4) // 2, int((0.75 * N - 1) // 2))) if m_max is None \
        else int(m_max)
    if M_top < k + 1:
        raise InputError(f"{where}: m_max = {M_top} must be at least k + 1 = {k + 1}")
    best: tuple[float, int] | None = None
    M = M_top
    for Mc in range(M_top, k, -1):
        v = _vif(th, Mc, k)
        if best is None or v < best[0] - 1e-9:
            best = (v, Mc)
        if v <= VIF_WARN:
            M = Mc
            break
    else:
        M = best[1] if best else M_top
    vif = _vif(th, M, k)
    gap = _gaps(th)
    coverage = 360.0 - math.degrees(gap)
    if not vif <= VIF_MAX:
        raise InputError(
            f"{where}: the {N} points cover {coverage:.0f} deg of the ring (largest gap "
            f"{math.degrees(gap):.0f} deg): k = {k} cannot be separated from k +- 1 "
            f"(variance inflation {vif:.3g} > {VIF_MAX:g})",
            hint="scan the whole circumference; a partial arc cannot tell k from its "
            "neighbours, so TWR would be wrong")
    if vif > VIF_WARN:
        warnings.append(f"{where}: gaps in the scan (coverage {coverage:.0f} deg, largest gap "
                        f"{math.degrees(gap):.0f} deg) widen the uncertainty of A_f, A_b by "
                        f"x{math.sqrt(vif):.2f}")
    m = np.arange(-M, M + 1)
    A = np.exp(-1j * np.outer(th, m))
    weighted = bool(np.all(np.isfinite(sg)) and np.all(sg > 0))
    w = 1.0 / sg ** 2 if weighted else np.ones(N)
    sw = np.sqrt(w)
    Aw = A * sw[:, None]
    B, *_ = np.linalg.lstsq(Aw, Wv * sw, rcond=None)
    cov = np.linalg.inv(Aw.conj().T @ Aw)
    resid = Wv - A @ B
    dof = N - m.size
    chi2 = float(np.sum(w * np.abs(resid) ** 2))
    if weighted:
        chi2_red = chi2 / dof
        cov = cov * max(1.0, chi2_red)
    else:
        chi2_red = math.nan
        cov = cov * (chi2 / dof)
    Bs = np.sqrt(np.maximum(np.real(np.diag(cov)), 0.0))
    ik, imk = M + k, M - k
    A_f, A_b = complex(B[ik]), complex(B[imk])
    s_f, s_b = float(Bs[ik]), float(Bs[imk])
    f, b = abs(A_f), abs(A_b)
    C, S = (complex(z) for z in modal_from_waves(A_f, A_b))
    t = float(twr(A_f, A_b))
    big, small = (f, b) if f >= b else (b, f)
    s_big, s_small = (s_f, s_b) if f >= b else (s_b, s_f)
    # |A| carries ~sigma/sqrt 2 (its radial component) in the linearised error.
    t_sig = math.hypot(s_small / math.sqrt(2) / big, small * s_big / math.sqrt(2) / big ** 2) \
        if big > 0 else math.nan
    floor = rayleigh_mean_factor * s_small / big if big > 0 else math.nan
    tot = f + b
    sw_sig = (2.0 / tot ** 2) * math.hypot(b * s_f, f * s_b) / math.sqrt(2) if tot > 0 \
        else math.nan
    P = np.abs(B) ** 2
    Etot = float(P.sum())
    other = np.abs(m) != k
    cont = 100.0 * math.sqrt(float(P[other].sum()) / Etot) if Etot > 0 else math.nan
    cfloor = 100.0 * math.sqrt(float(np.real(np.diag(cov))[other].sum()) / Etot) \
        if Etot > 0 else math.nan
    doublet = np.array([P[M + q] + (P[M - q] if q else 0.0) for q in range(M + 1)])
    k_dom = int(np.argmax(doublet))
    idx = np.flatnonzero(other)
    top = idx[np.argsort(-P[idx])][:3]
    contaminants = [(int(m[i]), 100.0 * math.sqrt(P[i] / Etot)) for i in top] if Etot > 0 \
        else []
    resid_pct = 100.0 * math.sqrt(float(np.sum(np.abs(resid) ** 2)) /
                                  float(np.sum(np.abs(Wv) ** 2))) if np.any(Wv) else math.nan
    if k_dom != k:
        warnings.append(f"{where}: the dominant wavenumber is {k_dom}, not k = {k}: is the "
                        "drive frequency at the k mode, and k right?")
    ell: EllipseFit | None
    try:
        ell = fit_ellipse(Wv.real, Wv.imag)
        note = ""
    except InputError as exc:
        ell, note = None, exc.message
    return RingFit(
        radius=float("nan"), n_points=N, m=m, B=B, B_sigma=Bs, k=k, A_f=A_f, A_b=A_b,
        sigma_f=s_f, sigma_b=s_b, C=C, S=S, twr=t, twr_sigma=t_sig, twr_floor=floor,
        swr_inv=float(swr_inv(A_f, A_b)), swr_inv_sigma=sw_sig,
        direction=int(direction(A_f, A_b)), k_dominant=k_dom, contamination_pct=cont,
        contamination_floor_pct=cfloor, contaminants=contaminants, residual_pct=resid_pct,
        chi2_red=chi2_red, vif=vif, coverage_deg=coverage, max_gap_deg=math.degrees(gap),
        ellipse=ell, ellipse_note=note, theta=th, W=Wv, sigma=sg, points=pts,
        warnings=warnings,
    )


# --------------------------------------------------------------------------------------------
# Per setting and across settings
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PointAmplitudes:
    """The per-point amplitudes of one setting (all radii), in record order.

    Attributes
    ----------
    point : ndarray int
    x, y, z, r, theta : ndarray (m, rad)
    W : ndarray complex (m, or m per reference unit)
    sigma : ndarray (same unit; NaN if unknown)
    ring : ndarray int
        Index of the radius group (into ``SettingResult.rings``).
    """

    point: np.ndarray
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    r: np.ndarray
    theta: np.ndarray
    W: np.ndarray
    sigma: np.ndarray
    ring: np.ndarray


@dataclass(frozen=True)
class SettingResult:
    """One actuator-phase setting (one file, or one labelled group of records).

    Attributes
    ----------
    file : str
    label : str
        Setting label from the file (``u=0.5``), "" if the file holds one setting.
    u : float or None
    kind : str
        Data kind (time, spectrum, frf, cross, phasor).
    units : str
        SI units of the amplitudes (``m``, or ``m/V`` for FRF data against a voltage).
    freq_hz : float or None
        Drive frequency used.
    freq_source : str
        ``given``, ``estimated`` or ``file``.
    points : PointAmplitudes
    rings : list of RingFit
        Sorted by radius.
    twr, twr_sigma, swr_inv, swr_inv_sigma : float
        Inverse-variance weighted means over the radii (sigma at least the radii's spread).
    direction : int
    warnings : list of str
    """

    file: str
    label: str
    u: float | None
    kind: str
    units: str
    freq_hz: float | None
    freq_source: str
    points: PointAmplitudes
    rings: list[RingFit]
    twr: float
    twr_sigma: float
    swr_inv: float
    swr_inv_sigma: float
    direction: int
    warnings: list[str]


@dataclass(frozen=True)
class ScanResult:
    """All settings of a scan and, when they carry u, the model comparison.

    Attributes
    ----------
    k : int
    geometry : Geometry
    settings : list of SettingResult
    model : dict or None
        ``u`` (fine grid), ``twr``, ``swr_inv`` of the wave model along the control line,
        ``at_u`` (the model at the measured u) and the line/gains used; None without u.
    warnings : list of str
    """

    k: int
    geometry: Geometry
    settings: list[SettingResult]
    model: dict[str, Any] | None
    warnings: list[str]


def _check_records(sf: ScanFile, recs: list[ScanRecord], label: str) -> list[ScanRecord]:
    where = f"{sf.path}" + (f" ({label})" if label else "")
    refused = [r for r in recs if r.kind in NO_PHASE or r.kind not in PHASE_KINDS]
    if refused:
        r = refused[0]
        what = NO_PHASE.get(r.kind, f"function type '{r.kind}'")
        raise InputError(
            f"{where}: point {r.point} holds {what}, which has no phase reference: magnitudes "
            "alone cannot give A_f, A_b or TWR (a scanning vibrometer measures the points one "
            "after another, so only phases referenced to the drive are comparable)",
            hint="export time data triggered by the generator, or FRF / cross spectra against "
            "the reference channel")
    # Out of plane: +-Z (3), or scalar (0) as a 1-D vibrometer exports its beam direction.
    zrec = [r for r in recs if abs(r.direction) == 3 or r.direction == 0]
    if not zrec:
        raise InputError(f"{where}: no out-of-plane (Z) records; the ring's bending wave is "
                         "measured along z (UFF direction 3, or 0 for a 1-D vibrometer)")
    kinds = {r.kind for r in zrec}
    if len(kinds) > 1:
        first = zrec[0]
        odd = next(r for r in zrec if r.kind != first.kind)
        raise InputError(f"{where}: mixed data kinds: point {first.point} is {first.kind}, "
                         f"point {odd.point} is {odd.kind}",
                         hint="export one kind of data per file")
    first = zrec[0]
    for r in zrec:
        if r.unit.key != first.unit.key:
            raise InputError(
                f"{where}: mixed units: point {first.point} is in "
                f"{first.unit.label or first.unit.si_units} ({first.unit.quantity}), point "
                f"{r.point} in {r.unit.label or r.unit.si_units} ({r.unit.quantity})",
                hint="export every point of a scan in the same units")
    seen: set[int] = set()
    for r in zrec:
        if r.point in seen:
            raise InputError(f"{where}: point {r.point} appears twice",
                             hint="one record per point and setting; label settings in ID "
                             "line 4 ('u=0.5') to hold several in one file")
        seen.add(r.point)
        if r.point not in sf.nodes:
            src = {"15": "dataset 15", "2411": "dataset 2411", "csv": "the CSV"}.get(
                sf.node_source, "")
            raise InputError(f"{where}: point {r.point} has no coordinates"
                             + (f" in {src}" if src else " (no dataset 15 or 2411 in the file)"),
                             hint="export the scan geometry (nodes) with the data")
    if first.kind == "time":
        n0 = len(first.data)
        for r in zrec:
            if len(r.data) != n0:
                raise InputError(f"{where}: point {r.point} has {len(r.data)} samples, point "
                                 f"{first.point} {n0}: inconsistent records")
    return zrec


def _combine(vals: list[float], sigs: list[float]) -> tuple[float, float]:
    v = np.array(vals, dtype=float)
    s = np.array(sigs, dtype=float)
    ok = np.isfinite(v)
    if not ok.any():
        return math.nan, math.nan
    v, s = v[ok], s[ok]
    if np.all(np.isfinite(s) & (s > 0)):
        w = 1 / s ** 2
        mean = float(np.sum(w * v) / np.sum(w))
        err = float(1 / math.sqrt(np.sum(w)))
    else:
        mean, err = float(v.mean()), math.nan
    if v.size > 1:
        err = max(err if math.isfinite(err) else 0.0, float(v.std(ddof=1) / math.sqrt(v.size)))
    return mean, err


def _process_setting(sf: ScanFile, label: str, recs: list[ScanRecord], u: float | None, k: int,
                     geom: Geometry, freq_hz: float | None, nominal_hz: float | None,
                     radius_tol: float, drop_off_annulus: bool, window: str | None
                     ) -> SettingResult:
    where = f"{sf.path}" + (f" ({label})" if label else "")
    recs = _check_records(sf, recs, label)
    warnings: list[str] = []
    kind = recs[0].kind
    src = "given"
    f = freq_hz
    if f is None and "freq_hz" in sf.meta:
        try:
            f, src = float(sf.meta["freq_hz"]), "file"
        except ValueError:
            raise InputError(f"{sf.path}: '# freq_Hz: {sf.meta['freq_hz']}' is not a "
                             "number") from None
    if f is None and not (kind == "phasor" and recs[0].unit.quantity in ("displacement",
                                                                         "unknown")):
        f, src = estimate_frequency(recs, nominal_hz), "estimated"
    if f is None:
        src = "none"
    elif not (math.isfinite(f) and f > 0):
        raise InputError(f"drive frequency {f} Hz must be positive")
    if recs[0].unit.quantity == "unknown":
        warnings.append(f"{where}: the data's units are not stated: amplitudes are in the "
                        "file's units (TWR, SWR^-1 and direction do not depend on them)")
    Wl, Sl = [], []
    for r in recs:
        W, s, notes = point_amplitude(r, f, f"{where}: point {r.point}", window)
        Wl.append(W)
        Sl.append(s)
        for n in notes:
            if n not in warnings:
                warnings.append(n)
    pid = np.array([r.point for r in recs])
    xyz = np.array([[sf.nodes[p].x, sf.nodes[p].y, sf.nodes[p].z] for p in pid])
    rr, th = geom.polar(xyz[:, 0], xyz[:, 1])
    off = (rr < geom.r_in - geom.margin) | (rr > geom.r_out + geom.margin)
    if off.any():
        bad = ", ".join(f"{int(p)} (r = {1e3 * v:.2f} mm)" for p, v in
                        zip(pid[off][:5], rr[off][:5], strict=True))
        more = f" and {int(off.sum()) - 5} more" if off.sum() > 5 else ""
        msg = (f"{where}: {int(off.sum())} point(s) lie off the annulus "
               f"{1e3 * geom.r_in:.1f}..{1e3 * geom.r_out:.1f} mm about the centre "
               f"({1e3 * geom.centre[0]:.2f}, {1e3 * geom.centre[1]:.2f}) mm: {bad}{more}")
        if not drop_off_annulus or off.all():
            raise InputError(msg, hint="check --centre and the coordinates' units (metres "
                             "unless dataset 164 says otherwise), or pass --drop-off-annulus "
                             "to ignore those points")
        warnings.append(msg + ": ignored (--drop-off-annulus)")
    keep = ~off
    pid, xyz, rr, th = pid[keep], xyz[keep], rr[keep], th[keep]
    Wa = np.array(Wl, dtype=complex)[keep]
    Sa = np.array(Sl, dtype=float)[keep]
    groups = group_radii(rr, radius_tol)
    rings: list[RingFit] = []
    ring_of = np.empty(pid.size, dtype=int)
    for g in range(int(groups.max()) + 1):
        sel = groups == g
        rmean = float(rr[sel].mean())
        rw = f"{where}: radius {1e3 * rmean:.2f} mm"
        if sel.sum() < 2 * k + 6:
            plist = ", ".join(str(int(p)) for p in pid[sel][:8])
            raise InputError(
                f"{rw}: only {int(sel.sum())} point(s) (points {plist}) at this radius; "
                f"separating k = {k} from k +- 1 needs at least {2 * k + 6}",
                hint="if the scan has fewer distinct radii than this, the ring centre is "
                "probably wrong (points of one circle spread in radius): check --centre")
        c = _circle_centre(xyz[sel, 0], xyz[sel, 1])
        spread = float(np.ptp(rr[sel]))
        if spread > 4 * radius_tol:
            guess = (f"; the points fit a circle centred at ({c[0]:.5g}, {c[1]:.5g}) m"
                     if c is not None else "")
            raise InputError(
                f"{rw}: the radii of these {int(sel.sum())} points spread over "
                f"{1e3 * spread:.2f} mm: they do not lie on circles about the centre "
                f"({geom.centre[0]:.5g}, {geom.centre[1]:.5g}) m{guess}",
                hint="pass --centre X,Y (m) with the ring centre in the scan's coordinates "
                "(a wrong centre distorts theta and every wave)")
        if c is not None:
            d = math.dist(c, geom.centre)
            if d > 0.1e-3 and d < 0.5 * rmean:
                cx, cy = (round(1e3 * v, 2) + 0.0 for v in c)  # + 0.0: no "-0.00"
                warnings.append(f"{rw}: the points lie on a circle centred at "
                                f"({cx:.2f}, {cy:.2f}) mm, {1e3 * d:.2f} mm "
                                "from the given centre: pass --centre for exact angles")
        fit = fit_ring(th[sel], Wa[sel], Sa[sel], k, where=rw, points=pid[sel])
        fit = RingFit(**{**fit.__dict__, "radius": rmean})
        ring_of[sel] = len(rings)
        rings.append(fit)
        warnings.extend(fit.warnings)
    units = recs[0].unit.si_units if recs[0].unit.quantity != "unknown" else "1"
    if recs[0].unit.quantity != "unknown" and recs[0].unit.per:
        # FRF: response per reference unit; cross spectrum: response times reference.
        units = ("m " if kind == "cross" else "m/") + recs[0].unit.per
    elif recs[0].unit.quantity != "unknown":
        units = "m"
    tw, tws = _combine([r.twr for r in rings], [r.twr_sigma for r in rings])
    sv, svs = _combine([r.swr_inv for r in rings], [r.swr_inv_sigma for r in rings])
    pts = PointAmplitudes(point=pid, x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], r=rr, theta=th,
                          W=Wa, sigma=Sa, ring=ring_of)
    return SettingResult(file=str(sf.path), label=label, u=u, kind=kind, units=units,
                         freq_hz=f, freq_source=src, points=pts, rings=rings, twr=tw,
                         twr_sigma=tws, swr_inv=sv, swr_inv_sigma=svs,
                         direction=int(np.sign(sv)) if math.isfinite(sv) else 0,
                         warnings=warnings)


def process_scan(files: Sequence[ScanFile], *, k: int, geometry: Geometry,
                 u: Sequence[float] | None = None, freq_hz: float | None = None,
                 nominal_hz: float | None = None, radius_tol: float = 0.5e-3,
                 drop_off_annulus: bool = False, window: str | None = None,
                 line: Any = None, gains: Sequence[float] = (1.0, 1.0, 1.0),
                 phase_lags: Sequence[float] = (0.0, 0.0, 0.0)) -> ScanResult:
    """Process one or more scan files into per-radius wave decompositions.

    Parameters
    ----------
    files : sequence of ScanFile
        One file per setting, or files holding several settings (ID line 4 / CSV ``u``).
    k : int
        Working wavenumber.
    geometry : Geometry
    u : sequence of float, optional
        Control value of each setting, in file order then setting order; overrides the u the
        files state.
    freq_hz : float, optional
        Drive frequency (Hz); default from the file or estimated from the data.
    nominal_hz : float, optional
        The bench's nominal frequency (picks the FRF line when no frequency is given).
    radius_tol : float
        Radius jump (m) that starts a new scan radius.
    drop_off_annulus : bool
        Ignore points off the annulus (with a warning) instead of refusing the scan.
    window : str, optional
        Window of spectrum data when the file does not name it.
    line : labctl.core.wavemap.Line, optional
        Control line of the model comparison (default Eq. 27).
    gains, phase_lags : sequence of float
        Actuator gains and lags (rad) of the model comparison.

    Returns
    -------
    ScanResult
    """
    if not files:
        raise InputError("no scan files given")
    groups: list[tuple[ScanFile, str, list[ScanRecord]]] = []
    for sf in files:
        for lab in sf.settings():
            groups.append((sf, lab, [r for r in sf.records if r.setting == lab]))
    if u is not None:
        if len(u) != len(groups):
            per = ", ".join(f"{sf.path.name}: {len(sf.settings())}" for sf in files)
            raise InputError(f"--u has {len(u)} value(s) but the files hold {len(groups)} "
                             f"setting(s) ({per})",
                             hint="give one u per file (or per setting), in file order")
        us: list[float | None] = [float(v) for v in u]
    else:
        us = [g[2][0].u for g in groups]
    settings = [_process_setting(sf, lab, recs, uu, k, geometry, freq_hz, nominal_hz,
                                 radius_tol, drop_off_annulus, window)
                for (sf, lab, recs), uu in zip(groups, us, strict=True)]
    warnings = [w for s in settings for w in s.warnings]
    model = None
    if all(s.u is not None for s in settings):
        from labctl.core.wavemap import EQ27, path_profile

        ln = line if line is not None else EQ27
        uv = np.array([s.u for s in settings], dtype=float)
        lo, hi = min(-1.0, float(uv.min())), max(1.0, float(uv.max()))
        fine = path_profile(k, line=ln, u=np.linspace(lo, hi, 201), gains=gains,
                            phase_lags=phase_lags)
        at = path_profile(k, line=ln, u=uv, gains=gains, phase_lags=phase_lags)
        model = {"u": fine.u, "twr": fine.twr, "swr_inv": fine.swr_inv,
                 "at_u": {"u": uv, "twr": at.twr, "swr_inv": at.swr_inv,
                          "direction": at.direction},
                 "line": {"s2": ln.s2, "c2": ln.c2, "s3": ln.s3, "c3": ln.c3},
                 "gains": list(gains), "phase_lags_rad": list(phase_lags)}
    return ScanResult(k=k, geometry=geometry, settings=settings, model=model,
                      warnings=warnings)


def _num(v: float) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None


def summary(res: ScanResult) -> dict[str, Any]:
    """A JSON-able summary: per setting and per radius at least ``k_dominant``,
    ``contamination_pct``, ``twr``, ``swr_inv``, ``direction`` (amplitudes in the setting's
    ``units``; complex values as ``{"re", "im"}``)."""
    out_settings = []
    for i, s in enumerate(res.settings):
        radii = []
        for rf in s.rings:
            e = rf.ellipse
            radii.append({
                "radius_m": rf.radius, "n_points": rf.n_points, "k": rf.k,
                "k_dominant": rf.k_dominant, "contamination_pct": rf.contamination_pct,
                "contamination_floor_pct": rf.contamination_floor_pct,
                "contaminants": [{"m": m, "pct": p} for m, p in rf.contaminants],
                "twr": rf.twr, "twr_sigma": rf.twr_sigma, "twr_floor": rf.twr_floor,
                "swr_inv": rf.swr_inv, "swr_inv_sigma": rf.swr_inv_sigma,
                "direction": rf.direction,
                "direction_significant": bool(math.isfinite(rf.swr_inv_sigma) and
                                              abs(rf.swr_inv) > 3 * rf.swr_inv_sigma),
                "A_f": rf.A_f, "A_b": rf.A_b, "abs_A_f": abs(rf.A_f), "abs_A_b": abs(rf.A_b),
                "sigma_f": rf.sigma_f, "sigma_b": rf.sigma_b, "C": rf.C, "S": rf.S,
                "peak_amplitude": abs(rf.A_f) + abs(rf.A_b),
                "m_max": int(rf.m.max()), "vif": rf.vif, "chi2_red": rf.chi2_red,
                "residual_pct": rf.residual_pct, "coverage_deg": rf.coverage_deg,
                "max_gap_deg": rf.max_gap_deg,
                "ellipse": None if e is None else {
                    "semi_major": e.semi_major, "semi_minor": e.semi_minor,
                    "angle_rad": e.angle, "center": list(e.center), "twr": e.twr,
                    "residual_rms": e.residual_rms},
                "ellipse_note": rf.ellipse_note,
            })
        out_settings.append({
            "index": i, "file": s.file, "label": s.label, "u": s.u, "kind": s.kind,
            "units": s.units, "freq_Hz": s.freq_hz, "freq_source": s.freq_source,
            "n_points": int(s.points.point.size), "twr": s.twr, "twr_sigma": s.twr_sigma,
            "swr_inv": s.swr_inv, "swr_inv_sigma": s.swr_inv_sigma,
            "direction": s.direction, "radii": radii,
        })
    out: dict[str, Any] = {
        "procedure": "scan", "k": res.k,
        "geometry": {"centre_m": list(res.geometry.centre), "theta0_rad": res.geometry.theta0,
                     "r_in_m": res.geometry.r_in, "r_out_m": res.geometry.r_out,
                     "clockwise": res.geometry.clockwise},
        "settings": out_settings, "warnings": list(res.warnings),
        "conventions": "W(theta) = sum B_m e^{-i m theta}, A_f = B_k toward +theta, "
                       "A_b = B_-k; TWR = min/max (0 travelling); SWR^-1 = (|A_f|-|A_b|)/"
                       "(|A_f|+|A_b|); contamination = RMS share outside |m| = k",
    }
    if res.model is not None:
        at = res.model["at_u"]
        out["model"] = {
            "line": res.model["line"], "gains": res.model["gains"],
            "phase_lags_rad": res.model["phase_lags_rad"],
            "comparison": [{"u": float(uu), "twr_measured": s.twr, "twr_model": float(tm),
                            "swr_inv_measured": s.swr_inv, "swr_inv_model": float(sm)}
                           for uu, tm, sm, s in zip(at["u"], at["twr"], at["swr_inv"],
                                                    res.settings, strict=True)],
        }
    return out


# --------------------------------------------------------------------------------------------
# files in, run file out (``labctl scan``)
# --------------------------------------------------------------------------------------------


def process_paths(paths: Sequence[Any], **options: Any) -> ScanResult:
    """Read scan files (UFF 58 or CSV) and :func:`process_scan` them (same ``options``)."""
    return process_scan([read_scan(f) for f in paths], **options)


def data_unit(res: ScanResult) -> str:
    """One unit for the run file's datasets: the settings' common unit, else ``"1"``.

    Settings in different units (an FRF file next to a time file) are stored as they are,
    labelled "1", with each setting's unit in the JSON summary.
    """
    units = {s.units for s in res.settings}
    return units.pop() if len(units) == 1 else "1"


def write_result(run: RunSink, res: ScanResult, unit: str) -> None:
    """Raw amplitudes, wavenumber spectra, per-radius results and TWR(u) into the run file.

    Parameters
    ----------
    run : RunSink
        The open run.
    res : ScanResult
        From :func:`process_scan`.
    unit : str
        Unit of the amplitudes (:func:`data_unit`).
    """
    _write_points(run, res, unit)
    rings = [(i, rf) for i, s in enumerate(res.settings) for rf in s.rings]
    _write_spectra(run, rings, unit)
    _write_rings(run, rings, unit, default=len(res.settings) == 1)
    if all(s.u is not None for s in res.settings):
        _write_twr_u(run, res)


def _write_points(run: RunSink, res: ScanResult, unit: str) -> None:
    pts = [s.points for s in res.settings]
    setting = np.concatenate([np.full(p.point.size, i) for i, p in enumerate(pts)])
    W = np.concatenate([p.W for p in pts])
    run.write_nxdata(
        "points", signal=("amplitude", np.abs(W), unit),
        axes=[("index", np.arange(W.size), "1")],
        extra=[("W", W, unit), ("sigma", np.concatenate([p.sigma for p in pts]), unit),
               ("point", np.concatenate([p.point for p in pts]), "1"),
               ("setting", setting, "1"), ("ring", np.concatenate([p.ring for p in pts]), "1"),
               ("x", np.concatenate([p.x for p in pts]), "m"),
               ("y", np.concatenate([p.y for p in pts]), "m"),
               ("z", np.concatenate([p.z for p in pts]), "m"),
               ("r", np.concatenate([p.r for p in pts]), "m"),
               ("theta", np.concatenate([p.theta for p in pts]), "rad")],
        attrs={"convention": "w(t) = Re(W e^{i w t}); theta counter-clockwise, 0 at "
               "actuator 1"})


def _write_spectra(run: RunSink, rings: list[tuple[int, RingFit]], unit: str) -> None:
    M = max(int(rf.m.max()) for _, rf in rings)
    m = np.arange(-M, M + 1)
    B = np.full((len(rings), m.size), np.nan + 0j)
    Bs = np.full((len(rings), m.size), np.nan)
    for j, (_, rf) in enumerate(rings):
        sl = slice(M - int(rf.m.max()), M + int(rf.m.max()) + 1)
        B[j, sl] = rf.B
        Bs[j, sl] = rf.B_sigma
    run.write_nxdata(
        "spectra", signal=("amplitude", np.abs(B), unit),
        axes=[("ring_index", np.arange(len(rings)), "1"), ("m", m, "1")],
        extra=[("B", B, unit), ("B_sigma", Bs, unit),
               ("setting", np.array([i for i, _ in rings]), "1"),
               ("radius", np.array([rf.radius for _, rf in rings]), "m")],
        attrs={"convention": "W(theta) = sum_m B_m e^{-i m theta}; m > 0 toward +theta; "
               "NaN outside each ring's fitted range"})


def _write_rings(run: RunSink, rings: list[tuple[int, RingFit]], unit: str, *,
                 default: bool) -> None:
    col = {name: np.array([getattr(rf, name) for _, rf in rings]) for name in
           ("twr", "twr_sigma", "twr_floor", "swr_inv", "swr_inv_sigma", "direction",
            "k_dominant", "contamination_pct", "contamination_floor_pct", "A_f", "A_b",
            "sigma_f", "sigma_b", "radius", "vif", "coverage_deg")}
    run.write_nxdata(
        "rings", signal=("twr", col["twr"], "1"),
        axes=[("ring_index", np.arange(len(rings)), "1")],
        extra=[("setting", np.array([i for i, _ in rings]), "1"),
               ("radius", col["radius"], "m"), ("twr_sigma", col["twr_sigma"], "1"),
               ("twr_floor", col["twr_floor"], "1"), ("swr_inv", col["swr_inv"], "1"),
               ("swr_inv_sigma", col["swr_inv_sigma"], "1"),
               ("direction", col["direction"], "1"), ("k_dominant", col["k_dominant"], "1"),
               ("contamination", col["contamination_pct"] / 100.0, "1"),
               ("contamination_floor", col["contamination_floor_pct"] / 100.0, "1"),
               ("A_f", col["A_f"], unit), ("A_b", col["A_b"], unit),
               ("sigma_f", col["sigma_f"], unit), ("sigma_b", col["sigma_b"], unit),
               ("vif", col["vif"], "1"),
               ("coverage", np.deg2rad(col["coverage_deg"]), "rad")],
        default=default)


def _write_twr_u(run: RunSink, res: ScanResult) -> None:
    uv = np.array([s.u for s in res.settings], dtype=float)
    extra = [("swr_inv", np.array([s.swr_inv for s in res.settings]), "1"),
             ("twr_sigma", np.array([s.twr_sigma for s in res.settings]), "1"),
             ("swr_inv_sigma", np.array([s.swr_inv_sigma for s in res.settings]), "1")]
    if res.model is not None:
        extra += [("twr_model", res.model["at_u"]["twr"], "1"),
                  ("swr_inv_model", res.model["at_u"]["swr_inv"], "1")]
    run.write_nxdata("twr_u", signal=("twr", np.array([s.twr for s in res.settings]), "1"),
                     axes=[("u", uv, "1")], extra=extra,
                     default=len(res.settings) > 1)
