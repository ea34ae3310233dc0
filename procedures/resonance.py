"""Find the ring's working doublet and the operating frequency (``labctl resonance``).

The drive frequency is stepped across a band around the nominal frequency, coarse then fine.
At each frequency two drive patterns (actuator 1 alone, actuator 2 alone) are captured, which
excite both modes of the doublet whatever its orientation; their physical modal responses
(C, S) per unit drive are fitted by :func:`procedures.doublet.fit_doublet`. Each step is
one capture of consecutive windows that starts with the step, and the fit models the step's
transient in them (:class:`procedures.doublet.Windows`): the coarse captures last 10 ms
whatever the ring, the fine ones 2 time constants of the slower mode as the coarse fit
found it, instead of settling 5-12 time constants each (1.2 s of bench time on the built-in
bench, not 9.3 s; docs/calibration.md). The recommended operating frequency is midway
between the two modes (equal response of both), and every later capture (other
procedures) settles for 5 modal time constants of the slower mode.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from labctl.core.errors import InputError
from labctl.core.waves import physical_modal_from_sensors, wave_amplitudes
from procedures.capture import MAX_PERIODS, WaveCapture, capture_row, energise
from procedures.doublet import DoubletFit, Windows, fit_doublet, steady_responses

if TYPE_CHECKING:  # pragma: no cover
    from drivers import Bench
    from labctl.core.sink import RunSink, RunStream

PATTERNS = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0))

#: fewest windows of a capture: two transient terms, the steady response, one to spare
MIN_WINDOWS = 4
#: the fine sweep's settle whatever the coarse fit says (a bad coarse fit must not stall it), s
MAX_FINE_SETTLE_S = 0.1


@dataclass(frozen=True)
class ResonanceParams:
    """Band, steps and drive of a resonance search (Hz, s, fraction of full scale)."""

    k: int = 11
    centre_hz: float = 28000.0
    span_hz: float = 1000.0
    coarse_points: int = 16
    fine_points: int = 15
    drive: float = 0.3
    #: each coarse capture, s: its windows follow the step's transient, which the fit models,
    #: so this need not outlast the ring's time constant (unknown yet: 8 ms at the default
    #: Q 700, 45 ms at Q 4000)
    settle_s: float = 0.01
    #: drive periods per window
    n_periods: int = MAX_PERIODS
    #: each fine capture, in time constants of the slower mode (from the coarse fit): two
    #: leave e^-2 = 14 % of a step's transient in the last window, the rest of it is the
    #: transient's shape, which measures the poles too
    fine_settle_tc: float = 2.0

    def validate(self, max_drive: float) -> None:
        if not 0 < self.drive <= max_drive:
            raise InputError(f"--drive {self.drive:g} must be in (0, {max_drive:g}] (the "
                             "bench's [limits] max_drive)")
        if not 0 < self.span_hz < self.centre_hz:
            raise InputError(f"--span {self.span_hz:g} Hz must be positive and below the "
                             f"centre frequency {self.centre_hz:g} Hz")
        if self.coarse_points < 8 or self.fine_points < 8:
            raise InputError("--coarse-points and --fine-points must be at least 8")


@dataclass
class ResonanceResult:
    fit: DoubletFit
    freqs_hz: np.ndarray
    #: (N, 4): C, S per unit drive for the two patterns, settled (the transient each
    #: capture's windows show projected out at the fitted poles)
    responses: np.ndarray
    captures: int

    def entry(self) -> dict[str, Any]:
        """The bench state's ``resonance`` entry (what ``calibrate`` reads)."""
        f = self.fit
        return {"operating_hz": f.operating_hz, "modal_freqs_hz": list(f.freqs_hz),
                "q_factors": list(f.q_factors), "split_hz": f.split_hz,
                "time_constant_s": f.time_constant_s,
                "orientation_rad": list(f.orientation_rad)}


def measure_response(bench: Bench, run_stream: RunStream, params: ResonanceParams,
                     freqs: np.ndarray, settle_s: float,
                     progress: Callable[[str], None], *,
                     patterns: tuple[int, ...] = (0, 1)) -> tuple[np.ndarray, Windows]:
    """Modal responses (C, S) per unit drive of both patterns at each frequency: each
    capture's last window, and all its windows (for the fit's transient model).

    Patterns are the outer loop: stepping the frequency needs no amplitude ramp (the drive is
    phase-continuous), so the slew limit costs one ramp per pattern, not one per frequency.
    Successive patterns sweep in opposite directions, so each starts where the last ended.
    Each capture is one device operation of consecutive windows that starts with the
    frequency step: ``settle_s`` of them, then one more, at least :data:`MIN_WINDOWS` in all.
    The windows must follow one another without a gap: at most :data:`MAX_FINE_SETTLE_S`
    and a window, a capture stays one operation even where the driver splits longer ones
    (a firmware without the op watchdog, at 1 s).
    """
    n_w = max(MIN_WINDOWS, math.ceil(settle_s * freqs.max() / params.n_periods - 1e-9) + 1)
    values = np.zeros((freqs.size, n_w, 2 * len(PATTERNS)), complex)
    window = np.zeros(freqs.size)
    for n, j in enumerate(patterns):
        order = range(freqs.size) if n % 2 == 0 else range(freqs.size - 1, -1, -1)
        bench.fpga.set_drive(np.asarray(PATTERNS[j]) * params.drive, np.zeros(3))
        for i in order:
            f = float(freqs[i])
            bench.fpga.frequency_hz = f
            cap = bench.fpga.capture_sensors(params.n_periods, n_w)
            bench.check()
            xs = np.asarray(cap.x, complex)
            cs = physical_modal_from_sensors(xs, params.k)[:, :2] / params.drive
            values[i, :, 2 * j:2 * j + 2] = cs
            window[i] = params.n_periods / float(cap.freq_hz or f)
            run_stream.append(freq=f, pattern=j, **capture_row(_wave_capture(xs[-1], params.k,
                                                                             cap.t_end_s)))
            progress(f"pattern {j + 1}, {f:.1f} Hz")
    mask = np.ones(values.shape[:2], bool)
    return values[:, -1, :], Windows(values=values, mask=mask, window_s=window)


