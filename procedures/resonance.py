"""Find the ring's working doublet and the operating frequency (``labctl resonance``).

The drive frequency is stepped across a band around the nominal frequency, coarse then fine.
At each frequency two drive patterns (actuator 1 alone, actuator 2 alone) are captured, which
excite both modes of the doublet whatever its orientation; their physical modal responses
(C, S) per unit drive are fitted by :func:`procedures.doublet.fit_doublet`. The recommended
operating frequency is midway between the two modes (equal response of both), and every
later capture settles for 5 modal time constants of the slower mode.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from labctl.core.errors import InputError
from procedures.capture import MAX_PERIODS, capture_row, capture_waves, energise
from procedures.doublet import DoubletFit, fit_doublet

if TYPE_CHECKING:  # pragma: no cover
    from drivers import Bench
    from labctl.core.sink import RunSink, RunStream

PATTERNS = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0))

#: settle of the fine sweep, time constants of the slower mode (from the coarse fit)
FINE_SETTLE_TC = 7.0


@dataclass(frozen=True)
class ResonanceParams:
    """Band, steps and drive of a resonance search (Hz, s, fraction of full scale)."""

    k: int = 11
    centre_hz: float = 28000.0
    span_hz: float = 1000.0
    coarse_points: int = 26
    fine_points: int = 31
    drive: float = 0.3
    settle_s: float = 0.1  # before the doublet is known: 2.2 time constants of a Q ~ 4000 ring
    n_periods: int = MAX_PERIODS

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
    responses: np.ndarray  # (N, 4): C, S per unit drive for the two patterns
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
                     progress: Callable[[str], None]) -> np.ndarray:
    """Modal responses (C, S) per unit drive of both patterns at each frequency.

    Patterns are the outer loop: stepping the frequency needs no amplitude ramp (the drive is
    phase-continuous), so the slew limit costs two ramps per sweep, not two per frequency.
    """
    out = np.zeros((freqs.size, 2 * len(PATTERNS)), complex)
    for j, pat in enumerate(PATTERNS):
        amps = np.asarray(pat) * params.drive
        for i, f in enumerate(freqs):
            bench.fpga.frequency_hz = float(f)
            cap = capture_waves(bench, params.k, amps, np.zeros(3), settle_s=settle_s,
                                n_periods=params.n_periods)
            run_stream.append(freq=float(f), pattern=j, **capture_row(cap))
            out[i, 2 * j:2 * j + 2] = (cap.C / params.drive, cap.S / params.drive)
            progress(f"pattern {j + 1}, {f:.1f} Hz")
    return out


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
    y_coarse = measure_response(bench, stream, params, coarse, params.settle_s, say)
    first = fit_doublet(coarse, y_coarse)
    # fine band: the doublet and a few linewidths either side
    width = max(first.freqs_hz[1] - first.freqs_hz[0], 0.0) + \
        6 * max(first.freqs_hz[1] * first.zetas[1], first.freqs_hz[0] * first.zetas[0])
    width = min(max(width, 4 * (coarse[1] - coarse[0])), params.span_hz)
    fine = np.linspace(first.operating_hz - width / 2, first.operating_hz + width / 2,
                       params.fine_points)
    # 7 time constants (e^-7 = 0.1 % of a step's transient left): with 5, a seeded hard ring
    # fitted 14 + 14 points 0.15 Hz (4 sigma) off, once idle time no longer added settling
    settle = max(FINE_SETTLE_TC * first.time_constant_s, 1e-3)
    y_fine = measure_response(bench, stream, params, fine, settle, say)
    freqs = np.concatenate([coarse, fine])
    y = np.vstack([y_coarse, y_fine])
    fit = fit_doublet(freqs, y)
    bench.fpga.frequency_hz = fit.operating_hz
    order = np.argsort(freqs)
    return ResonanceResult(fit=fit, freqs_hz=freqs[order], responses=y[order],
                           captures=2 * freqs.size)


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
