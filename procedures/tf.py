"""Sine-dwell measurement of the plant u -> theta (``labctl tf``, section 4.3, Fig. 16).

Method (the reasoning, and what the emulator shows, is in docs/tf.md):

* **Operating point: a bias speed, open loop (default).** The bearing's stiction is a dead
  zone at rest, and Coulomb friction flips with every reversal of the speed: around w = 0 the
  plant is not linear. So the rotor is spun at a bias ``u0`` (default 0.5) to a steady speed
  w0 (device-timed encoder windows until the speed stops changing), and the modulation is
  kept small enough that the speed never reverses (velocity amplitude <= ``max_swing`` |w0|).
  There the Coulomb torque is constant and the drag ``c1 w + c2 sign(w) w^2`` linearises to
  ``(c1 + 2 c2 |w0|) dw``: the double integrator becomes ``1/(s (s + a))`` with the real
  pole ``a = (c1 + 2 c2 |w0|)/J``, which the fit estimates. Open loop is possible because the
  drag makes the speed stable; the angle's ramp w0 t is absorbed by the drift regressor.
* **Closed loop (``closed_loop=True``)**: a stabilising low-gain position loop (``kp``,
  ``kd``) holds the rotor and the FPGA adds ``u0 + U0 sin`` to its output. Both the applied
  u (logged) and theta are demodulated against the reference sine and G = Theta/U (the
  indirect estimate; noise on theta feeds back into u but is uncorrelated with the
  reference, so it does not bias the ratio). The rotor then reverses every period: use it
  where the rotor must not turn, knowing the bearing friction enters.
* **Per frequency** (ascending, log-spaced): ``u = u0 + U0 sin(2 pi f t)`` by the FPGA's
  ``modulate`` (device-timed), for ``discard + n/f`` seconds in whole periods. The discard is
  ``settle_tc`` time constants ``1/(zeta_p w_p)`` of the slowest decaying pole, the lightly
  damped torsional pair (prior ``pole_freq_hz``, ``pole_damping``; checked against the fit
  afterwards). The integrators never decay: over the kept whole periods theta is fitted by
  least squares with DC, drift, the slow drag-pole transient ``exp(-a t)`` (a found by a
  one-dimensional variable-projection search), and sines at f, 2f, 3f; the 2f and 3f
  amplitudes are the linearity indicator. The uncertainty comes from the residual
  (variance inflated by its lag-1 autocorrelation).
* **Amplitude**: U0 is chosen so the response spans (peak to peak) at least
  ``target_counts`` encoder counts, within |u0| + U0 <= 1, the slew limit through the
  control path, ``max_amp`` and the speed-swing limit; predicted from the previous
  frequency with the double integrator's slope, corrected by re-measuring (at most
  ``attempts`` times). A frequency is resolved when it spans the count target or its
  response is known to ``resolve_sigma`` (relative, default 1 %: with a turning rotor the
  quantisation is dithered, so fewer counts still measure it); the others are flagged
  (``resolved = False``) and kept with their larger uncertainty.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from drivers import LoopSettings, unwrap_counts
from labctl.core.errors import HardwareError, InputError
from procedures import tracking
from procedures.capture import energise
from procedures.frf_fit import FrfFit, fit_frf

if TYPE_CHECKING:  # pragma: no cover
    from drivers import Bench
    from labctl.core.sink import Columns, RunSink, RunStream

TWO_PI = 2.0 * math.pi
#: fewest loop ticks per modulation period: beyond f = rate / this the loop cannot resolve f
MIN_TICKS_PER_PERIOD = 20
#: logged samples per period kept at low frequencies (the log is decimated down to this)
SAMPLES_PER_PERIOD = 250
#: fewest points of a planned grid: its backbone (half of them) must carry the pilot fit
PLANNED_MIN_POINTS = 12
#: half-width of the clusters in half-power half-bandwidths (zeta f) of the pilot's pair
POLE_SPAN, ZERO_SPAN = 2.5, 2.0


@dataclass(frozen=True)
class TfParams:
    """Settings of a sine-dwell measurement (SI units; u and amplitudes in units of u).

    Attributes
    ----------
    f_min_hz, f_max_hz, points : float, float, int
        Band and number of frequencies (ignored if ``freqs_hz`` is given).
    grid : {"planned", "log"}
        ``"log"``: ``points`` log-spaced over the band. ``"planned"`` (default, needs
        ``points >= PLANNED_MIN_POINTS``; fewer fall back to ``"log"`` with a note): half
        of them log-spaced (the backbone), then a pilot fit of the backbone locates the
        torsional pole pair and the zero pair, and the other half is placed around them
        (:func:`plan_clusters`); measured in that order.
    freqs_hz : tuple of float, optional
        Explicit frequencies, Hz.
    u0 : float
        Bias of u: in open loop it sets the bias speed w0 (must be outside the dead zone).
    closed_loop : bool
        Measure inside the position loop (``kp``, 1/rad; ``kd``, s/rad).
    max_amp, pilot_amp : float
        Largest modulation amplitude U0, and the first frequency's trial U0.
    target_counts : float
        Peak-to-peak response wanted, encoder counts.
    resolve_sigma : float
        A point short of ``target_counts`` still counts as resolved when ``sigma_G / |G|``
        is at most this.
    max_swing : float
        Largest velocity amplitude as a fraction of |w0| (open loop: no speed reversal).
    pole_freq_hz, pole_damping : float
        Prior of the torsional pair, for the discarded transient.
    settle_tc : float
        Time constants ``1/(zeta_p w_p)`` discarded at each frequency.
    min_periods, min_window_s : int, float
        The kept window: at least this many periods and seconds.
    attempts : int
        Measurements per frequency to reach the target span.
    spin_window_s, spin_tol, spin_timeout_s : float
        Bias-speed settling: windows of the encoder, relative change accepted, timeout.
    min_bias_speed : float
        Below this |w0| (rad/s) the rotor is taken to be stuck (dead zone).
    delay, lag, zeros : bool
        Fit a pure delay; a first-order lag of the drive; the complex zero pair.
    """

    f_min_hz: float = 0.3
    f_max_hz: float = 30.0
    points: int = 20
    grid: str = "planned"
    freqs_hz: tuple[float, ...] | None = None
    u0: float = 0.5
    closed_loop: bool = False
    kp: float = 0.5
    kd: float = 0.05
    max_amp: float = 0.15
    pilot_amp: float = 0.05
    target_counts: float = 20.0
    resolve_sigma: float = 0.01
    max_swing: float = 0.5
    pole_freq_hz: float = 3.7
    pole_damping: float = 0.03
    settle_tc: float = 6.0
    min_periods: int = 4
    min_window_s: float = 5.0
    attempts: int = 3
    spin_window_s: float = 2.0
    spin_tol: float = 0.01
    spin_timeout_s: float = 90.0
    min_bias_speed: float = 0.05
    delay: bool = True
    lag: bool = True
    zeros: bool = True
    #: follow the ring's resonance with the FPGA's tracker (``--track``, resolved)
    track: bool = False

    @property
    def planned(self) -> bool:
        """Whether the frequencies are planned around the pilot's pole and zero."""
        return (self.freqs_hz is None and self.grid == "planned"
                and self.points >= PLANNED_MIN_POINTS)

    def total_points(self) -> int:
        """How many frequencies the measurement dwells at."""
        return int(self.points) if self.freqs_hz is None else len(self.freqs_hz)

    def frequencies(self) -> np.ndarray:
        """The frequencies measured first, Hz, ascending: all of them, or (planned grid)
        the backbone."""
        if self.freqs_hz is not None:
            return np.sort(np.asarray(self.freqs_hz, float))
        n = math.ceil(self.points / 2) if self.planned else int(self.points)
        return np.geomspace(self.f_min_hz, self.f_max_hz, n)

    def discard_s(self) -> float:
        """Transient discarded at each frequency, s (``settle_tc / (zeta_p w_p)``)."""
        return self.settle_tc / (self.pole_damping * TWO_PI * self.pole_freq_hz)

    def validate(self, loop_rate_hz: float) -> None:
        """Refuse settings out of range (InputError naming the option)."""
        if self.freqs_hz is None:
            if not (0 < self.f_min_hz <= self.f_max_hz) or not math.isfinite(self.f_max_hz):
                raise InputError(f"--fmin {self.f_min_hz:g} / --fmax {self.f_max_hz:g} Hz: "
                                 "need 0 < fmin <= fmax")
            if self.points < 2 and self.f_min_hz != self.f_max_hz:
                raise InputError(f"--points {self.points}: need at least 2 frequencies")
        if self.grid not in ("planned", "log"):
            raise InputError(f"--grid {self.grid!r}: choose planned or log")
        f = self.frequencies()
        if f.size == 0 or not np.all(np.isfinite(f)) or np.any(f <= 0):
            raise InputError("frequencies must be finite and > 0 Hz")
        f_top = loop_rate_hz / MIN_TICKS_PER_PERIOD
        if f.max() > f_top:
            raise InputError(
                f"{f.max():g} Hz is beyond what the {loop_rate_hz:g} Hz loop rate can resolve "
                f"(at least {MIN_TICKS_PER_PERIOD} loop ticks per period: f <= {f_top:g} Hz)",
                hint="lower --fmax, or raise [controller] loop_rate_Hz in the bench TOML")
        if f.min() < 1e-3:
            raise InputError(f"{f.min():g} Hz is below the FPGA's 0.001 Hz modulation floor")
        longest = self.discard_s() + max(self.min_periods / f.min(), self.min_window_s)
        if longest > 3600:
            raise InputError(f"a dwell at {f.min():g} Hz would last {longest:.0f} s, more than "
                             "one FPGA operation (3600 s)", hint="raise --fmin")
        if not -1.0 < self.u0 < 1.0:
            raise InputError(f"--u0 {self.u0:g} must be inside (-1, 1)")
        if not 0 < self.resolve_sigma < 1:
            raise InputError(f"resolve_sigma {self.resolve_sigma:g} must be in (0, 1)")
        if not 0 < self.max_amp <= 1 or not 0 < self.pilot_amp <= 1:
            raise InputError(f"--max-amp {self.max_amp:g} and the pilot amplitude "
                             f"{self.pilot_amp:g} must be in (0, 1]")
        if self.max_amp > 1 - abs(self.u0):
            raise InputError(f"--max-amp {self.max_amp:g} with --u0 {self.u0:g} would drive u "
                             "beyond [-1, 1]", hint=f"use --max-amp <= {1 - abs(self.u0):.3g}")
        if not self.target_counts > 0 or not 0 < self.max_swing <= 1:
            raise InputError("--counts must be > 0 and the swing fraction in (0, 1]")
        if not (self.pole_freq_hz > 0 and 0 < self.pole_damping < 1 and self.settle_tc > 0):
            raise InputError("the torsional prior needs --pole-freq > 0, 0 < --pole-damping "
                             "< 1 and --settle > 0 time constants")
        if self.min_periods < 2 or self.attempts < 1:
            raise InputError("need at least 2 kept periods and 1 attempt per frequency")
        if not self.closed_loop and self.u0 == 0:
            raise InputError("--u0 0 in open loop: no bias speed, the rotor sits in the "
                             "bearing's stiction dead zone",
                             hint="give a bias such as --u0 0.5, or measure --closed-loop")


