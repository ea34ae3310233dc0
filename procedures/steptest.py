"""Closed-loop position steps on the FPGA's loop (section 4.4, Fig. 17) and their metrics.

The loop runs on the device at its own rate (default 1 kHz); the host loads the gains, sends
a reference sequence and reads back the log (reference, position, u). Metrics are computed on
``theta - theta(t_step)`` against the commanded step, with the definitions of
python-control's ``step_info`` (10-90 % rise, 2 % settling band, overshoot in % of the step)
but with the commanded step as the final value instead of the last sample (``step_info``
takes the last sample and assumes y(0) = 0); :func:`step_metrics` with ``final="last"``
reproduces ``step_info`` exactly (tested).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from labctl.core.errors import InputError
from procedures.closedloop import (
    Lasting,
    configure,
    error_range,
    lasting_position,
    release,
    run_closed,
    wait_still,
    worst_error,
)
from procedures.tracking import frequency_now

if TYPE_CHECKING:  # pragma: no cover
    from drivers import Bench
    from labctl.core.sink import RunSink


@dataclass(frozen=True)
class StepMetrics:
    """Step-response figures (SI: s, rad); NaN where undefined (e.g. never settles)."""

    rise_time_s: float
    overshoot_pct: float
    settling_time_s: float
    steady_state_error_rad: float
    steady_state_error_counts: float
    iae_rad_s: float
    peak_abs_u: float
    peak_time_s: float


def step_metrics(t: np.ndarray, y: np.ndarray, step: float, *, u: np.ndarray | None = None,
                 cpr: int = 16384, final: str = "command", settle_band: float = 0.02,
                 rise: tuple[float, float] = (0.1, 0.9), tail_s: float | None = None
                 ) -> StepMetrics:
    """Metrics of a step response.

    Parameters
    ----------
    t : array
        Time since the step, s (t[0] = 0 at the step).
    y : array
        Response relative to its value at the step, ``theta - theta(t_step)``, rad.
    step : float
        Commanded step, rad (nonzero).
    u : array, optional
        Loop output, for ``peak_abs_u``.
    cpr : int
        Encoder counts per revolution (steady-state error in counts).
    final : {"command", "last"}
        Final value used for rise, overshoot and settling: the commanded step (what a user
        asked for), or the last sample (python-control's ``step_info`` convention).
    settle_band, rise
        The 2 % band and the 10-90 % rise limits, as fractions of the final value.
    tail_s : float, optional
        Steady-state error = mean over the last ``tail_s`` s (default: last 10 % of the log).

    Returns
    -------
    StepMetrics
    """
    t = np.asarray(t, float)
    y = np.asarray(y, float)
    if t.shape != y.shape or t.size < 3:
        raise InputError("step metrics need matching time and response arrays (>= 3 samples)")
    if step == 0 or not math.isfinite(step):
        raise InputError(f"step metrics need a nonzero finite step, got {step!r}")
    yf = float(y[-1]) if final == "last" else float(step)
    if yf == 0:
        nan = math.nan
        return StepMetrics(nan, nan, nan, nan, nan, nan, nan, nan)
    s = math.copysign(1.0, yf)
    yn = y * s  # positive-going
    yfa = abs(yf)
    lo, hi = rise[0] * yfa, rise[1] * yfa
    i_lo = np.flatnonzero(yn >= lo)
    i_hi = np.flatnonzero(yn >= hi)
    rise_t = float(t[i_hi[0]] - t[i_lo[0]]) if i_lo.size and i_hi.size else math.nan
    peak_i = int(np.argmax(yn))
    over = max(0.0, (yn[peak_i] - yfa) / yfa * 100.0)
    outside = np.flatnonzero(np.abs(yn / yfa - 1) >= settle_band)
    if outside.size == 0:
        settle = float(t[0])
    elif outside[-1] == t.size - 1:
        settle = math.nan  # still outside the band at the end of the log
    else:
        settle = float(t[outside[-1] + 1])
    n_tail = max(1, int(0.1 * t.size)) if tail_s is None else max(
        1, int(np.sum(t >= t[-1] - tail_s)))
    ss = float(step - np.mean(y[-n_tail:]))
    err = np.abs(step - y)
    iae = float(np.sum(0.5 * (err[1:] + err[:-1]) * np.diff(t)))  # trapezoid rule
    peak_u = float(np.max(np.abs(u))) if u is not None and len(u) else math.nan
    return StepMetrics(rise_time_s=rise_t, overshoot_pct=float(over), settling_time_s=settle,
                       steady_state_error_rad=ss,
                       steady_state_error_counts=ss * cpr / (2 * math.pi), iae_rad_s=iae,
                       peak_abs_u=peak_u, peak_time_s=float(t[peak_i]))


def metric_ranges(t: np.ndarray, y: np.ndarray, step: float, *, quantum: float,
                  settle_band: float = 0.02, rise: tuple[float, float] = (0.1, 0.9),
                  tail_s: float | None = None) -> dict[str, tuple[float, float]]:
    """Where the true rise time, settling time, overshoot and steady-state error lie, given
    that every sample of ``y`` is an encoder difference.

    Each sample of ``y`` (a count difference, rad) is within ``quantum`` (one count) of the
    true angle difference, and a threshold crossing lies between two samples. The bounds
    take, for every first crossing and every last excursion, the earliest and the latest
    sample the readings allow, widened by one sample interval; so the true figure of the
    sampled true trace lies inside. Excursions shorter than a sample interval (1 ms at the
    loop's default rate, against responses of ~1 s) are not seen.

    Parameters
    ----------
    t, y, step, settle_band, rise, tail_s
        As :func:`step_metrics` (commanded step as the final value).
    quantum : float
        One encoder count, rad.

    Returns
    -------
    dict
        ``rise_time_range_s``, ``settling_time_range_s`` (s; an upper bound of ``inf``: the
        response may not have settled in the log), ``overshoot_range_pct`` (%),
        ``steady_state_error_range_rad`` (rad) and ``steady_state_error_range_counts``:
        each a (low, high) pair.
    """
    t = np.asarray(t, float)
    yn = np.asarray(y, float) * math.copysign(1.0, step)
    yfa, q = abs(step), float(quantum)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0

    def first(mask: np.ndarray) -> float:
        idx = np.flatnonzero(mask)
        return float(t[idx[0]]) if idx.size else math.inf

    def crossing(thr: float) -> tuple[float, float]:
        # could the true trace be there already / must it be
        return first(yn + q >= thr) - dt, first(yn - q >= thr)

    lo_a, lo_b = crossing(rise[0] * yfa)
    hi_a, hi_b = crossing(rise[1] * yfa)
    rise_rng = (max(hi_a - lo_b, 0.0), hi_b - lo_a)
    band_lo, band_hi = (1 - settle_band) * yfa, (1 + settle_band) * yfa
    surely = np.flatnonzero((yn + q <= band_lo) | (yn - q >= band_hi))
    maybe = np.flatnonzero((yn - q < band_lo) | (yn + q > band_hi))
    settle_lo = float(t[surely[-1]]) if surely.size else float(t[0])
    if not maybe.size:
        settle_hi = float(t[0])
    elif maybe[-1] == t.size - 1:
        settle_hi = math.inf
    else:
        settle_hi = float(t[maybe[-1] + 1])
    peak = float(np.max(yn))
    over = tuple(max(0.0, (p - yfa) / yfa * 100.0) for p in (peak - q, peak + q))
    n_tail = max(1, int(0.1 * t.size)) if tail_s is None else max(
        1, int(np.sum(t >= t[-1] - tail_s)))
    ss = float(step - np.mean(np.asarray(y, float)[-n_tail:]))
    return {"rise_time_range_s": rise_rng, "settling_time_range_s": (settle_lo, settle_hi),
            "overshoot_range_pct": (over[0], over[1]),
            "steady_state_error_range_rad": (ss - q, ss + q),
            "steady_state_error_range_counts": (ss / q - 1.0, ss / q + 1.0)}


@dataclass(frozen=True)
class StepParams:
    """One step test: the step, the timing and the loop settings (SI, rad)."""

    steps_rad: tuple[float, ...] = (math.pi / 2,)
    pre_s: float = 0.2
    hold_s: float = 3.0
    loop: dict[str, Any] = field(default_factory=dict)  # drivers.fpga.LoopSettings fields

    def validate(self) -> None:
        if not self.steps_rad or not all(math.isfinite(s) and s != 0 for s in self.steps_rad):
            raise InputError("--step-deg: give one or more nonzero finite steps")
        if self.pre_s < 0 or self.hold_s <= 0:
            raise InputError("step timing: --pre must be >= 0 s and --hold > 0 s")
        total = self.pre_s + self.hold_s * len(self.steps_rad)
        if total > 3600:
            raise InputError(f"a step test of {total:.0f} s exceeds the FPGA's 3600 s limit")


@dataclass(frozen=True)
class StepCriteria:
    """What a step test must meet (``labctl step-test`` exits 4 beyond it)."""

    max_error_counts: float = 2.0
    max_overshoot_pct: float = 10.0


@dataclass
class StepResult:
    """A step test: the loop log, per-step metrics, and where the rotor ended.

    ``loop_errors_counts[i]`` is the absolute reference minus the encoder at the end of step
    i's hold (from the loop log); ``final`` is the position that lasts after the loop has
    ended and the outputs are off, ``final_error_counts`` its error against the absolute
    reference (counts, positive: short of it in the direction of the reference).
    """

    t: np.ndarray
    ref: np.ndarray
    theta: np.ndarray
    u: np.ndarray
    metrics: list[StepMetrics]
    step_times: list[float]
    loop_errors_counts: list[float] = field(default_factory=list)
    target_counts: int = 0
    final: Lasting | None = None
    pre_swing_counts: float = 0.0
    notes: tuple[str, ...] = ()
    #: per step, where the true figures lie (:func:`metric_ranges`)
    metric_ranges: list[dict[str, tuple[float, float]]] = field(default_factory=list)

    @property
    def loop_error_counts(self) -> float:
        return self.loop_errors_counts[-1]

    @property
    def final_error_counts(self) -> float:
        assert self.final is not None
        return float(self.target_counts - self.final.counts)

    @property
    def final_error_range_counts(self) -> tuple[float, float]:
        """The true lasting error lies in ``(lo, hi]`` (counts): the encoder quantises."""
        return error_range(self.final_error_counts)

    def verdict(self, criteria: StepCriteria) -> dict[str, Any]:
        """``criteria`` against every true error the lasting reading allows (so that
        "passed" holds for the true angle, not only for the count) and every step's
        overshoot."""
        failures = []
        if not worst_error(self.final_error_counts) <= criteria.max_error_counts:
            lo, hi = self.final_error_range_counts
            failures.append(f"the rotor ended {self.final_error_counts:+.0f} counts from the "
                            f"target (the true error in ({lo:+.0f}, {hi:+.0f}] counts; limit "
                            f"{criteria.max_error_counts:g})")
        for i, m in enumerate(self.metrics):
            if not m.overshoot_pct <= criteria.max_overshoot_pct:
                failures.append(f"step {i + 1} overshot by {m.overshoot_pct:.1f} % (limit "
                                f"{criteria.max_overshoot_pct:g} %)")
        return {"max_error_counts": criteria.max_error_counts,
                "max_overshoot_pct": criteria.max_overshoot_pct,
                "passed": not failures, "failures": failures}


def reference(params: StepParams) -> list[tuple[float, float]]:
    """Piecewise-linear reference: hold 0 for ``pre_s``, then each step held ``hold_s``."""
    ref = [(0.0, 0.0)]
    level, t = 0.0, params.pre_s
    for s in params.steps_rad:
        ref.append((t, level))
        level += s
        ref.append((t, level))
        t += params.hold_s
    return ref


def run_steps(bench: Bench, run: RunSink, params: StepParams,
              progress: Callable[[str], None] | None = None) -> StepResult:
    """Load the loop, run the reference on the FPGA, end the loop safely, log, and measure
    the position that lasts.

    The position loop, its logging and its timing are the device's; outputs must be on and a
    control path (the calibration) loaded. On return the outputs are off (ramped) and the
    rotor has stopped (``result.final``); see :mod:`procedures.closedloop`.
    """
    params.validate()
    say = progress or (lambda _m: None)
    end = configure(bench, params.loop)
    bench.fpga.ramp_to_u(0.0)
    wait_still(bench, still_s=0.3)      # lift-off releases the hub's twist: let it ring out
    duration = params.pre_s + params.hold_s * len(params.steps_rad)
    say(f"running {duration:.1f} s on the FPGA")
    log = run_closed(bench, reference(params), duration, end, relative=True)
    bench.check()
    t = np.asarray(log.t_s, float)
    t = t - t[0]
    theta = log.theta_rad - log.theta_rad[0]
    ref = log.ref_rad - log.ref_rad[0]
    u = np.asarray(log.u)
    stream = run.stream("loop_log", {"t": "s", "reference": "rad", "position": "rad", "u": "1",
                                     "freq_hz": "Hz"})
    # the drive frequency at the end of the run (tracked, or the calibration's)
    stream.append_many({"t": t, "reference": ref, "position": theta, "u": u,
                        "freq_hz": np.full(t.size, frequency_now(bench))})
    release(bench)           # the log is on disk: end the hold, then read what lasts
    final = lasting_position(bench)
    metrics, times, errors = [], [], []
    ranges: list[dict[str, tuple[float, float]]] = []
    counts, ref_counts = np.asarray(log.counts), np.asarray(log.ref_counts)
    for i, s in enumerate(params.steps_rad):
        t0 = params.pre_s + i * params.hold_s
        sel = (t >= t0) & (t < t0 + params.hold_s)
        if np.sum(sel) < 3:
            raise InputError("the loop log is too short for the step's hold time",
                             hint="increase --hold or the loop's log rate")
        y0 = float(np.interp(t0, t, theta))
        metrics.append(step_metrics(t[sel] - t0, theta[sel] - y0, s, u=u[sel], cpr=log.cpr))
        ranges.append(metric_ranges(t[sel] - t0, theta[sel] - y0, s,
                                    quantum=2 * math.pi / log.cpr))
        last = int(np.flatnonzero(sel)[-1])
        errors.append(float(ref_counts[last] - counts[last]))
        times.append(t0)
    pre = t < params.pre_s
    swing = float(np.ptp(counts[pre])) if np.any(pre) else 0.0
    return StepResult(t=t, ref=ref, theta=theta, u=u, metrics=metrics, step_times=times,
                      loop_errors_counts=errors, target_counts=int(ref_counts[-1]),
                      final=final, pre_swing_counts=swing, notes=end.notes,
                      metric_ranges=ranges)
