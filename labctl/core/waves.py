"""The modal wave model of the stator ring (paper sections 2.2 and 3.1, Eqs. 2-18, 25-26).

Conventions (fixed for the whole tool; see ``docs/waves.md``, the paper's errata in
``docs/paper.md``):

* ``n`` equally spaced actuators at ``theta_r = 2 pi (r - 1) / n`` (actuator 1 at 0), theta
  counter-clockwise seen from the rotor side. Sensors sit above the actuators.
* Phasors: a real signal ``x(t) = Re(X e^{i w t})``. The drive of actuator ``r`` is
  ``f_r = F_r cos(w t - phi_r)``, phasor ``F_r e^{-i phi_r}``; ``phi_1 = 0`` is the reference.
* Ring displacement in the working doublet ``k``::

      w(theta, t) = Re{[C cos k theta + S sin k theta] e^{iwt}}
                  = Re{A_f e^{i(wt - k theta)} + A_b e^{i(wt + k theta)}}

  with ``A_f = (C + iS)/2`` travelling toward +theta (direction +1) and ``A_b = (C - iS)/2``
  toward -theta (direction -1).
* ``TWR = min(|A_f|, |A_b|) / max(|A_f|, |A_b|)`` (Eq. 14): 0 = pure travelling, 1 = pure
  standing, NaN when both vanish. ``SWR^-1 = (|A_f| - |A_b|) / (|A_f| + |A_b|)`` in [-1, 1],
  sign = direction. Exactly ``|SWR^-1| = (1 - TWR) / (1 + TWR)``; the paper's
  ``|SWR^-1| = 1 - TWR`` holds only at TWR = 0 and 1.

Two normalisations of the modal coordinates appear, and every function says which it uses:

* **T normalisation** (the paper's mode shapes ``phi_c = sqrt(2/n) cos k theta``,
  ``phi_s = sqrt(2/n) sin k theta``, ``phi_0 = sqrt(1/n)``): what ``T @ s`` returns.
* **Physical** surface amplitudes in metres, ``w = C cos k theta + S sin k theta + eta_0``:
  ``(C, S) = sqrt(2/n) (T s)_{c,s}`` and ``eta_0 = sqrt(1/n) (T s)_0`` (the sensor mean).
  Run files, truth and tables use these.

The plain modal model (:func:`modal_response`) is *normalised*: equal modal receptances, a unit
generalised force gives a unit physical modal amplitude, ``(C, S) = (Q_c, Q_s)``.

Only numpy at module level (this module may be imported by CLI commands at call time).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from labctl.core.errors import InputError

__all__ = [
    "ActuatorModel",
    "EllipseFit",
    "PhasorFit",
    "WaveEstimate",
    "WaveState",
    "actuator_angles",
    "check_wavenumber",
    "direction",
    "drive_phasors",
    "estimate_waves",
    "fit_ellipse",
    "forces_from_generalized",
    "generalized_forces",
    "modal_from_sensors",
    "modal_from_waves",
    "modal_response",
    "physical_modal_from_sensors",
    "phasor_fit",
    "rayleigh_mean_factor",
    "swr_inv",
    "t_matrix",
    "twr",
    "wave_amplitudes",
]

#: Mean of |Z| for a circular complex Gaussian Z with E|Z|^2 = 1: sqrt(pi)/2 = 0.8862.
#: |Z| is Rayleigh with scale 1/sqrt(2); its mean is sqrt(pi/2)/sqrt(2).
rayleigh_mean_factor: float = math.sqrt(math.pi) / 2.0


# --------------------------------------------------------------------------------------------
# Geometry and the transformation T (Eqs. 10-12, 25-26)
# --------------------------------------------------------------------------------------------


def _as_int(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        if isinstance(value, (float, np.floating)) and float(value).is_integer():
            return int(value)
        raise InputError(f"{name} must be an integer, got {value!r}",
                         hint=f"give {name} as a whole number, e.g. {name}=11")
    return int(value)


def actuator_angles(n: int) -> np.ndarray:
    """Angular positions of ``n`` equally spaced actuators (and sensors).

    Parameters
    ----------
    n : int
        Number of actuators, >= 1.

    Returns
    -------
    ndarray, shape (n,)
        ``theta_r = 2 pi (r - 1) / n`` in rad, r = 1..n; actuator 1 at 0, counter-clockwise.
    """
    n = _as_int(n, "n")
    if n < 1:
        raise InputError(f"the number of actuators must be >= 1, got n = {n}")
    return 2.0 * np.pi * np.arange(n) / n


def _valid_k(n: int, k: int) -> bool:
    return k >= 1 and (2 * k) % n != 0  # 2k mod n == 0  <=>  k mod n in {0, n/2}


def check_wavenumber(n: int, k: int) -> None:
    """Refuse a ring/wavenumber combination for which the wave cannot be controlled.

    The rows of :func:`t_matrix` are orthonormal, and both doublet modes can be excited and
    observed, iff ``k mod n`` is neither 0 nor ``n/2`` (``sum_r cos k theta_r = 0`` needs
    ``k mod n != 0``; ``sum_r cos^2 k theta_r = n/2`` needs ``2k mod n != 0``).

    Parameters
    ----------
    n : int
        Number of equally spaced actuators; at least 3 (two actuators at pi cannot excite
        both doublet modes, paper section 2.2).
    k : int
        Number of nodal diameters of the working mode, >= 1.

    Raises
    ------
    InputError
        With the reason and the nearest valid ``k`` on either side.
    """
    n = _as_int(n, "n")
    k = _as_int(k, "k")
    if n < 3:
        raise InputError(
            f"n = {n} actuators cannot excite a travelling wave: at least 3 equally spaced "
            "actuators are needed (two at pi apart see the sine mode at its nodes)",
            hint="use n >= 3 (the bench has n = 3)")
    if k < 1:
        raise InputError(f"wavenumber k = {k} is invalid: k counts nodal diameters, k >= 1",
                         hint="the bench's working mode is k = 11")
    if _valid_k(n, k):
        return
    below = next((j for j in range(k - 1, 0, -1) if _valid_k(n, j)), None)
    above = next(j for j in range(k + 1, k + n + 2) if _valid_k(n, j))
    near = " or ".join(f"k = {j}" for j in (below, above) if j is not None)
    if k % n == 0:
        why = (f"k = {k} is a multiple of n = {n}: every actuator sits where sin(k theta) = 0 "
               "and cos(k theta) = 1, so the sine mode cannot be excited or observed and the "
               "cosine mode moves like the uniform mode (the rows of T are not orthonormal)")
    else:
        why = (f"k mod n = n/2 for k = {k}, n = {n}: the actuators sit alternately on crests "
               "and troughs where sin(k theta) = 0, so the sine mode cannot be excited or "
               "observed (the rows of T are not orthonormal)")
    raise InputError(why, hint=f"choose a wavenumber with k mod n not in {{0, n/2}}: {near}")


def t_matrix(n: int, k: int) -> np.ndarray:
    """The transformation T between actuator forces and generalised forces (Eqs. 10-11).

    Parameters
    ----------
    n : int
        Number of actuators (>= 3).
    k : int
        Wavenumber; must pass :func:`check_wavenumber`.

    Returns
    -------
    ndarray, shape (3, n)
        Rows ``sqrt(2/n) cos(k theta_r)``, ``sqrt(2/n) sin(k theta_r)``, ``sqrt(1/n)``.
        The rows are orthonormal (``T @ T.T = I``); for n = 3, ``T^-1 = T^T``.
    """
    check_wavenumber(n, k)
    th = actuator_angles(n)
    a = math.sqrt(2.0 / n)
    return np.vstack([a * np.cos(k * th), a * np.sin(k * th), np.full(n, math.sqrt(1.0 / n))])


def _vector(x: Any, name: str, *, complex_: bool = True) -> np.ndarray:
    arr = np.asarray(x, dtype=complex if complex_ else float)
    if arr.ndim < 1 or arr.shape[-1] < 1:
        raise InputError(f"{name} must be a vector with one entry per actuator, got {arr!r}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} contains NaN or infinite values: {arr!r}")
    return arr


def generalized_forces(F: Any, k: int) -> np.ndarray:
    """Generalised modal forces ``Q = T F`` (Eq. 10).

    Parameters
    ----------
    F : array_like, shape (..., n)
        Complex force phasors of the n actuators (N), e.g. from :func:`drive_phasors`.
    k : int
        Wavenumber.

    Returns
    -------
    ndarray, shape (..., 3)
        ``(Q_c, Q_s, Q_0)`` complex phasors in the T normalisation.
    """
    F = _vector(F, "F")
    return F @ t_matrix(F.shape[-1], k).T


def forces_from_generalized(Q: Any, n: int, k: int) -> np.ndarray:
    """Actuator force phasors that produce the generalised forces ``Q`` (Eq. 12).

    Uses the pseudo-inverse of T. Because the rows of T are orthonormal, ``pinv(T) = T^T``
    exactly for every valid ``(n, k)`` (for n = 3 it is the inverse): the result is the
    minimum-norm force set, and ``generalized_forces(forces_from_generalized(Q)) = Q``.

    Parameters
    ----------
    Q : array_like, shape (..., 3)
        ``(Q_c, Q_s, Q_0)`` complex phasors; set ``Q_0 = 0`` to leave the uniform mode alone.
    n, k : int
        Number of actuators and wavenumber.

    Returns
    -------
    ndarray, shape (..., n)
        Complex force phasors ``F_r e^{-i phi_r}``.
    """
    Q = _vector(Q, "Q")
    if Q.shape[-1] != 3:
        raise InputError(f"Q must have 3 entries (Q_c, Q_s, Q_0), got shape {Q.shape}")
    return Q @ t_matrix(n, k)


def modal_from_sensors(s: Any, k: int) -> np.ndarray:
    """Modal coordinates from the sensors above the actuators, T normalisation (Eq. 26).

    Parameters
    ----------
    s : array_like, shape (..., n)
        Sensor readings (phasors or samples) at ``theta_r``, in m.
    k : int
        Wavenumber.

    Returns
    -------
    ndarray, shape (..., 3)
        ``T s = (eta_c, eta_s, eta_0)`` for mode shapes ``sqrt(2/n) cos k theta`` etc.
        These are ``sqrt(n/2)`` times the physical C, S (1.22 for n = 3); see
        :func:`physical_modal_from_sensors`.
    """
    s = _vector(s, "s")
    return s @ t_matrix(s.shape[-1], k).T


def physical_modal_from_sensors(s: Any, k: int) -> np.ndarray:
    """Physical surface amplitudes ``(C, S, eta_0)`` in metres from sensors at the actuators.

    The sensors read ``s_r = C cos k theta_r + S sin k theta_r + eta_0``; then
    ``(C, S) = sqrt(2/n) (T s)_{c,s}`` and ``eta_0 = sqrt(1/n) (T s)_0`` (the mean reading).

    Parameters
    ----------
    s : array_like, shape (..., n)
        Sensor readings (m), complex phasors or real samples.
    k : int
        Wavenumber. Only ``k mod n`` is observable: other orders alias (docs/waves.md).

    Returns
    -------
    ndarray, shape (..., 3)
        ``(C, S, eta_0)`` in m.
    """
    s = _vector(s, "s")
    n = s.shape[-1]
    q = modal_from_sensors(s, k)
    scale = np.array([math.sqrt(2.0 / n), math.sqrt(2.0 / n), math.sqrt(1.0 / n)])
    return q * scale


def drive_phasors(amplitudes: Any, phases: Any) -> np.ndarray:
    """Complex drive phasors ``F_r e^{-i phi_r}`` for ``f_r = F_r cos(w t - phi_r)``.

    Parameters
    ----------
    amplitudes : array_like
        Force amplitudes ``F_r`` (any consistent unit; broadcast against ``phases``).
    phases : array_like
        Drive phases ``phi_r`` in rad.

    Returns
    -------
    ndarray (complex)
    """
    return np.asarray(amplitudes, dtype=float) * np.exp(-1j * np.asarray(phases, dtype=float))


# --------------------------------------------------------------------------------------------
# Actuators and the plain modal model
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ActuatorModel:
    """Gain and phase lag of each actuator chain (amplifier + Langevin transducer).

    Actuator r applies ``g_r F_r cos(w t - phi_r - lag_r)`` for a commanded
    ``F_r cos(w t - phi_r)`` (the same meaning as the emulator's ``phase_lags_deg``, in rad here).

    Attributes
    ----------
    gains : tuple of float
        Dimensionless gains ``g_r >= 0``.
    phase_lags : tuple of float
        Lags ``lag_r`` in rad (positive = the applied force lags the command).
    """

    gains: tuple[float, ...]
    phase_lags: tuple[float, ...]

    def __post_init__(self) -> None:
        g = tuple(float(x) for x in np.ravel(np.asarray(self.gains, dtype=float)))
        lag = tuple(float(x) for x in np.ravel(np.asarray(self.phase_lags, dtype=float)))
        if len(g) != len(lag):
            raise InputError(f"actuator model: {len(g)} gains but {len(lag)} phase lags",
                             hint="give one gain and one phase lag per actuator")
        if len(g) < 1:
            raise InputError("actuator model: no actuators")
        if not all(math.isfinite(x) and x >= 0 for x in g):
            raise InputError(f"actuator gains must be finite and >= 0, got {g}")
        if not all(math.isfinite(x) for x in lag):
            raise InputError(f"actuator phase lags must be finite (rad), got {lag}")
        object.__setattr__(self, "gains", g)
        object.__setattr__(self, "phase_lags", lag)

    @property
    def n(self) -> int:
        """Number of actuators."""
        return len(self.gains)

    @classmethod
    def ideal(cls, n: int) -> ActuatorModel:
        """``n`` identical actuators: unit gains, no lags."""
        n = _as_int(n, "n")
        return cls((1.0,) * n, (0.0,) * n)

    def applied(self, amplitudes: Any, phases: Any) -> np.ndarray:
        """Phasors of the forces actually applied, ``g_r F_r e^{-i(phi_r + lag_r)}``.

        Parameters
        ----------
        amplitudes : array_like, shape (..., n)
            Commanded amplitudes ``F_r``.
        phases : array_like, shape (..., n)
            Commanded phases ``phi_r`` (rad).
        """
        g = np.asarray(self.gains)
        lag = np.asarray(self.phase_lags)
        return drive_phasors(np.asarray(amplitudes, dtype=float) * g,
                             np.asarray(phases, dtype=float) + lag)


def modal_response(phases: Any, k: int, amplitudes: Any = None,
                   actuators: ActuatorModel | None = None) -> tuple[Any, Any]:
    """Physical modal amplitudes ``(C, S)`` of the plain, normalised modal model.

    Equal modal receptances, no doublet split, no dynamics: a unit generalised force gives a
    unit amplitude, ``(C, S) = (Q_c, Q_s)`` with ``Q = T p`` and ``p`` the applied phasors.
    Results are therefore in units of force amplitude ("normalised"); for equal gains and the
    Eq. 27 path the peak amplitude ``a = |A_f| + |A_b|`` is ``2 sqrt(2/3) = 1.633`` at u = 0 and
    ``1.5 sqrt(2/3) = 1.225`` at u = +-1.

    Parameters
    ----------
    phases : array_like, shape (..., n)
        Commanded drive phases ``phi_r`` (rad); n is the last axis.
    k : int
        Wavenumber.
    amplitudes : array_like, shape (..., n), optional
        Commanded amplitudes ``F_r``; default 1.
    actuators : ActuatorModel, optional
        Gains and lags; default ideal.

    Returns
    -------
    (C, S) : complex ndarrays, shape (...)
    """
    ph = _vector(phases, "phases", complex_=False)
    n = ph.shape[-1]
    amp = np.ones_like(ph) if amplitudes is None else np.asarray(amplitudes, dtype=float)
    act = ActuatorModel.ideal(n) if actuators is None else actuators
    if act.n != n:
        raise InputError(f"{n} phases given but the actuator model has {act.n} actuators")
    q = generalized_forces(act.applied(amp, ph), k)
    return q[..., 0], q[..., 1]


# --------------------------------------------------------------------------------------------
# Travelling-wave decomposition and figures of merit
# --------------------------------------------------------------------------------------------


def wave_amplitudes(C: Any, S: Any) -> tuple[Any, Any]:
    """Forward/backward complex wave amplitudes ``A_f = (C + iS)/2``, ``A_b = (C - iS)/2``.

    ``A_f`` travels toward +theta (``Re A_f e^{i(wt - k theta)}``), ``A_b`` toward -theta.
    Works on arrays; units those of C and S.
    """
    C = np.asarray(C, dtype=complex)
    S = np.asarray(S, dtype=complex)
    return (C + 1j * S) / 2.0, (C - 1j * S) / 2.0


def modal_from_waves(A_f: Any, A_b: Any) -> tuple[Any, Any]:
    """Inverse of :func:`wave_amplitudes`: ``C = A_f + A_b``, ``S = -i (A_f - A_b)``."""
    A_f = np.asarray(A_f, dtype=complex)
    A_b = np.asarray(A_b, dtype=complex)
    return A_f + A_b, -1j * (A_f - A_b)


def twr(A_f: Any, A_b: Any) -> Any:
    """Travelling wave ratio ``min(|A_f|,|A_b|)/max(...)`` (Eq. 14), NaN if both vanish.

    0 = pure travelling wave, 1 = pure standing wave. Vectorised.
    """
    f = np.abs(np.asarray(A_f))
    b = np.abs(np.asarray(A_b))
    hi = np.maximum(f, b)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(hi > 0, np.minimum(f, b) / np.where(hi > 0, hi, 1.0), np.nan)
    return out[()] if out.ndim == 0 else out


def swr_inv(A_f: Any, A_b: Any) -> Any:
    """Signed inverse standing-wave ratio ``(|A_f| - |A_b|)/(|A_f| + |A_b|)`` in [-1, 1].

    +-1 = pure travelling toward +-theta, 0 = standing; NaN if both vanish. Exactly
    ``|SWR^-1| = (1 - TWR)/(1 + TWR)`` (not the paper's ``1 - TWR``). Vectorised.
    """
    f = np.abs(np.asarray(A_f))
    b = np.abs(np.asarray(A_b))
    s = f + b
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(s > 0, (f - b) / np.where(s > 0, s, 1.0), np.nan)
    return out[()] if out.ndim == 0 else out


def direction(A_f: Any, A_b: Any) -> Any:
    """Direction of the dominant wave: +1 toward +theta, -1 toward -theta, 0 if
    ``|A_f| == |A_b|`` exactly (standing, or both zero). Vectorised, integer result."""
    f = np.abs(np.asarray(A_f))
    b = np.abs(np.asarray(A_b))
    out = np.sign(f - b).astype(int)
    return out[()] if out.ndim == 0 else out


@dataclass(frozen=True)
class WaveState:
    """A single-frequency ring vibration as forward and backward complex amplitudes.

    Attributes
    ----------
    A_f, A_b : complex
        Physical amplitudes (m, or normalised units) of the waves toward +theta and -theta.
    """

    A_f: complex
    A_b: complex

    @classmethod
    def from_modal(cls, C: complex, S: complex) -> WaveState:
        """From the modal phasors of ``w = Re{(C cos k theta + S sin k theta) e^{iwt}}``."""
        f, b = wave_amplitudes(C, S)
        return cls(complex(f), complex(b))

    @property
    def twr(self) -> float:
        """min/max of the magnitudes (0 travelling, 1 standing, NaN if zero)."""
        return float(twr(self.A_f, self.A_b))

    @property
    def swr_inv(self) -> float:
        """(|A_f| - |A_b|)/(|A_f| + |A_b|)."""
        return float(swr_inv(self.A_f, self.A_b))

    @property
    def direction(self) -> int:
        """+1, -1, or 0 when exactly standing or undefined."""
        return int(direction(self.A_f, self.A_b))

    @property
    def semi_major(self) -> float:
        """Semi-major axis ``a = |A_f| + |A_b|`` of the (eta_c, eta_s) ellipse (Eq. 13); also
        the peak displacement over the ring and the period."""
        return abs(self.A_f) + abs(self.A_b)

    @property
    def semi_minor(self) -> float:
        """Semi-minor axis ``b = ||A_f| - |A_b||``."""
        return abs(abs(self.A_f) - abs(self.A_b))

    @property
    def rms(self) -> float:
        """``sqrt(|A_f|^2 + |A_b|^2)``: the RMS displacement over ring and period times sqrt 2
        (equals the amplitude of a pure travelling wave)."""
        return math.hypot(abs(self.A_f), abs(self.A_b))


# --------------------------------------------------------------------------------------------
# Measurement side: phasor fits, wave estimates, ellipse fit
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PhasorFit:
    """Result of :func:`phasor_fit`.

    Attributes
    ----------
    X : complex
        Phasor, ``x(t) ~ Re(X e^{i w t}) + offset``.
    sigma : float
        Standard error of X, ``sqrt(E|X_hat - X|^2)`` (both quadratures together; each of
        Re X and Im X has about ``sigma / sqrt 2``). For white noise of rms ``s`` and N samples
        on whole periods, ``sigma = 2 s / sqrt(N)``.
    offset : float
        Constant term (same unit as x).
    residual_rms : float
        RMS of the fit residual (same unit as x).
    """

    X: complex
    sigma: float
    offset: float
    residual_rms: float


def _samples(t: Any, x: Any, names: tuple[str, str]) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(t, dtype=float).ravel()
    x = np.asarray(x, dtype=float).ravel()
    if t.shape != x.shape:
        raise InputError(f"{names[0]} and {names[1]} differ in length ({t.size} vs {x.size})")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(x))):
        raise InputError(f"{names[0]} or {names[1]} contains NaN or infinite samples")
    return t, x


def phasor_fit(t: Any, x: Any, omega: float) -> PhasorFit:
    """Linear least-squares fit ``x(t) = Re(X e^{i omega t}) + offset``.

    The model is linear in ``(Re X, Im X, offset)``:
    ``x = Re X cos(omega t) - Im X sin(omega t) + offset``. On whole periods with uniform
    sampling the estimate equals the capture convention ``X = (2/N) sum x e^{-i omega t}``;
    unlike that sum it stays unbiased on partial periods and with an offset.

    Parameters
    ----------
    t : array_like, shape (N,)
        Sample times (s). Phase is referenced to t = 0 (actuator 1's drive).
    x : array_like, shape (N,)
        Samples.
    omega : float
        Known angular frequency (rad/s), > 0.

    Returns
    -------
    PhasorFit
        Standard error from the residual with N - 3 degrees of freedom.
    """
    t, x = _samples(t, x, ("t", "x"))
    if not (math.isfinite(omega) and omega > 0):
        raise InputError(f"omega must be a positive angular frequency in rad/s, got {omega}")
    N = t.size
    if N < 4:
        raise InputError(f"phasor fit needs at least 4 samples, got {N}")
    # Phase stays referenced to t = 0 (actuator 1's drive), so t is not re-centred.
    ph = omega * t
    A = np.column_stack([np.cos(ph), -np.sin(ph), np.ones(N)])
    coef, *_ = np.linalg.lstsq(A, x, rcond=None)
    resid = x - A @ coef
    rss = float(resid @ resid)
    s2 = rss / (N - 3)
    try:
        cov = s2 * np.linalg.inv(A.T @ A)
    except np.linalg.LinAlgError as exc:
        raise InputError("phasor fit is singular: the samples do not span a period",
                         hint="capture at least one whole period at >2 samples per period") from exc
    sigma = math.sqrt(max(cov[0, 0] + cov[1, 1], 0.0))
    return PhasorFit(complex(coef[0], coef[1]), sigma, float(coef[2]), math.sqrt(rss / N))


@dataclass(frozen=True)
class WaveEstimate:
    """Result of :func:`estimate_waves` (units those of ``eta_c``, ``eta_s``).

    Attributes
    ----------
    C, S : complex
        Fitted modal phasors.
    A_f, A_b : complex
        Wave amplitudes (unbiased: LS estimates are linear in the data).
    sigma_f, sigma_b : float
        Standard errors ``sqrt(E|dA|^2)`` of A_f and A_b.
    twr : float
        ``min(|A_f|,|A_b|)/max`` from the estimates (biased upward near 0 by noise).
    twr_floor : float
        Mean TWR that a truly vanishing smaller component would show from noise alone:
        ``(sqrt(pi)/2) sigma_small / |A_dominant|`` (Rayleigh mean, 0.886 sigma).
    twr_threshold : float
        TWR above which the smaller component is significant at level ``alpha``:
        ``sqrt(-ln alpha) sigma_small / |A_dominant|``.
    twr_significant : bool
        ``twr > twr_threshold``: the measured TWR is not explained by noise alone.
    swr_inv : float
    direction : int
    residual_rms : float
        RMS residual of the two phasor fits together.
    """

    C: complex
    S: complex
    A_f: complex
    A_b: complex
    sigma_f: float
    sigma_b: float
    twr: float
    twr_floor: float
    twr_threshold: float
    twr_significant: bool
    swr_inv: float
    direction: int
    residual_rms: float


def estimate_waves(t: Any, eta_c: Any, eta_s: Any, omega: float,
                   alpha: float = 1e-3) -> WaveEstimate:
    """Estimate the forward/backward waves from time series of the two modal coordinates.

    ``C`` and ``S`` come from independent :func:`phasor_fit` calls; with independent noise in
    the two channels ``E|dA_f|^2 = E|dA_b|^2 = (sigma_C^2 + sigma_S^2)/4``.

    Noise floor: if the smaller wave is truly zero, its estimate is circular complex
    Gaussian with ``E|dA|^2 = sigma^2``, so ``|A|`` is Rayleigh distributed with mean
    ``(sqrt(pi)/2) sigma = 0.886 sigma`` and ``P(|A| > r) = exp(-r^2/sigma^2)``. Hence
    ``twr_floor = 0.886 sigma_small/|A_dominant|`` and the threshold at false-alarm
    probability ``alpha`` is ``sqrt(-ln alpha) sigma_small/|A_dominant|`` (2.63 sigma for
    1e-3). When driving TWR to zero, drive the complex A (unbiased), not ``|A|``.

    Parameters
    ----------
    t : array_like (N,)
        Sample times (s).
    eta_c, eta_s : array_like (N,)
        Modal coordinates (any one normalisation for both; the amplitudes come out in it).
    omega : float
        Drive angular frequency (rad/s).
    alpha : float
        False-alarm probability for ``twr_significant``, in (0, 1).

    Returns
    -------
    WaveEstimate
    """
    if not (0.0 < alpha < 1.0):
        raise InputError(f"alpha must be in (0, 1), got {alpha}")
    fc = phasor_fit(t, eta_c, omega)
    fs = phasor_fit(t, eta_s, omega)
    A_f, A_b = wave_amplitudes(fc.X, fs.X)
    A_f, A_b = complex(A_f), complex(A_b)
    sig = 0.5 * math.hypot(fc.sigma, fs.sigma)
    big = max(abs(A_f), abs(A_b))
    r = float(twr(A_f, A_b))
    floor = rayleigh_mean_factor * sig / big if big > 0 else math.nan
    thr = math.sqrt(-math.log(alpha)) * sig / big if big > 0 else math.nan
    return WaveEstimate(
        C=complex(fc.X), S=complex(fs.X), A_f=A_f, A_b=A_b, sigma_f=sig, sigma_b=sig,
        twr=r, twr_floor=floor, twr_threshold=thr,
        twr_significant=bool(r > thr) if math.isfinite(r) and math.isfinite(thr) else False,
        swr_inv=float(swr_inv(A_f, A_b)), direction=int(direction(A_f, A_b)),
        residual_rms=math.sqrt(0.5 * (fc.residual_rms ** 2 + fs.residual_rms ** 2)),
    )


@dataclass(frozen=True)
class EllipseFit:
    """Result of :func:`fit_ellipse` (units those of the points).

    Attributes
    ----------
    center : tuple of float
        ``(x0, y0)``: the offsets ``(a_0, b_0)`` of Eq. 13.
    semi_major, semi_minor : float
        Semi-axes, ``semi_major >= semi_minor > 0``.
    angle : float
        Direction of the major axis from the x axis, rad in [0, pi).
    residual_rms : float
        RMS Sampson (first-order geometric) distance of the points from the ellipse.
    twr : float
        ``(a - b)/(a + b)``.
    """

    center: tuple[float, float]
    semi_major: float
    semi_minor: float
    angle: float
    residual_rms: float
    twr: float


def fit_ellipse(x: Any, y: Any) -> EllipseFit:
    """Direct least-squares ellipse fit (Fitzgibbon, in Halir & Flusser's stable form).

    For display and cross-checks of the phase-plane picture (Eq. 13), not for measuring TWR:
    the fit ignores the known frequency and timing, so

    * on clean data it agrees with :func:`estimate_waves` to rounding;
    * with noise comparable to the minor axis (near a standing wave) the algebraic fit
      inflates the minor axis and reports too low a TWR, a bias that does not shrink with more
      samples; near a travelling wave (circle) it fits noise as eccentricity, so its TWR is
      too high and noisier than the phasor estimate;
    * for a pure standing wave the points are collinear and the fit is degenerate
      (``b -> 0``): it raises :class:`InputError`.

    The phasor least-squares estimate of the complex A stays unbiased in all these cases.

    Parameters
    ----------
    x, y : array_like (N,)
        Points, e.g. ``(eta_c(t_j), eta_s(t_j))``; N >= 6.

    Returns
    -------
    EllipseFit
    """
    x, y = _samples(x, y, ("x", "y"))
    if x.size < 6:
        raise InputError(f"ellipse fit needs at least 6 points, got {x.size}")
    # Centre and scale for conditioning; axes scale back linearly, angles are unchanged.
    mx, my = float(x.mean()), float(y.mean())
    scale = float(np.sqrt(np.mean((x - mx) ** 2 + (y - my) ** 2)))
    if not scale > 0:
        raise InputError("ellipse fit: all points coincide (no vibration?)")
    u = (x - mx) / scale
    v = (y - my) / scale
    D1 = np.column_stack([u * u, u * v, v * v])
    D2 = np.column_stack([u, v, np.ones_like(u)])
    S1 = D1.T @ D1
    S2 = D1.T @ D2
    S3 = D2.T @ D2
    degenerate = InputError(
        "ellipse fit is degenerate: the points lie (nearly) on a line or a non-elliptic conic, "
        "as for a standing wave (semi-minor axis -> 0)",
        hint="use estimate_waves (phasor least squares) to measure TWR; the ellipse is for display")
    if np.linalg.cond(S3) > 1e12:
        raise degenerate
    Tm = -np.linalg.solve(S3, S2.T)
    M = S1 + S2 @ Tm
    # Premultiply by inv(C1), C1 = [[0, 0, 2], [0, -1, 0], [2, 0, 0]] (constraint 4AC - B^2 = 1).
    M = np.vstack([M[2] / 2.0, -M[1], M[0] / 2.0])
    _, vecs = np.linalg.eig(M)
    vecs = np.real(vecs)
    cond = 4.0 * vecs[0] * vecs[2] - vecs[1] ** 2
    ok = np.flatnonzero(cond > 0)
    if ok.size == 0:
        raise degenerate
    a1 = vecs[:, ok[np.argmax(cond[ok])]]
    A, B, Cc = a1
    D, E, F = Tm @ a1
    Mq = np.array([[A, B / 2.0], [B / 2.0, Cc]])
    try:
        c0 = np.linalg.solve(2.0 * Mq, [-D, -E])
    except np.linalg.LinAlgError as exc:
        raise degenerate from exc
    F0 = F + 0.5 * (D * c0[0] + E * c0[1])
    lam, ev = np.linalg.eigh(Mq)
    axes2 = -F0 / lam
    if not np.all(axes2 > 0):
        raise degenerate
    axes = np.sqrt(axes2)
    i_major = int(np.argmax(axes))
    a_ax, b_ax = float(axes[i_major]) * scale, float(axes[1 - i_major]) * scale
    vx, vy = ev[:, i_major]
    angle = math.atan2(vy, vx) % math.pi
    # Sampson distance in the scaled frame, converted back to input units.
    val = A * u * u + B * u * v + Cc * v * v + D * u + E * v + F
    gx = 2 * A * u + B * v + D
    gy = B * u + 2 * Cc * v + E
    dist = val / np.sqrt(gx * gx + gy * gy)
    resid = float(np.sqrt(np.mean(dist ** 2))) * scale
    return EllipseFit(
        center=(mx + float(c0[0]) * scale, my + float(c0[1]) * scale),
        semi_major=a_ax, semi_minor=b_ax, angle=angle, residual_rms=resid,
        twr=(a_ax - b_ax) / (a_ax + b_ax),
    )