@dataclass(frozen=True)
class Demod:
    """One dwell, demodulated (phasors: x(t) = Re(X e^{i 2 pi f t}), t from the start of
    the modulation; theta in rad, u in units of u).

    Attributes
    ----------
    theta, u : complex
        Fundamental phasors of the angle and of the applied u.
    g, sigma_g : complex, float
        ``theta/u`` and the standard uncertainty of each of its real components.
    h2, h3 : float
        |theta at 2f| / |theta at f|, likewise 3f (linearity indicator).
    u_h2 : float
        |u at 2f| / |u at f| (0 in open loop).
    drift_rad_s : float
        Mean speed over the window.
    decay_rate : float
        The slow transient's rate found by the search, 1/s.
    residual_rad : float
        rms residual of the theta fit.
    n_periods : int
        Whole periods kept.
    window_s : float
        Their length, s.
    """

    theta: complex
    u: complex
    g: complex
    sigma_g: float
    h2: float
    h3: float
    u_h2: float
    drift_rad_s: float
    decay_rate: float
    residual_rad: float
    n_periods: int
    window_s: float


def _design(t: np.ndarray, t0: float, length: float, w: float, harmonics: int,
            a: float | None) -> np.ndarray:
    tc = (t - (t0 + length / 2)) / (length / 2)
    cols = [np.ones_like(t), tc]
    if a is not None:
        x = a * (t - t0)
        # exp(-a t) minus its DC and slope, scaled to ~1 over the window: tends to the
        # quadratic t^2 as a -> 0, so a slowly decaying and a non-decaying transient both fit
        q = (np.expm1(-x) + x) / max((np.expm1(-a * length) + a * length), 1e-300)
        cols.append(q)
    for k in range(1, harmonics + 1):
        cols += [np.cos(k * w * t), np.sin(k * w * t)]
    return np.stack(cols, axis=1)


