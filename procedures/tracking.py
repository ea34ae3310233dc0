"""Frequency tracking: the reference a calibration stores, and switching the FPGA's tracker
on for a run (docs/tracking.md).

The calibration holds at the frequency where it was made; the ring's doublet drifts
(temperature, load). The FPGA's tracker (capability ``track``, docs/protocol.md
``configure_tracking``) moves the drive frequency so that each doublet mode keeps the phase
it had, relative to its drive, at the calibration: that restores the calibrated modal
responses, hence the TWR along the whole path. Its detector is the reference built here
from what the calibration identified (the influence, drive -> waves) and what the resonance
fitted (the modes' frequencies, Q and shapes): per mode the sensor weights that give its
modal coordinate, the drive weights that predict it, its half-bandwidth and its detuning
at the operating frequency. Nothing of the emulator's truth is used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from labctl.core.waves import physical_modal_from_sensors

if TYPE_CHECKING:  # pragma: no cover
    from drivers import Bench, TrackStatus
    from procedures.influence import Influence

#: the tracker's loop (docs/tracking.md): type 2, natural frequency sqrt(ki) = 2 rad/s,
#: damping kp / (2 sqrt(ki)) = 1; lock range and slew; update window
LOOP = {"kp": 4.0, "ki": 4.0, "slew_hz_per_s": 5.0, "n_periods": 1024, "min_ratio": 0.5}
#: the lock range in half-bandwidths of the doublet (2.5 x 20 Hz = 50 Hz on the bench)
RANGE_HBW = 2.5


def reference(infl: Influence, freq_hz: float,
              doublet: tuple[tuple[float, float], tuple[float, float]] | None,
              orientation_rad: tuple[float, float] | None, k: int) -> dict[str, Any] | None:
    """The tracking reference of a calibration (JSON-able), or None without a doublet
    with mode shapes (a resonance measured by an earlier labctl).

    Parameters
    ----------
    infl : Influence
        The calibration's identified influence (m per unit drive).
    freq_hz : float
        The calibration's operating frequency, Hz.
    doublet : ((f1, Q1), (f2, Q2)) or None
        The resonance's modes, Hz and 1.
    orientation_rad : (o1, o2) or None
        The modes' shape directions in the (C, S) plane, rad (``labctl resonance``).
    k : int
        Working wavenumber.
    """
    if doublet is None or orientation_rad is None:
        return None
    (f1, q1), (f2, q2) = doublet
    o1, o2 = orientation_rad
    E = np.array([[math.cos(o1), math.cos(o2)], [math.sin(o1), math.sin(o2)]])
    if abs(np.linalg.det(E)) < 0.2:     # modes not resolved apart: no modal detector
        return None
    Einv = np.linalg.inv(E)
    cs = physical_modal_from_sensors(np.eye(3), k)[:, :2].T       # (C, S) = cs @ X
    w = Einv @ cs
    bf, bb = np.asarray(infl.bf, complex), np.asarray(infl.bb, complex)
    b = Einv @ np.vstack([bf + bb, -1j * (bf - bb)])
    hbw = (f1 / (2 * q1), f2 / (2 * q2))
    detune = ((freq_hz - f1) / hbw[0], (freq_hz - f2) / hbw[1])
    return {"ref_hz": float(freq_hz), "w_re": w.real.tolist(), "w_im": w.imag.tolist(),
            "b_re": b.real.tolist(), "b_im": b.imag.tolist(), "hbw_hz": list(hbw),
            "detune": list(detune), "range_hz": RANGE_HBW * min(hbw)}


def detuning_hz(ref: dict[str, Any], x: np.ndarray, amplitudes: np.ndarray,
                phases: np.ndarray) -> tuple[float, float]:
    """The tracker's detector on the host, for a settled capture: the drive frequency's
    error relative to the (drifted) modes, Hz (positive: above the reference operating
    point), and the response ratio (1), from the sensor phasors ``x`` (m) at the drive
    (``amplitudes``, ``phases`` rad). The same arithmetic as the FPGA's (docs/protocol.md,
    ``configure_tracking``), without its envelope lag; at the reference frequency the error
    is minus the drift of the ring since the calibration."""
    w = np.asarray(ref["w_re"], float) + 1j * np.asarray(ref["w_im"], float)
    b = np.asarray(ref["b_re"], float) + 1j * np.asarray(ref["b_im"], float)
    m = w @ np.asarray(x, complex)
    p = b @ (np.asarray(amplitudes, float) * np.exp(-1j * np.asarray(phases, float)))
    mag = np.abs(p)
    num = den = 0.0
    for j in range(2):
        if mag[j] < 0.05 * mag.max():
            continue
        a = math.atan(ref["detune"][j]) - float(np.angle(m[j] / p[j]))
        a = max(-1.4, min(1.4, a))
        num += mag[j] ** 2 * ref["hbw_hz"][j] * (math.tan(a) - ref["detune"][j])
        den += mag[j] ** 2
    ratio = math.sqrt(float(np.sum(np.abs(m) ** 2) / np.sum(mag ** 2)))
    return num / den, ratio


@dataclass(frozen=True)
class Tracking:
    """Whether a run tracks, and why not (``note``)."""

    on: bool
    note: str = ""
    ref_hz: float = math.nan


def track_choice(requested: bool | None, cal: dict[str, Any] | None, bench: Bench) -> Tracking:
    """Resolve ``--track/--no-track``: default on when the calibration has a tracking
    reference and the FPGA a tracker; off, with the reason, otherwise. Asking for it
    (``True``) where it cannot be is the same note (the run goes on untracked)."""
    if requested is False:
        return Tracking(False)
    ref = (cal or {}).get("tracking")
    if not cal:
        return Tracking(False, "no calibration: the frequency is not tracked"
                        if requested else "")
    if ref is None:
        return Tracking(False, "the calibration was stored without a tracking reference "
                        "(made by an earlier labctl, or without a resonance): the frequency "
                        "is not tracked; re-run `labctl resonance` and `labctl calibrate`")
    if not bench.fpga.has_tracking:
        return Tracking(False, "the FPGA firmware has no frequency tracker: the frequency "
                        "is not tracked")
    return Tracking(True, ref_hz=float(ref["ref_hz"]))


def engage(bench: Bench, track: bool, cal: dict[str, Any] | None = None) -> Tracking:
    """Switch the tracker on from ``cal`` (default the bench's loaded calibration) when
    ``track`` (a choice the command resolved with :func:`track_choice`) and ``cal`` has a
    reference; after the drive frequency is set."""
    cal = bench.calibration if cal is None else cal
    choice = Tracking(bool(track) and bool((cal or {}).get("tracking")))
    if choice.on:
        start(bench, cal or {}, choice)
    return choice


def start(bench: Bench, cal: dict[str, Any], choice: Tracking) -> None:
    """Switch the FPGA's tracker on from the calibration's reference (after the drive
    frequency is set; no-op when ``choice`` is off)."""
    if not choice.on:
        return
    from drivers import TrackingSettings

    ref = cal["tracking"]
    bench.fpga.configure_tracking(TrackingSettings.from_reference(
        ref, range_hz=float(ref.get("range_hz", 50.0)), **LOOP))


def stop(bench: Bench, choice: Tracking) -> None:
    """Switch the tracker off again (no-op when it was not on)."""
    if choice.on:
        bench.fpga.configure_tracking(None)


def frequency_now(bench: Bench, choice: Tracking | None = None) -> float:
    """The drive frequency now (the tracked one, when the tracker runs), Hz; raises the
    loss of lock (``HardwareError``, exit 3) if the tracker lost it. ``choice`` off: the
    fixed frequency, without asking the tracker."""
    if choice is not None and not choice.on:
        return float(bench.fpga.frequency_hz)
    st = bench.fpga.track_status()
    check_lock(st)
    return float(st.freq_hz) if st is not None else float(bench.fpga.frequency_hz)


def check_lock(st: TrackStatus | None) -> None:
    """Raise ``HardwareError`` (exit 3) if the tracker lost lock."""
    from labctl.core.errors import HardwareError

    if st is not None and st.lost:
        why = {"range": "the frequency would leave the lock range",
               "amplitude": "the ring's response fell below half its predicted amplitude"
               }.get(st.reason, st.reason)
        raise HardwareError(f"the frequency tracker lost lock ({why}); the FPGA switched the "
                            "outputs off",
                            hint="`labctl calibrate --check` reports the drift since the "
                            "calibration; recalibrate (`labctl resonance`, `labctl "
                            "calibrate`)")
