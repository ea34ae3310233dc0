"""``labctl move``: position the rotor on the FPGA's loop and report where it really stops.

Targets (degrees at the CLI, radians here): ``to`` an angle in [0, 360) reached the shortest
way from where the rotor is (a tie at 180 deg goes +), ``absolute`` a multi-turn angle of
the encoder, ``by`` an offset from where the rotor is. The loop ends once it has rested at
the target (protocol 1.1's settle end) or at the timeout; the rotor's lasting position is
then read with the outputs off (:mod:`procedures.closedloop`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from labctl.core.errors import InputError
from procedures.closedloop import (
    Lasting,
    configure,
    counts_of,
    error_range,
    lasting_position,
    release,
    run_closed,
    wait_still_held,
    worst_error,
)
from procedures.tracking import frequency_now

if TYPE_CHECKING:  # pragma: no cover
    from drivers import Bench
    from labctl.core.sink import RunSink

MODES = ("to", "absolute", "by")
#: a hold runs as consecutive loop operations of this length (the device holds between them)
HOLD_CHUNK_S = 60.0
#: the loop ends after resting this long at the target (protocol 1.1)
SETTLE_S = 0.3
#: before letting go of a held loop: the count still this long (s), waited at most so long
HELD_STILL_S, HELD_TIMEOUT_S = 1.0, 8.0


def plan_target(current_rad: float, value_rad: float, mode: str) -> float:
    """The multi-turn target angle, rad, for a move from ``current_rad``.

    ``"to"``: ``value_rad`` taken modulo 2 pi and reached the shortest way (an angle exactly
    half a turn away is reached in the + direction); ``"absolute"``: ``value_rad`` itself;
    ``"by"``: ``current_rad + value_rad``.
    """
    if mode == "absolute":
        return float(value_rad)
    if mode == "by":
        return float(current_rad + value_rad)
    if mode != "to":
        raise InputError(f"move mode {mode!r}: expected one of {', '.join(MODES)}")
    d = math.remainder(value_rad - current_rad, 2.0 * math.pi)   # in [-pi, pi]
    if d <= -math.pi + 1e-12:
        d = math.pi                                               # the tie goes +
    return float(current_rad + d)


@dataclass(frozen=True)
class MoveParams:
    """A move: its target (rad, in ``mode``), time limit (s), tolerance (rad), hold."""

    value_rad: float
    mode: str = "to"
    timeout_s: float = 30.0
    tolerance_rad: float = math.radians(0.5)
    hold: bool = False

    def validate(self, cpr: int) -> None:
        if self.mode not in MODES:
            raise InputError(f"move mode {self.mode!r}: expected one of {', '.join(MODES)}")
        if not math.isfinite(self.value_rad):
            raise InputError(f"move target {self.value_rad!r} must be finite")
        if not 0 < self.timeout_s <= 3600:
            raise InputError(f"--timeout {self.timeout_s:g} s must be in (0, 3600]")
        count = 2.0 * math.pi / cpr
        if not self.tolerance_rad >= count:
            raise InputError(
                f"--tolerance-deg {math.degrees(self.tolerance_rad):g} is below one encoder "
                f"count ({math.degrees(count):.4f} deg): the encoder cannot tell a smaller "
                "error", hint=f"give at least {math.degrees(count):.4f}")


@dataclass
class MoveResult:
    """What the move did (angles rad, errors counts: target minus position)."""

    start_rad: float
    target_rad: float
    target_counts: int
    loop_final_counts: int
    loop_time_s: float
    final: Lasting
    cpr: int
    notes: tuple[str, ...] = ()

    @property
    def final_error_counts(self) -> float:
        return float(self.target_counts - self.final.counts)

    @property
    def loop_error_counts(self) -> float:
        return float(self.target_counts - self.loop_final_counts)

    @property
    def final_error_range_counts(self) -> tuple[float, float]:
        """The true lasting error lies in ``(lo, hi]`` (counts): the encoder quantises."""
        return error_range(self.final_error_counts)

    def within(self, tolerance_rad: float) -> bool:
        """Every true error the lasting reading allows is within ``tolerance_rad``."""
        return worst_error(self.final_error_counts) * 2.0 * math.pi / self.cpr <= tolerance_rad


def move(bench: Bench, run: RunSink, loop: dict[str, Any], params: MoveParams,
         say: Callable[[str], None] = lambda _m: None) -> MoveResult:
    """Move to the target on the loop ``loop`` (log streamed to ``loop_log``), end the loop
    safely and measure the lasting position. With ``params.hold`` the loop holds the target
    until interrupted (Ctrl-C), in :data:`HOLD_CHUNK_S` operations the device joins."""
    cpr = bench.fpga.encoder_cpr
    params.validate(cpr)
    start = bench.encoder.read().theta_rad
    target = plan_target(start, params.value_rad, params.mode)
    end = configure(bench, loop, settle_s=0.0 if params.hold else SETTLE_S)
    # the default plot: position against time (not time against the sample index)
    stream = run.stream("loop_log", {"t": "s", "reference": "rad", "position": "rad",
                                     "u": "1", "freq_hz": "Hz"}, signal="position",
                        axes=["t"], default=True)
    say(f"moving from {math.degrees(start):.2f} deg to {math.degrees(target):.2f} deg"
        + ("; holding until Ctrl-C" if params.hold else ""))
    t_off, t_first = 0.0, None
    while True:
        log = run_closed(bench, [(0.0, target)], HOLD_CHUNK_S if params.hold
                         else params.timeout_s, end, relative=False)
        bench.check()
        # freq_hz: the drive frequency at the end of each chunk (tracked or fixed)
        # one time axis on the device's clock: a join between operations keeps their gap
        t_first = float(log.t_s[0]) if t_first is None else t_first
        stream.append_many({"t": log.t_s - t_first, "reference": log.ref_rad,
                            "position": log.theta_rad, "u": np.asarray(log.u),
                            "freq_hz": np.full(len(log.t_s), frequency_now(bench))})
        t_off = float(log.t_s[-1] - t_first)
        if not params.hold:
            break
    if end.how == "hold" and not params.hold and t_off < params.timeout_s - 0.05:
        # the loop ended SETTLE_S after the rotor came to rest (not at --timeout, which
        # must stay a limit), and the disk may still ring on its hub (seconds on a lightly
        # damped hub); landing would freeze what is left of that ringing, so the device
        # keeps the loop closed until the count stands still
        wait_still_held(bench, still_s=HELD_STILL_S, timeout_s=HELD_TIMEOUT_S)
    release(bench)
    final = lasting_position(bench)
    return MoveResult(start, target, counts_of(target, cpr), int(log.counts[-1]), t_off,
                      final, cpr, end.notes)