def _cov_factor(r: np.ndarray) -> float:
    """Variance inflation for a residual with lag-1 autocorrelation rho (AR(1))."""
    if r.size < 3 or not np.any(r):
        return 1.0
    rho = float(np.dot(r[1:], r[:-1]) / np.dot(r, r))
    rho = min(max(rho, 0.0), 0.99)
    return (1 + rho) / (1 - rho)


def _phasor_sigma(a: np.ndarray, r: np.ndarray, col: int) -> float:
    """Per-component standard uncertainty of the phasor whose (cos, sin) columns start at
    ``col``."""
    dof = max(r.size - a.shape[1], 1)
    var = float(r @ r) / dof * _cov_factor(r)
    cov = np.linalg.pinv(a.T @ a) * var
    return math.sqrt(max((cov[col, col] + cov[col + 1, col + 1]) / 2.0, 0.0))


def demodulate(t: Any, theta: Any, u: Any, freq_hz: float, *, discard_s: float,
               harmonics: int = 3, decay: bool = True) -> Demod:
    """Three-parameter sine fit (with DC, drift, a slow transient and harmonics) of theta and
    u over the whole periods after ``discard_s``.

    Parameters
    ----------
    t : array_like
        Sample times from the start of the modulation, s.
    theta, u : array_like
        Angle (rad) and applied u at those times.
    freq_hz : float
        The modulation frequency, Hz.
    discard_s : float
        Transient discarded at the start, s.
    harmonics : int
        Harmonics fitted (>= 3 for the 2f, 3f indicator).
    decay : bool
        Include the slow transient exp(-a t) (the drag pole; a found by a 1-D search).

    Raises
    ------
    InputError
        Fewer than 2 whole periods after the discard.
    """
    from scipy.optimize import minimize_scalar

    t = np.asarray(t, float)
    th = np.asarray(theta, float)
    uu = np.asarray(u, float)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    t_end = float(t[-1]) + dt
    n_per = int(math.floor((t_end - discard_s) * freq_hz + 1e-6))
    if n_per < 2:
        raise InputError(f"{freq_hz:g} Hz: fewer than 2 whole periods after the "
                         f"{discard_s:.3g} s discard")
    length = n_per / freq_hz
    t0 = t_end - length
    keep = t >= t0 - 1e-9 * max(1.0, abs(t0))
    t, th, uu = t[keep], th[keep], uu[keep]
    w = TWO_PI * freq_hz
    harmonics = max(int(harmonics), 1)
    a_best: float | None = None
    if decay:
        # variable projection in the one nonlinear parameter: project theta and the
        # transient column on the complement of the fixed columns once per a (O(N p))
        fixed = _design(t, t0, length, w, harmonics, None)
        q_f, _ = np.linalg.qr(fixed)
        r0 = th - q_f @ (q_f.T @ th)
        rss0 = float(r0 @ r0)

        def rss(log_a: float) -> float:
            a = math.exp(log_a)
            x = a * (t - t0)
            col_q = np.expm1(-x) + x
            col_q = col_q - q_f @ (q_f.T @ col_q)
            nq = float(col_q @ col_q)
            return rss0 - (float(r0 @ col_q) ** 2 / nq if nq > 0 else 0.0)

        hi = math.log(max(min(20.0, 0.5 * w), 2e-3))
        res = minimize_scalar(rss, bounds=(math.log(1e-3), hi), method="bounded",
                              options={"xatol": 1e-3})
        a_best = float(math.exp(res.x))
    a_mat = _design(t, t0, length, w, harmonics, a_best)
    col = 3 if a_best is not None else 2
    coef, *_ = np.linalg.lstsq(a_mat, np.stack([th, uu], axis=1), rcond=None)
    c_th, c_u = coef[:, 0], coef[:, 1]
    r_th, r_u = th - a_mat @ c_th, uu - a_mat @ c_u

    def ph(c: np.ndarray, k: int) -> complex:
        j = col + 2 * (k - 1)
        return complex(c[j], -c[j + 1])   # c cos + s sin = Re((c - i s) e^{iwt})

    x_th, x_u = ph(c_th, 1), ph(c_u, 1)
    s_th = _phasor_sigma(a_mat, r_th, col)
    s_u = _phasor_sigma(a_mat, r_u, col) if np.any(r_u) else 0.0
    if abs(x_u) == 0:
        raise HardwareError(f"{freq_hz:g} Hz: the logged u carries no modulation")
    g = x_th / x_u
    rel = math.hypot(s_th / max(abs(x_th), 1e-300), s_u / abs(x_u))
    h = [abs(ph(c_th, k)) / max(abs(x_th), 1e-300) if k <= harmonics else math.nan
         for k in (2, 3)]
    u_h2 = abs(ph(c_u, 2)) / abs(x_u) if harmonics >= 2 else math.nan
    drift = float(np.polyfit(t - t0, th, 1)[0])
    return Demod(theta=x_th, u=x_u, g=g, sigma_g=abs(g) * rel, h2=h[0], h3=h[1],
                 u_h2=float(u_h2), drift_rad_s=drift,
                 decay_rate=a_best if a_best is not None else 0.0,
                 residual_rad=float(np.sqrt(np.mean(r_th ** 2))), n_periods=n_per,
                 window_s=length)


