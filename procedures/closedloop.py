"""The closed position loop on the FPGA: getting ready, ending safely, and where the rotor
really is afterwards (docs/control.md, "How a loop ends").

A loop run ends in two steps, so that nothing drives the rotor with a stale u:

1. **At the device.** With protocol 1.1 (capability ``loop rest``) the loop is configured to
   *hold* (``EndMode.HOLD``): when ``run_loop`` ends, the FPGA keeps the loop closed on the
   last reference while the host reads the log back, and a following ``run_loop`` continues
   its state (no integrator reset between the chunks of a long hold). A 1.0 firmware keeps
   driving the loop's last u after the end; the host then sets u to 0 the moment the device
   reports the end (``on_done``, before the log is read).
2. **At the host.** :func:`release` ends the hold with u ramped to 0 (the path's point of no
   torque), :func:`lasting_position` switches the outputs off and reads the encoder once the
   rotor has stopped: that is the position the command reports, the one that lasts.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any

import numpy as np

from drivers import REST_OFF, EndMode, LoopLog, LoopSettings, RestSettings
from labctl.core.errors import InputError
from procedures.capture import energise

if TYPE_CHECKING:  # pragma: no cover
    from drivers import Bench
    from labctl.core.benchstate import BenchState

#: the loop settings a controller entry may carry (``configure_loop`` + ``configure_rest``)
LOOP_KEYS = tuple(f.name for f in fields(LoopSettings))
REST_KEYS = tuple(REST_OFF)


def energise_calibrated(bench: Bench, state: BenchState, track: bool = False) -> None:
    """Energise for a closed loop: at the calibration's frequency, on its control path.

    Parameters
    ----------
    bench : Bench
        The open bench; its calibration (control path) must be loaded.
    state : BenchState
        The bench's state: the drive frequency is its calibration's ``freq_hz`` (Hz), else
        the bench file's nominal frequency.
    track : bool
        Switch the FPGA's frequency tracker on from the loaded calibration's reference
        (``--track``, resolved by the command: :func:`procedures.tracking.track_choice`).

    Raises
    ------
    InputError
        If the bench has no calibration loaded (the loop drives u through the calibrated
        control path).
    """
    if bench.fpga.path is None:
        raise InputError("no calibration loaded on this bench: the loop drives u through the "
                         "calibrated control path", hint="run `labctl calibrate` first")
    cal = state.get("calibration") or {}
    bench.fpga.frequency_hz = float(cal.get("freq_hz") or
                                    bench.config.stator["nominal_freq_Hz"])
    energise(bench)
    from procedures.tracking import engage

    engage(bench, track)


@dataclass(frozen=True)
class LoopEnd:
    """How the configured loop ends: ``"hold"`` (the device holds it closed until
    :func:`release`) or ``"host"`` (a 1.0 firmware: the host zeroes u at the end)."""

    how: str
    notes: tuple[str, ...] = ()


def configure(bench: Bench, loop: Mapping[str, Any], *, settle_s: float = 0.0) -> LoopEnd:
    """Send a loop (``LoopSettings`` fields + rest band) to the FPGA, ending in a hold.

    Parameters
    ----------
    loop : mapping
        Loop settings (``configure_loop`` fields, rad/s units of docs/protocol.md 0x20) and
        optionally the rest band ``rest_band``/``rest_exit`` (rad), ``rest_still`` (ticks).
    settle_s : float
        End a ``run_loop`` once it has rested this long at its last reference, s (0: run its
        full duration). Needs protocol 1.1.

    Returns
    -------
    LoopEnd
        On a 1.0 firmware (no ``loop rest`` capability) the rest band cannot be sent: the
        friction feed-forward is then dropped too (the 1.0 dead-zone inversion hunts at
        rest), said in ``notes``.
    """
    base = LoopSettings.from_controller(bench.config.controller).__dict__
    settings = {**base, **{k: loop[k] for k in LOOP_KEYS if k in loop}}
    notes: list[str] = []
    if bench.fpga.has_loop_rest:
        bench.fpga.configure_loop(LoopSettings(**settings))
        bench.fpga.configure_rest(RestSettings.from_loop(loop, end_mode=int(EndMode.HOLD),
                                                         settle_s=float(settle_s)))
        return LoopEnd("hold")
    if float(loop.get("rest_band", 0.0)) > 0 and float(settings.get("deadzone", 0.0)) > 0:
        settings["deadzone"] = 0.0
        notes.append("the FPGA firmware has no loop rest band (protocol 1.0): friction "
                     "compensation off, the final error is friction-limited; update the "
                     "firmware to 1.1")
    bench.fpga.configure_loop(LoopSettings(**settings))
    return LoopEnd("host", tuple(notes))


def run_closed(bench: Bench, reference: Sequence[tuple[float, float]], duration_s: float,
               end: LoopEnd, *, relative: bool) -> LoopLog:
    """``run_loop`` that never leaves a stale u: held by the device (1.1) or zeroed by the
    host as soon as the device reports the end (1.0)."""
    if end.how == "hold":
        return bench.fpga.run_loop(reference, duration_s, relative=relative)
    # the ramp to u = 0 starts before the log is read and is waited for after: waiting
    # is a device operation, which would leave the loop's log unreadable
    log = bench.fpga.run_loop(reference, duration_s, relative=relative,
                              on_done=lambda: bench.fpga.ramp_to_u(0.0, wait=False))
    bench.fpga.finish_ramp()
    return log


def release(bench: Bench) -> None:
    """End a held loop: u ramped to 0 on the control path (no torque)."""
    bench.fpga.ramp_to_u(0.0)


@dataclass(frozen=True)
class Lasting:
    """Where the rotor is after the command's last action (outputs off, rotor stopped).

    Attributes
    ----------
    counts : int
        Encoder, multi-turn counts.
    theta_rad : float
        The same angle, rad.
    settled : bool
        The count did not change for ``still_s`` before the reading.
    waited_s : float
        Host time spent waiting for that, s.
    """

    counts: int
    theta_rad: float
    settled: bool
    waited_s: float


#: How long the drive takes to go off at the end, s. The rotor lands when the film collapses,
#: and the twist its compliant hub has at that moment stays (the disk is grabbed by the
#: contact, the hub by the bearing): a fast ramp leaves a transient travelling wave in the
#: ring's doublet while the amplitudes fall. Measured through the emulator's truth (disk and
#: encoder shift from rest to landed, counts; built-in bench / a bench whose encoder sits near
#: the disk): the slew-limited ramp (~0.1 s) disk +0.47 / +0.49, encoder +0.07 / +0.45;
#: outputs off at once +0.10 / +0.10, +0.015 / +0.09; a 2 s ramp -0.05 / -0.05, -0.007 /
#: -0.044; 3 s -0.03 / -0.03.
LAND_S = 2.0


def lasting_position(bench: Bench, *, still_s: float = 0.5, timeout_s: float = 5.0,
                     poll_s: float = 0.02, land_s: float = LAND_S) -> Lasting:
    """Switch the drive off, ramped over ``land_s`` (s), and read the encoder once the rotor
    has stopped.

    The rotor is still when its count has not changed for ``still_s`` (s); after
    ``timeout_s`` the reading is taken anyway with ``settled`` False.
    """
    bench.fpga.ramp_to_zero(ramp_s=land_s)
    bench.fpga.output_enable(False)
    return wait_still(bench, still_s=still_s, timeout_s=timeout_s, poll_s=poll_s)


def wait_still(bench: Bench, *, still_s: float = 0.5, timeout_s: float = 5.0,
               poll_s: float = 0.02) -> Lasting:
    """Read the encoder until its count has not changed for ``still_s`` (s), at most
    ``timeout_s`` (then ``settled`` is False): a rotor that lifts off or lands releases
    the twist of its compliant hub, which rings for a while.

    Timed by the device: encoder captures of ``still_s`` each, judged on their records
    (5 ms apart), so an emulator runs the wait at its own speed and the time waited is
    device time. A device that cannot capture is polled every ``poll_s`` of wall time.
    A held loop (protocol 1.1) must not be waited on here: a capture ends the hold; use
    :func:`wait_still_held`.
    """
    chunk = max(still_s, 0.05)
    log = bench.fpga.wait_device(min(chunk, timeout_s))
    if log is None:
        return wait_still_held(bench, still_s=still_s, timeout_s=timeout_s, poll_s=poll_s)
    t_ns, counts = log
    step_s = float(t_ns[1] - t_ns[0]) * 1e-9 if t_ns.size > 1 else 0.0
    waited = float(t_ns[-1] - t_ns[0]) * 1e-9 + step_s
    while True:
        # seconds before the capture's end (a record stands for its interval, 5 ms)
        t = (t_ns.astype(np.int64) - int(t_ns[-1])) * 1e-9 - step_s
        changed = np.flatnonzero(counts != counts[-1])
        since = -float(t[changed[-1] + 1]) if changed.size else -float(t[0])
        if since >= still_s - 1e-9:
            break
        if waited >= timeout_s - 1e-9:
            return _lasting(bench, False, waited)
        more = bench.fpga.wait_device(min(chunk, max(timeout_s - waited, 0.01)))
        if more is None:
            return wait_still_held(bench, still_s=still_s, timeout_s=timeout_s - waited,
                                   poll_s=poll_s)
        waited += float(more[0][-1] - t_ns[-1]) * 1e-9
        t_ns, counts = np.concatenate([t_ns, more[0]]), np.concatenate([counts, more[1]])
    return _lasting(bench, True, waited)


def _lasting(bench: Bench, settled: bool, waited_s: float) -> Lasting:
    pos = bench.encoder.read()
    return Lasting(pos.counts, pos.theta_rad, settled, waited_s)


def wait_still_held(bench: Bench, *, still_s: float = 0.5, timeout_s: float = 5.0,
                    poll_s: float = 0.02) -> Lasting:
    """:func:`wait_still` by reading the position every ``poll_s`` of wall time: for a
    loop the device holds (a capture would end the hold) and devices that cannot
    capture."""
    t0 = time.monotonic()
    pos = bench.encoder.read()
    since = t0
    while True:
        time.sleep(poll_s)
        now = time.monotonic()
        new = bench.encoder.read()
        if new.counts != pos.counts:
            pos, since = new, now
        elif now - since >= still_s:
            return Lasting(new.counts, new.theta_rad, True, now - t0)
        if now - t0 >= timeout_s:
            return Lasting(new.counts, new.theta_rad, False, now - t0)


def error_range(error_counts: float) -> tuple[float, float]:
    """Where the true error lies, counts, given the encoder's: the count floors the angle, so
    ``target - count = e`` means a true error in ``(e - 1, e]``."""
    return (error_counts - 1.0, error_counts)


def worst_error(error_counts: float) -> float:
    """The largest true error (counts, magnitude) an encoder error of ``error_counts`` allows:
    what a verdict must judge so that "passed" holds for the true angle."""
    lo, hi = error_range(error_counts)
    return max(abs(lo), abs(hi))


def counts_of(angle_rad: float, cpr: int) -> int:
    """The encoder count the device uses for a reference angle (``run_loop`` rounds)."""
    return int(round(angle_rad * cpr / (2.0 * math.pi)))