def _wave_capture(x: np.ndarray, k: int, t_s: float) -> WaveCapture:
    """The waves of one window's sensor amplitudes ``x`` (m), for the run file's row."""
    C, S, eta0 = physical_modal_from_sensors(x, k)
    A_f, A_b = wave_amplitudes(C, S)
    return WaveCapture(x=x, C=complex(C), S=complex(S), eta0=complex(eta0), A_f=complex(A_f),
                       A_b=complex(A_b), t_s=float(t_s))


def fine_band(first: DoubletFit, coarse: np.ndarray, points: int,
              span_hz: float) -> np.ndarray:
    """The fine frequencies: the doublet (split) and 3 half-power widths either side of it,
    at least 4 coarse steps (a coarse fit that underrates the width still leaves the band
    around both modes), at most the coarse span."""
    lw = max(first.freqs_hz[1] * first.zetas[1], first.freqs_hz[0] * first.zetas[0])
    width = max(first.freqs_hz[1] - first.freqs_hz[0], 0.0) + 6 * lw
    width = min(max(width, 4 * (coarse[1] - coarse[0])), span_hz)
    return np.linspace(first.operating_hz - width / 2, first.operating_hz + width / 2, points)


def find_resonance(bench: Bench, run: RunSink, params: ResonanceParams,
                   progress: Callable[[str], None] | None = None) -> ResonanceResult:
    """Coarse and fine frequency sweeps, then the doublet fit; records every capture."""
    from procedures.capture import CAPTURE_COLUMNS

    params.validate(bench.limits.max_amplitude)
    say = progress or (lambda _m: None)
    stream = run.stream("captures", {"freq": "Hz", "pattern": ("1", "int32"), **CAPTURE_COLUMNS})
    coarse = np.linspace(params.centre_hz - params.span_hz / 2,
                         params.centre_hz + params.span_hz / 2, params.coarse_points)
    bench.fpga.frequency_hz = float(coarse[0])  # outputs need a frequency before they go on
    energise(bench)
    y_coarse, w_coarse = measure_response(bench, stream, params, coarse, params.settle_s, say)
    first = fit_doublet(coarse, y_coarse, w_coarse)
    fine = fine_band(first, coarse, params.fine_points, params.span_hz)
    settle = min(max(params.fine_settle_tc * first.time_constant_s, 1e-3), MAX_FINE_SETTLE_S)
    # pattern 2 is on, at the coarse band's start: sweep it first, upwards
    y_fine, w_fine = measure_response(bench, stream, params, fine, settle, say,
                                      patterns=(1, 0))
    freqs = np.concatenate([coarse, fine])
    y = np.vstack([y_coarse, y_fine])
    windows = _join(w_coarse, w_fine)
    fit = fit_doublet(freqs, y, windows, start=first)
    bench.fpga.frequency_hz = fit.operating_hz
    order = np.argsort(freqs)
    # the settled responses the fit explained, not the last windows (their transient left)
    return ResonanceResult(fit=fit, freqs_hz=freqs[order],
                           responses=steady_responses(fit, freqs, windows)[order],
                           captures=2 * freqs.size)


def _join(a: Windows, b: Windows) -> Windows:
    """Two sweeps' windows as one (the shorter captures padded, masked)."""
    n_w = max(a.values.shape[1], b.values.shape[1])

    def pad(x: np.ndarray) -> np.ndarray:
        return np.concatenate([x, np.zeros((x.shape[0], n_w - x.shape[1]) + x.shape[2:],
                                           x.dtype)], axis=1)

    return Windows(values=np.concatenate([pad(a.values), pad(b.values)]),
                   mask=np.concatenate([pad(a.mask), pad(b.mask)]),
                   window_s=np.concatenate([a.window_s, b.window_s]))


def summary(res: ResonanceResult) -> dict[str, Any]:
    f = res.fit
    return {
        "operating_hz": f.operating_hz,
        "modal_freqs_hz": list(f.freqs_hz),
        "modal_freqs_sigma_hz": list(f.freqs_sigma_hz),
        "operating_sigma_hz": f.operating_sigma_hz,
        "q_factors": list(f.q_factors),
        "q_factors_sigma": list(f.q_factors_sigma),
        "damping_ratios": list(f.zetas),
        "split_hz": f.split_hz,
        "split_sigma_hz": f.split_sigma_hz,
        "orientation_rad": list(f.orientation_rad),
        "time_constant_s": f.time_constant_s,
        "fit_residual_rel": f.residual_rel,
        "captures": res.captures,
        "settle_s_recommended": 5 * f.time_constant_s,
    }


def settle_time(entry: dict[str, Any] | None, default: float = 0.1) -> float:
    """Settle time before a capture: 5 modal time constants from a resonance entry."""
    if entry and math.isfinite(float(entry.get("time_constant_s", math.nan))):
        return 5.0 * float(entry["time_constant_s"])
    return default