@dataclass
class TfPoint:
    """A frequency's accepted measurement."""

    freq_hz: float
    amp_u: float
    demod: Demod
    span_counts: float
    swing: float
    resolved: bool
    attempts: int
    duration_s: float
    max_amp_u: float
    #: grid stage: 0 the backbone (or a log / explicit grid), 1 around the pole pair, 2 the zero
    stage: int = 0
    #: measurement order (the ``point`` column of the raw ``loop_log``)
    dwell: int = 0


@dataclass
class TfResult:
    points: list[TfPoint]
    fit: FrfFit | None
    u0: float
    bias_speed_rad_s: float
    bias_speed_sigma_rad_s: float
    loop_rate_hz: float
    closed_loop: bool
    discard_s: float
    cpr: int
    notes: list[str] = field(default_factory=list)
    params: dict[str, Any] = field(default_factory=dict)
    #: what placed a planned grid's clusters (None: log or explicit grid)
    pilot: dict[str, Any] | None = None
    #: the fit's statistical uncertainties (its ``sigma`` adds the model floor)
    sigma_statistical: dict[str, float] | None = None

    @property
    def freqs_hz(self) -> np.ndarray:
        return np.array([p.freq_hz for p in self.points])

    @property
    def g(self) -> np.ndarray:
        return np.array([p.demod.g for p in self.points])

    @property
    def sigma_g(self) -> np.ndarray:
        return np.array([p.demod.sigma_g for p in self.points])

    def plant_entry(self) -> dict[str, Any]:
        """The bench state's ``plant`` entry (what ``labctl tune`` / ``step-test`` read)."""
        if self.fit is None:
            raise InputError("no model was fitted")
        m = self.fit.model
        num, den = m.coefficients()
        return {"num": num, "den": den, "delay_s": m.delay_s,
                "model": "G(s) = theta/u = num(s)/den(s) exp(-s delay_s), s in rad/s, "
                         "theta in rad, u in units of u (descending powers of s)",
                "params": m.as_dict(), "sigma": dict(self.fit.sigma),
                "chi2_red": self.fit.chi2_red, "u0": self.u0,
                "bias_speed_rad_s": self.bias_speed_rad_s, "loop_rate_hz": self.loop_rate_hz,
                "closed_loop": self.closed_loop,
                "freq_range_hz": [float(self.freqs_hz.min()), float(self.freqs_hz.max())]}

    def summary(self) -> dict[str, Any]:
        pts = [{"freq_hz": p.freq_hz, "amp_u": p.amp_u, "mag": abs(p.demod.g),
                "phase_rad": math.atan2(p.demod.g.imag, p.demod.g.real),
                "sigma": p.demod.sigma_g, "span_counts": p.span_counts, "h2": p.demod.h2,
                "h3": p.demod.h3, "resolved": p.resolved, "swing": p.swing,
                "stage": ("backbone", "pole", "zero")[p.stage], "dwell": p.dwell}
               for p in self.points]
        out: dict[str, Any] = {
            "u0": self.u0, "bias_speed_rad_s": self.bias_speed_rad_s,
            "bias_speed_sigma_rad_s": self.bias_speed_sigma_rad_s,
            "closed_loop": self.closed_loop, "loop_rate_hz": self.loop_rate_hz,
            "discard_s": self.discard_s, "points": pts, "grid_pilot": self.pilot,
            "unresolved_hz": [p.freq_hz for p in self.points if not p.resolved],
            "notes": list(self.notes)}
        if self.fit is not None:
            out["fit"] = self.fit.summary()
            out["fit"]["sigma_statistical"] = self.sigma_statistical
            out["fit"]["model_floor_relative"] = dict(MODEL_FLOOR)
        return out


