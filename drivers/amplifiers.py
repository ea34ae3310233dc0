"""The high-voltage amplifier rack: enable, disable, status and faults.

The rack is either its own device (``[ports] amplifiers``, ``identify.model`` e.g.
``labctl-amp``) or part of the FPGA board (capability bit ``amplifier``): the same commands
(``amp_enable``, ``amp_status``, ``amp_clear_faults``) in both cases. Channels are numbered
from 1, like the actuators.

A fault (over-current, dead channel, trip) raises :class:`AmplifierFault`, a
:class:`~labctl.core.errors.HardwareError` whose message names every faulty channel and its kind.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import drivers.protocol as P
from drivers.descriptors import Device, action, measurement, record
from drivers.limits import Limits
from labctl.core.errors import HardwareError

#: Reading above the voltage limit by more than this (relative) is a fault.
VOLTAGE_TOLERANCE = 0.05


class AmplifierFault(HardwareError):
    """An amplifier channel reports a fault; ``faults`` lists ``(channel, kind)``."""

    def __init__(self, message: str, faults: list[tuple[int, str]], *, hint: str | None = None
                 ) -> None:
        super().__init__(message, hint=hint)
        self.faults = faults


@dataclass(frozen=True)
class AmpChannel:
    """One channel's record of ``amp_status`` (``channel`` counts from 1)."""

    channel: int
    enabled: bool
    over_current: bool
    dead: bool
    tripped: bool
    voltage_v: float
    current_a: float

    @property
    def faults(self) -> list[str]:
        """Fault kinds latched on this channel: ``over-current``, ``dead``, ``trip``."""
        return [name for name, on in (("over-current", self.over_current), ("dead", self.dead),
                                      ("trip", self.tripped)) if on]


@dataclass(frozen=True)
class AmpStatus:
    """Reply of ``amp_status``: rack state, gain (V at full-scale drive), rating, channels."""

    enabled: bool
    gain_v: float
    v_max: float
    channels: tuple[AmpChannel, ...] = field(default_factory=tuple)
    clock_s: float = 0.0

    @property
    def faults(self) -> list[tuple[int, str]]:
        return [(c.channel, kind) for c in self.channels for kind in c.faults]

    def describe_faults(self) -> str:
        """``"channel 2: over-current; channel 3: dead"`` (empty if none)."""
        return "; ".join(f"channel {ch}: {kind}" for ch, kind in self.faults)

    def as_dict(self) -> dict[str, Any]:
        return {"enabled": self.enabled, "gain_v": self.gain_v, "v_max": self.v_max,
                "channels": [{"channel": c.channel, "enabled": c.enabled, "faults": c.faults,
                              "voltage_v": c.voltage_v, "current_a": c.current_a}
                             for c in self.channels]}


def _status_from(msg: P.Message) -> AmpStatus:
    recs = msg["channels"]
    chans = tuple(AmpChannel(i + 1, bool(r["enabled"]), bool(r["over_current"]), bool(r["dead"]),
                             bool(r["tripped"]), float(r["voltage_v"]), float(r["current_a"]))
                  for i, r in enumerate(recs))
    return record(AmpStatus, msg, channels=chans)


class Amplifiers(Device):
    """The amplifier rack.

    Parameters
    ----------
    transport : drivers.transport.Transport
        Its own link, or the FPGA's when the rack hangs off the board.
    limits : Limits
        The bench's limits (voltage readings are checked against them).
    """

    _status_msg = measurement("amp_status", None, "Rack state and per-channel faults.")
    disable = action("amp_enable", "All channels off at once (always accepted).", enable=False)
    _clear = action("amp_clear_faults", "Clear latched faults whose cause has gone.")

    def __init__(self, transport: Any, *, limits: Limits | None = None) -> None:
        super().__init__(transport, limits=limits, name="amplifier rack")

    def status(self) -> AmpStatus:
        """The rack's state and every channel's faults and readings."""
        return _status_from(self._status_msg())

    @property
    def enabled(self) -> bool:
        """All channels on (from ``amp_status``); setting it calls :meth:`enable` /
        :meth:`disable`."""
        return self.status().enabled

    @enabled.setter
    def enabled(self, on: bool) -> None:
        self.enable() if on else self.disable()

    def check(self, status: AmpStatus | None = None) -> AmpStatus:
        """Raise :class:`AmplifierFault` naming every faulty channel; return the status.

        A channel whose output reads above the bench's voltage limit (plus 5 %) counts as
        a fault too.
        """
        st = status or self.status()
        faults = list(st.faults)
        v_lim = self.limits.max_voltage_V * (1 + VOLTAGE_TOLERANCE)
        for c in st.channels:
            if c.voltage_v > v_lim:
                faults.append((c.channel, f"output {c.voltage_v:.4g} V above the limit "
                                          f"{self.limits.max_voltage_V:.4g} V"))
        if faults:
            text = "; ".join(f"channel {ch}: {kind}" for ch, kind in faults)
            raise AmplifierFault(f"amplifier fault on {self.port}: {text}", faults,
                                 hint="find the cause, then `amp_clear_faults` "
                                      "(Amplifiers.clear_faults); a dead channel stays dead")
        return st

    def enable(self) -> None:
        """All channels on; refused (AmplifierFault naming the channels) while a fault is
        latched."""
        self.check()
        try:
            self._request("amp_enable", enable=True)
        except P.DeviceError as exc:
            if exc.status == P.Status.AMP_FAULT:
                st = self.status()
                faults = st.faults
                raise AmplifierFault(
                    f"amplifier rack on {self.port} refused to enable: "
                    f"{st.describe_faults() or exc.detail}", faults,
                    hint="clear the faults first (Amplifiers.clear_faults)") from None
            raise

    def clear_faults(self) -> bool:
        """Clear latched faults whose cause has gone; True if some remain (channels stay
        disabled)."""
        return bool(self._clear()["faults_left"])

    def describe(self) -> dict[str, Any]:
        """State as a JSON-able dict (for ``labctl bench info``)."""
        return {"port": self.port, **self.status().as_dict()}
