"""Hold the calibrated path at one u while a laser-vibrometer scan is taken
(``labctl calibrate --hold-at``), recording sensor captures during the hold.

The hold ends on Ctrl-C (the way a lab ends it when the scan is done) or after a stated
bench time: either way the outputs are switched off and the hold is a success; every capture
is in the run file's ``hold`` stream as it arrives (flushed per capture).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from labctl.core.errors import InputError
from procedures import tracking
from procedures.capture import CAPTURE_COLUMNS, MAX_PERIODS, capture_current, capture_row

if TYPE_CHECKING:  # pragma: no cover
    from drivers import Bench
    from labctl.core.sink import RunSink


@dataclass(frozen=True)
class HoldParams:
    """A hold: the u (1), the capture interval and the longest hold (s, bench time; inf:
    until Ctrl-C), the ring's settle time (s) and the working wavenumber."""

    u: float
    interval_s: float = 0.5
    duration_s: float = math.inf
    settle_s: float = 0.05
    k: int = 11
    windows: int = 8
    #: follow the ring's resonance with the FPGA's tracker (``--track``, resolved)
    track: bool = False

    def validate(self) -> None:
        if not (math.isfinite(self.u) and -1.0 <= self.u <= 1.0):
            raise InputError(f"--hold-at {self.u:g}: u must be in [-1, 1]",
                             hint="the vibrometer refinement scans u = +1 and u = -1")
        if not self.duration_s > 0:
            raise InputError(f"--hold-s {self.duration_s:g}: must be > 0 s (omit it to hold "
                             "until Ctrl-C)")
        if not (math.isfinite(self.interval_s) and self.interval_s > 0):
            raise InputError(f"hold interval {self.interval_s!r} s must be > 0")


@dataclass
class HoldResult:
    """What the hold recorded: captures, bench time held (s), how it ended, and the
    sensors' mean waves (m) and TWR over the hold."""

    captures: int
    held_s: float
    ended: str            # "interrupted" (Ctrl-C) or "duration"
    A_f: complex
    A_b: complex
    twr: float
    rms_m: float


def hold_at(bench: Bench, run: RunSink, params: HoldParams,
            say: Callable[[str], None] = lambda _m: None) -> HoldResult:
    """Ramp to ``params.u`` on the loaded control path and capture every ``interval_s``
    until Ctrl-C or ``duration_s`` of bench time; the outputs are off on return.

    The bench must be energised at the calibration's frequency with its control path loaded
    (:func:`procedures.closedloop.energise_calibrated`). With ``params.track`` the FPGA's
    tracker holds the calibrated operating point (``hold.freq_hz``: the drive frequency at
    each capture); a loss of lock ends the hold with a ``HardwareError`` (exit 3).
    """
    params.validate()
    stream = run.stream("hold", {"u": "1", **CAPTURE_COLUMNS, "freq_hz": "Hz"}, signal="twr",
                        axes=["t"], default=True)
    track = tracking.engage(bench, params.track)
    bench.fpga.ramp_to_u(params.u)
    af: list[complex] = []
    ab: list[complex] = []
    t0 = t_last = math.nan
    ended = "duration"
    try:
        settle = params.settle_s
        say(f"holding u = {params.u:+g} on the calibrated path: take the scan now; Ctrl-C "
            "ends the hold" + ("" if math.isinf(params.duration_s)
                               else f" (or after {params.duration_s:g} s)"))
        while True:
            cap = capture_current(bench, params.k, settle_s=settle, n_periods=MAX_PERIODS,
                                  windows=params.windows)
            settle = params.interval_s       # device-timed wait between two captures
            t0 = cap.t_s if math.isnan(t0) else t0
            t_last = cap.t_s
            stream.append(u=params.u, **capture_row(cap),
                          freq_hz=tracking.frequency_now(bench, track))
            af.append(cap.A_f)
            ab.append(cap.A_b)
            if cap.t_s - t0 >= params.duration_s:
                break
    except KeyboardInterrupt:
        ended = "interrupted"
    bench.safe_off()
    mf = complex(np.mean(af)) if af else complex(math.nan)
    mb = complex(np.mean(ab)) if ab else complex(math.nan)
    big = max(abs(mf), abs(mb))
    return HoldResult(len(af), t_last - t0 if af else 0.0, ended, mf, mb,
                      min(abs(mf), abs(mb)) / big if big > 0 else math.nan,
                      math.hypot(abs(mf), abs(mb)))