POINT_COLUMNS: Columns = {
    "freq": "Hz", "amp_u": "1", "G": ("rad", "complex128"), "sigma_G": "rad",
    "theta": ("rad", "complex128"), "u": ("1", "complex128"), "span_counts": "1",
    "swing": "1", "h2": "1", "h3": "1", "u_h2": "1", "drift": "rad/s", "decay_rate": "1/s",
    "residual": "rad", "n_periods": ("1", "int32"), "window": "s", "duration": "s",
    "attempts": ("1", "int32"), "resolved": ("1", "int8"), "max_amp_u": "1",
    "stage": ("1", "int8"), "freq_hz": "Hz",
}
#: how the progress line names a point's grid stage
STAGE_TAGS = {0: "", 1: " (pole)", 2: " (zero)"}
LOG_COLUMNS: Columns = {"point": ("1", "int32"), "attempt": ("1", "int32"), "t": "s",
               "counts": ("1", "int64"), "ref_counts": ("1", "int64"), "u": "1"}


def max_amplitude(bench: Bench, params: TfParams, freq_hz: float) -> float:
    """Largest U0 at ``freq_hz``: |u0| + U0 <= 1, ``max_amp``, and the slew limit of the
    path's amplitude (steepest |da/du| on the swept range x 2 pi f U0 <= 0.9 max slew)."""
    cap = min(params.max_amp, 1.0 - abs(params.u0) - 1e-9)
    path = bench.fpga.path
    slew = 0.9 * bench.limits.max_slew_per_s
    for _ in range(50):
        slope = path.max_slope(params.u0 - cap, params.u0 + cap) if path is not None else 0.0
        if slope * TWO_PI * freq_hz * cap <= slew:
            break
        cap = 0.98 * slew / (slope * TWO_PI * freq_hz)
    return max(cap, 0.0)


def spin_up(bench: Bench, params: TfParams, rate_hz: float, stream: RunStream | None = None
            ) -> tuple[float, float]:
    """Spin to the bias speed: device-timed encoder windows until the mean speed changes by
    less than ``spin_tol`` (relative) between windows.

    Returns w0 (the last window's mean speed, rad/s) and its standard uncertainty: the
    change from the window before and one count over the window each taken as the
    half-width of a uniform distribution, ``sqrt(dw^2 + (q/T)^2) / sqrt(3)`` (rad/s).

    Raises
    ------
    InputError
        The rotor does not turn (|w0| below ``min_bias_speed``: the dead zone) or its speed
        has not settled within ``spin_timeout_s``.
    """
    prev = None
    waited = 0.0
    speed = 0.0
    while waited < params.spin_timeout_s:
        log = bench.encoder.capture(min(rate_hz, 1000.0), params.spin_window_s)
        bench.check()
        if stream is not None:
            stream.append_many(t=log.t_s, counts=log.counts)
        waited += params.spin_window_s
        speed = log.mean_speed()
        tol = params.spin_tol * abs(speed) + 4 * TWO_PI / log.cpr / params.spin_window_s
        if prev is not None and abs(speed - prev) <= tol:
            break
        prev = speed
    else:
        raise InputError(f"the rotor's speed at u0 = {params.u0:g} did not settle within "
                         f"{params.spin_timeout_s:g} s (last {speed:.4g} rad/s)",
                         hint="raise the spin-up timeout, or check the bench")
    if abs(speed) < params.min_bias_speed:
        raise InputError(f"at u0 = {params.u0:g} the rotor turns at {speed:.3g} rad/s, below "
                         f"{params.min_bias_speed:g} rad/s: it is in the bearing's stiction "
                         "dead zone", hint="raise |--u0| (e.g. 0.5), or measure --closed-loop")
    if abs(speed) > 0.8 * bench.limits.max_speed_rad_s:
        raise InputError(f"at u0 = {params.u0:g} the rotor turns at {speed:.3g} rad/s, near "
                         f"the speed limit {bench.limits.max_speed_rad_s:g} rad/s",
                         hint="lower |--u0|")
    change = abs(speed - prev) if prev is not None else abs(speed)
    resolution = TWO_PI / log.cpr / params.spin_window_s
    return float(speed), math.hypot(change, resolution) / math.sqrt(3.0)


