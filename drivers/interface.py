"""What procedures see of a bench: :class:`Bench` and the protocols of its devices.

Every member is a protocol or a plain type, so any object with these members is a bench to
the type checker: :class:`drivers.bench.SerialBench` (over pyserial URLs) and an in-process
fake alike. The device protocols hold what procedures use of each device; the drivers'
classes (:class:`~drivers.fpga.Fpga`, :class:`~drivers.amplifiers.Amplifiers`,
:class:`~drivers.encoder.Encoder`) have more.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from drivers.encoder import EncoderLog, Position
from drivers.fpga import (
    ControlPath,
    LoopLog,
    LoopSettings,
    RestSettings,
    SensorCapture,
    TrackingSettings,
    TrackStatus,
)
from drivers.limits import Limits

if TYPE_CHECKING:  # pragma: no cover
    from labctl.core.config import BenchConfig


class BenchFpga(Protocol):
    """What procedures use of the FPGA board (see :class:`drivers.fpga.Fpga`)."""

    #: Drive frequency of all channels, Hz (written with ``set_frequency``).
    frequency_hz: float

    @property
    def n_channels(self) -> int:
        """Drive channels."""

    @property
    def encoder_cpr(self) -> int:
        """Encoder counts per revolution."""

    @property
    def path(self) -> ControlPath | None:
        """The control path this driver loaded, or None."""

    def output_enable(self, on: bool) -> None:
        """Outputs on (refused above one slew step of latched drive) or off."""

    def set_drive(self, amplitudes: Sequence[float] | np.ndarray,
                  phases_rad: Sequence[float] | np.ndarray, *, ramp_s: float | None = None,
                  wait: bool = True) -> float:
        """Every channel's amplitude (fraction of full scale) and phase (rad), device-ramped
        at the slew limit; returns the ramp time, s."""

    def ramp_to_zero(self, wait: bool = True, ramp_s: float | None = None) -> float:
        """Ramp every amplitude to zero, over ``ramp_s`` (s; default the shortest the slew
        limit allows); returns the ramp time, s."""

    def wait_device(self, duration_s: float, rate_hz: float = ...
                    ) -> tuple[np.ndarray, np.ndarray] | None:
        """Let ``duration_s`` of device time pass, timed by the device (an encoder
        capture, returned as ``(t_ns, counts)``); None where it cannot capture."""

    def load_calibration(self, cal: Mapping[str, Any], *, source: str = "") -> ControlPath:
        """Build a calibration's control path and load it."""

    def load_path(self, path: ControlPath) -> int:
        """Load a control path; returns its CRC (checked against the device's)."""

    def set_u(self, u: float) -> None:
        """Drive from the control path at ``u`` (a step above the slew limit is refused)."""

    def ramp_to_u(self, u: float, *, wait: bool = True) -> None:
        """Ramp to the path's drive at ``u``, then drive from the path there (``wait=False``:
        start the ramp only; :meth:`finish_ramp` ends it)."""

    def finish_ramp(self) -> None:
        """Wait for a ramp ``ramp_to_u(wait=False)`` started, then enter the path."""

    def capture_sensors(self, n_periods: int, repeats: int = 1) -> SensorCapture:
        """Complex sensor amplitudes over ``repeats`` x ``n_periods`` drive periods, m."""

    def configure_loop(self, settings: LoopSettings | None = None, **overrides: Any
                       ) -> LoopSettings:
        """Send the position-loop settings; returns those sent."""

    def modulate(self, u0: float, amp_u: float, freq_hz: float, duration_s: float, *,
                 closed_loop: bool = False, log_every: int = 1) -> LoopLog:
        """u(t) = u0 + amp_u sin(2 pi freq_hz t) through the path, device-timed."""

    def run_loop(self, reference: Sequence[tuple[float, float]] | np.ndarray,
                 duration_s: float, *, relative: bool = True, log_every: int = 1,
                 on_done: Callable[[], None] | None = None) -> LoopLog:
        """The position loop on a reference of (t_s, ref_rad) points, device-timed;
        ``on_done`` runs when it ends, before its log is read."""

    @property
    def has_loop_rest(self) -> bool:
        """The firmware has protocol 1.1's rest band and loop end."""

    def configure_rest(self, settings: RestSettings) -> RestSettings:
        """Send the rest band and loop end (protocol 1.1)."""

    @property
    def has_tracking(self) -> bool:
        """The firmware has the frequency tracker (capability ``track``)."""

    def configure_tracking(self, settings: TrackingSettings | None) -> None:
        """Start the frequency tracker (None: stop it)."""

    def track_status(self) -> TrackStatus | None:
        """The tracker now (None without the capability)."""


class BenchAmplifiers(Protocol):
    """What procedures use of the amplifier rack (see :class:`drivers.amplifiers.Amplifiers`)."""

    def enable(self) -> None:
        """All channels on (refused while a fault is latched)."""


class BenchEncoder(Protocol):
    """What procedures use of the encoder (see :class:`drivers.encoder.Encoder`)."""

    def capture(self, rate_hz: float, duration_s: float) -> EncoderLog:
        """Log the encoder at ``rate_hz`` for ``duration_s`` (device-timed), over-speed
        checked."""

    def read(self) -> Position:
        """The encoder now (multi-turn counts, rad)."""


@runtime_checkable
class Bench(Protocol):
    """What procedures see of a bench.

    Attributes
    ----------
    config : BenchConfig
        The bench description (no planted physics).
    bench_id : str
        The run store's bench id: the FPGA's serial number.
    limits : Limits
        Safety limits, with the amplifier rack's reported gain.
    fpga : BenchFpga
        Drive, control path, captures, position loop.
    amplifiers : BenchAmplifiers
        The amplifier rack.
    encoder : BenchEncoder
        Rotor angle captures.
    calibration : dict or None
        The calibration loaded into the FPGA's control path (its ``source`` run file,
        ``line``, ``path_crc``), or None.
    """

    @property
    def config(self) -> BenchConfig: ...

    @property
    def bench_id(self) -> str: ...

    @property
    def limits(self) -> Limits: ...

    @property
    def fpga(self) -> BenchFpga: ...

    @property
    def amplifiers(self) -> BenchAmplifiers: ...

    @property
    def encoder(self) -> BenchEncoder: ...

    @property
    def calibration(self) -> dict[str, Any] | None: ...

    def check(self) -> None:
        """Raise the fault that tripped the bench, if any."""

    def safe_off(self) -> list[str]:
        """Abort, ramp to zero, outputs off, amplifiers off; return what failed."""

    def info(self) -> dict[str, Any]:
        """JSON-able description of every device and the calibration in use."""