class _Dweller:
    """One frequency's dwell, repeated until the span is reached (or a limit), recorded.

    Called with a frequency, its grid stage and optionally the predicted |G| (rad per u) from
    which the first amplitude is chosen; else it is predicted from the previous point with
    the double integrator's slope. Accepted points accumulate in ``points``.
    """

    def __init__(self, bench: Bench, params: TfParams, log_stream: RunStream,
                 pts_stream: RunStream, w0: float, rate: float, cpr: int, discard: float,
                 say: Callable[[str], None]) -> None:
        self.bench, self.params = bench, params
        self.log_stream, self.pts_stream = log_stream, pts_stream
        self.w0, self.rate, self.cpr, self.discard, self.say = w0, rate, cpr, discard, say
        self.points: list[TfPoint] = []
        self.amp = params.pilot_amp
        self.track = tracking.Tracking(False)

    def __call__(self, f: float, stage: int, g_pred: float | None) -> TfPoint:
        params, fpga, cpr = self.params, self.bench.fpga, self.cpr
        aim = 1.5 * params.target_counts
        cap = max_amplitude(self.bench, params, f)
        if cap <= 0:
            raise InputError(f"{f:g} Hz: no modulation amplitude is within the limits")
        if g_pred is None and self.points:
            prev = self.points[-1]
            g_pred = abs(prev.demod.g) * (prev.freq_hz / f) ** 2
        amp = aim * math.pi / (g_pred * cpr) if g_pred else self.amp
        amp = float(min(max(amp, 1e-4), cap))
        n_keep = max(params.min_periods, math.ceil(params.min_window_s * f))
        n_total = math.ceil(self.discard * f) + n_keep
        duration = n_total / f
        # at least SAMPLES_PER_PERIOD logged samples per period (all of them at high f)
        every = max(1, int(self.rate / (SAMPLES_PER_PERIOD * f)))
        index = len(self.points)
        best: TfPoint | None = None
        for attempt in range(params.attempts):
            log = fpga.modulate(params.u0, amp, f, duration, closed_loop=params.closed_loop,
                                log_every=every)
            self.bench.check()
            counts = unwrap_counts(log.counts, 1 << 32)
            t = log.t_s - log.t_s[0]
            self.log_stream.append_many(
                point=np.full(t.size, index), attempt=np.full(t.size, attempt), t=log.t_s,
                counts=counts, ref_counts=np.asarray(log.ref_counts, np.int64), u=log.u)
            d = demodulate(t, counts * (TWO_PI / cpr), log.u, f, discard_s=self.discard,
                           decay=True)
            span = 2 * abs(d.theta) * cpr / TWO_PI
            swing = TWO_PI * f * abs(d.theta) / abs(self.w0) if self.w0 else 0.0
            resolved = (span >= params.target_counts
                        or d.sigma_g <= params.resolve_sigma * abs(d.g))
            best = TfPoint(f, amp, d, span, swing, resolved, attempt + 1, duration, cap,
                           stage, index)
            ok_swing = swing <= params.max_swing
            at_cap = amp >= cap * 0.999
            if ok_swing and (span >= params.target_counts or at_cap) and span <= 8 * aim:
                break
            new = amp * aim / max(span, 1e-12)
            if not ok_swing:
                new = min(new, amp * 0.8 * params.max_swing / swing)
            new = float(min(max(new, 1e-4), cap))
            if abs(new - amp) <= 1e-3 * amp:
                break
            amp = new
        fpga.set_u(params.u0)
        assert best is not None
        self._record(best)
        return best

    def _record(self, best: TfPoint) -> None:
        d = best.demod
        self.pts_stream.append(
            freq=best.freq_hz, amp_u=best.amp_u, G=d.g, sigma_G=d.sigma_g, theta=d.theta,
            u=d.u, span_counts=best.span_counts, swing=best.swing, h2=d.h2, h3=d.h3,
            u_h2=d.u_h2, drift=d.drift_rad_s, decay_rate=d.decay_rate,
            residual=d.residual_rad, n_periods=d.n_periods, window=d.window_s,
            duration=best.duration_s, attempts=best.attempts, resolved=int(best.resolved),
            max_amp_u=best.max_amp_u, stage=best.stage,
            freq_hz=tracking.frequency_now(self.bench, self.track))
        self.points.append(best)
        self.amp = best.amp_u
        flag = "" if best.resolved else (f" (only {best.span_counts:.2g} counts, "
                                         f"{d.sigma_g / abs(d.g):.1%})")
        self.say(f"{best.freq_hz:.3g} Hz{STAGE_TAGS[best.stage]}: |G| {abs(d.g):.3g} rad, "
                 f"U0 {best.amp_u:.3g}{flag}")


def _pilot_fit(points: list[TfPoint], params: TfParams) -> FrfFit | None:
    """The backbone's fit that places a planned grid's clusters (None: it failed): the
    measurement's model, else (too few points for it, or no convergence) one without delay
    and lag, which matter above the band the clusters are for."""
    f = np.array([p.freq_hz for p in points])
    g = np.array([p.demod.g for p in points])
    s = np.array([p.demod.sigma_g for p in points])
    for full in (True, False):
        try:
            return fit_frf(f, g, s, zeros=params.zeros, real_pole=not params.closed_loop,
                           delay=params.delay and full, lag=params.lag and full)
        except (InputError, ValueError, np.linalg.LinAlgError):
            continue
    return None


def cluster_offsets(count: int, span: float) -> np.ndarray:
    """Offsets of a cluster's points in half-power half-bandwidths, ascending: the centre
    (an odd count), the two half-power points, then evenly out to +-``span``."""
    side = np.linspace(1.0, span, count // 2) if count >= 4 else np.ones(count // 2)
    mid = [0.0] if count % 2 else []
    return np.concatenate([-side[::-1], mid, side])


def plan_clusters(fit: FrfFit | None, params: TfParams, f_top: float
                  ) -> tuple[np.ndarray, np.ndarray, dict[str, Any], list[str]]:
    """A planned grid's second half: frequencies around the pilot fit's pole and zero pairs.

    The pole pair gets half of them (the odd one), at :func:`cluster_offsets` half-power
    half-bandwidths ``b = max(zeta_p f_p, 2 sigma(f_p))`` from the pilot's pole (an unsure
    pilot widens its cluster) out to ``POLE_SPAN``; the zero pair the rest, out to
    ``ZERO_SPAN`` of its own. A pair the pilot does
    not place (no fit, outside the band, relative uncertainty above 25 %) gives its points
    to the other; without a usable pole the prior (``pole_freq_hz``, ``pole_damping``) is
    used. Frequencies are kept inside the band and below ``f_top`` (the loop's limit).

    Returns
    -------
    freqs : ndarray
        Hz, in the order to measure (ascending).
    stages : ndarray of int
        1 around the pole pair, 2 around the zero pair.
    pilot : dict
        What placed them: pole and zero frequency (Hz), damping, their source.
    notes : list of str
    """
    n = params.total_points() - params.frequencies().size
    lo, hi = params.f_min_hz, min(params.f_max_hz, f_top)
    notes: list[str] = []

    def usable(f0: float, zeta: float, sig: float) -> bool:
        return (math.isfinite(f0) and math.isfinite(zeta) and lo <= f0 <= hi and zeta > 0
                and math.isfinite(sig) and sig <= 0.25 * f0)

    pilot: dict[str, Any] = {"source": "pilot fit of the backbone"}
    pole = zero = None
    if fit is not None:
        m, sg = fit.model, fit.sigma
        if usable(m.pole_freq_hz, m.pole_damping, sg.get("pole_freq_hz", math.inf)):
            pole = (m.pole_freq_hz, max(m.pole_damping * m.pole_freq_hz,
                                        2 * sg["pole_freq_hz"]))
            pilot.update(pole_freq_hz=m.pole_freq_hz, pole_damping=m.pole_damping)
        if m.has_zeros and usable(m.zero_freq_hz, abs(m.zero_damping),
                                  sg.get("zero_freq_hz", math.inf)):
            zero = (m.zero_freq_hz, max(abs(m.zero_damping) * m.zero_freq_hz,
                                        2 * sg["zero_freq_hz"]))
            pilot.update(zero_freq_hz=m.zero_freq_hz, zero_damping=m.zero_damping)
    if pole is None:
        pole = (params.pole_freq_hz, params.pole_damping * params.pole_freq_hz)
        pilot.update(source="prior (the pilot fit did not place the pole pair)",
                     pole_freq_hz=params.pole_freq_hz, pole_damping=params.pole_damping)
        notes.append(f"the backbone's pilot fit did not place the torsional pole pair: the "
                     f"planned points are around the prior {params.pole_freq_hz:g} Hz")
    n_pole = n if zero is None else n - n // 2
    if zero is None and params.zeros:
        notes.append("the backbone's pilot fit did not place the zero pair: every planned "
                     "point is around the pole pair")
    groups = [(pole, n_pole, POLE_SPAN, 1), (zero, n - n_pole, ZERO_SPAN, 2)]
    freqs: list[float] = []
    stages: list[int] = []
    for pair, count, span, stage in groups:
        if pair is None or count <= 0:
            continue
        f0, b = pair
        for c in cluster_offsets(count, span):
            freqs.append(float(np.clip(f0 + c * b, lo, hi)))
            stages.append(stage)
    order = np.argsort(freqs, kind="stable")
    return np.asarray(freqs)[order], np.asarray(stages, int)[order], pilot, notes



def measure_tf(bench: Bench, run: RunSink, params: TfParams,
               progress: Callable[[str], None] | None = None,
               calibration: dict[str, Any] | None = None) -> TfResult:
    """Sine-dwell at every frequency, then the 4th-order fit; records every dwell.

    The bench must have a control path loaded (a calibration, or Eq. 27 knowingly) and a
    drive frequency set. Streams: ``points`` (one row per accepted frequency), ``loop_log``
    (every raw modulation log: t, counts, u), ``spin_up`` (the bias-speed encoder log).
    With ``params.track`` the FPGA's tracker holds the operating point of ``calibration``
    (default the bench's loaded one); ``points.freq_hz`` is the drive frequency.
    """
    say = progress or (lambda _m: None)
    fpga = bench.fpga
    if fpga.path is None:
        raise InputError("no control path is loaded on the FPGA",
                         hint="run `labctl calibrate` first, or pass --nominal to use the "
                              "paper's Eq. 27 path knowingly")
    ctrl = dict(bench.config.controller or {})
    overrides: dict[str, Any] = dict(ki=0.0, kff_v=0.0, u_bias=0.0, deadzone=0.0)
    if params.closed_loop:
        overrides.update(kp=params.kp, kd=params.kd)
    else:
        overrides.update(kp=0.0, kd=0.0)
    settings = fpga.configure_loop(LoopSettings.from_controller(ctrl, **overrides))
    rate = float(settings.rate_hz)
    params.validate(rate)
    freqs = params.frequencies()
    cpr = int(fpga.encoder_cpr)
    discard = params.discard_s()
    pts_stream = run.stream("points", POINT_COLUMNS, signal="G", axes=["freq"])
    log_stream = run.stream("loop_log", LOG_COLUMNS, signal="counts", axes=["t"])
    energise(bench)
    track = tracking.engage(bench, params.track, calibration)
    fpga.ramp_to_u(params.u0)
    w0 = w0_sigma = 0.0
    if not params.closed_loop:
        spin = run.stream("spin_up", {"t": "s", "counts": ("1", "int64")}, signal="counts",
                          axes=["t"])
        w0, w0_sigma = spin_up(bench, params, rate, spin)
    say(f"bias speed {w0:.3g} rad/s" if not params.closed_loop else "closed loop")
    notes: list[str] = []
    if params.freqs_hz is None and params.grid == "planned" and not params.planned:
        notes.append(f"a planned grid needs --points >= {PLANNED_MIN_POINTS}: "
                     f"{params.points} log-spaced frequencies measured instead")
    dwell = _Dweller(bench, params, log_stream, pts_stream, w0, rate, cpr, discard, say)
    dwell.track = track
    for f in freqs:
        dwell(float(f), 0, None)
    pilot: dict[str, Any] | None = None
    if params.planned:
        backbone = list(dwell.points)
        fit = _pilot_fit(backbone, params)
        extra, stages, pilot, why = plan_clusters(fit, params, rate / MIN_TICKS_PER_PERIOD)
        notes += why
        for f, stage in zip(extra, stages, strict=True):
            g_pred = abs(complex(fit.model.response(np.array([f]))[0])) if fit else None
            dwell(float(f), int(stage), g_pred)
    points = sorted(dwell.points, key=lambda p: p.freq_hz)
    fpga.ramp_to_zero()
    unresolved = [p.freq_hz for p in points if not p.resolved]
    if unresolved:
        notes.append(f"{len(unresolved)} frequencies could not reach a {params.target_counts:g}"
                     f"-count span within the limits and are known to worse than "
                     f"{params.resolve_sigma:.0%}: {', '.join(f'{x:.3g}' for x in unresolved)}"
                     " Hz (kept, weighted by their uncertainty)")
    res = TfResult(points=points, fit=None, u0=params.u0, bias_speed_rad_s=w0,
                   bias_speed_sigma_rad_s=w0_sigma,
                   loop_rate_hz=rate, closed_loop=params.closed_loop, discard_s=discard,
                   cpr=cpr, notes=notes, params=asdict(params), pilot=pilot)
    res.fit = fit_points(res, params)
    check_discard(res, params)
    return res


#: relative systematic error of the fitted pairs, added in quadrature to the fit's statistical
#: uncertainty: the 4th-order model against the emulator's linearised two-inertia rotor
#: (tests/test_tf.py) is off by 40-100 ppm in the pole frequency and 0.4-2 per mille in its
#: damping, more than the planned grid's statistical uncertainty (10-20 ppm, 0.3-0.5 per
#: mille); the floor is 1.5 x the largest seen. A real bench's own model error may be larger.
MODEL_FLOOR = {"pole_freq_hz": 1.5e-4, "zero_freq_hz": 1.5e-4, "pole_damping": 3e-3,
               "zero_damping": 3e-3}


def fit_points(res: TfResult, params: TfParams) -> FrfFit:
    """The 4th-order fit of a measurement (real pole when a bias speed was used); the pairs'
    uncertainties include the model floor (``MODEL_FLOOR``), the fit's own are kept in
    ``res.sigma_statistical``."""
    fit = fit_frf(res.freqs_hz, res.g, res.sigma_g, zeros=params.zeros,
                  real_pole=not res.closed_loop, delay=params.delay, lag=params.lag)
    res.sigma_statistical = dict(fit.sigma)
    m = fit.model
    sigma = dict(fit.sigma)
    for k, rel in MODEL_FLOOR.items():
        if k in sigma:
            sigma[k] = math.hypot(sigma[k], rel * abs(getattr(m, k)))
    return replace(fit, sigma=sigma)


def check_discard(res: TfResult, params: TfParams) -> None:
    """Note when the fitted torsional pair decays slower than the prior the discard used."""
    if res.fit is None:
        return
    m = res.fit.model
    tau_fit = 1.0 / max(m.pole_damping * TWO_PI * m.pole_freq_hz, 1e-12)
    tau_prior = 1.0 / (params.pole_damping * TWO_PI * params.pole_freq_hz)
    if tau_fit > 1.25 * tau_prior:
        res.notes.append(
            f"the fitted torsional pair decays with {tau_fit:.3g} s, slower than the prior's "
            f"{tau_prior:.3g} s: the {res.discard_s:.3g} s discard was "
            f"{res.discard_s / tau_fit:.2g} time constants; rerun with --pole-freq "
            f"{m.pole_freq_hz:.3g} --pole-damping {m.pole_damping:.3g}")
