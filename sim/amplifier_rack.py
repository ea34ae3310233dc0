"""The emulated amplifier rack: one power amplifier per drive channel, and its faults.

The FPGA (:mod:`sim.fpga_device`) sends each channel a drive amplitude (fraction of full
scale); the rack turns it into an output voltage (``gain_V`` per full scale) and a load
current (``current_A_per_V``), trips a channel whose current exceeds ``overcurrent_A``, and
latches over-current and trip faults until ``amp_clear_faults``. A dead channel puts out its
voltage but drives no current (a broken cable or actuator), and no clear mends it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sim.plant import PlantParams

#: fault kinds :meth:`AmplifierRack.inject` takes
FAULT_KINDS = ("overcurrent", "dead", "trip")


@dataclass
class AmplifierRack:
    """The rack's enable, its per-channel fault latches and its electrical model.

    Attributes
    ----------
    n : int
        Number of channels.
    gain_v : float
        Output amplitude at full-scale drive, V.
    v_max : float
        Rated output amplitude, V (reported by ``amp_status``).
    a_per_v : float
        Load current amplitude per output volt, A/V.
    overcurrent_a : float
        Over-current trip threshold per channel, A.
    enabled : bool
        The rack's enable (``amp_enable``).
    over_current, dead, tripped : list of bool
        Fault flags per channel (index 0 is channel 1).
    """

    n: int
    gain_v: float
    v_max: float
    a_per_v: float
    overcurrent_a: float
    enabled: bool = False
    over_current: list[bool] = field(init=False)
    dead: list[bool] = field(init=False)
    tripped: list[bool] = field(init=False)

    def __post_init__(self) -> None:
        self.over_current = [False] * self.n
        self.dead = [False] * self.n
        self.tripped = [False] * self.n

    @classmethod
    def from_params(cls, prm: PlantParams, faults: dict[str, Any]) -> AmplifierRack:
        """The rack of the planted parameters; ``faults`` is ``[emulator.faults]``
        (``dead_channel`` = 1..n kills that channel from power-up)."""
        rack = cls(prm.n, prm.amp_gain_v, prm.amp_v_max, prm.amp_a_per_v, prm.overcurrent_a)
        dead = int(faults.get("dead_channel", 0))
        if 1 <= dead <= rack.n:
            rack.dead[dead - 1] = True
        return rack

    def _latched(self, r: int) -> bool:
        return self.over_current[r] or self.tripped[r]

    def latched_channels(self) -> list[int]:
        """Channels (1..n) with a latched over-current or trip."""
        return [r + 1 for r in range(self.n) if self._latched(r)]

    def mask(self, outputs: bool) -> np.ndarray:
        """1 for channels whose force reaches the ring (outputs on, rack on, no fault)."""
        on = outputs and self.enabled
        return np.array([1.0 if on and not (self._latched(r) or self.dead[r]) else 0.0
                         for r in range(self.n)])

    def voltages(self, amp: np.ndarray, outputs: bool) -> np.ndarray:
        """Output amplitudes, V, for drive amplitudes ``amp`` (fractions of full scale)."""
        on = outputs and self.enabled
        return np.array([amp[r] * self.gain_v if on and not self._latched(r) else 0.0
                         for r in range(self.n)])

    def currents(self, volts: np.ndarray) -> np.ndarray:
        """Load current amplitudes, A, for output amplitudes ``volts``."""
        return np.array([0.0 if self.dead[r] else volts[r] * self.a_per_v
                         for r in range(self.n)])

    def over_limit(self, amp: np.ndarray, outputs: bool) -> list[int]:
        """Channel indices (0-based) whose current at ``amp`` exceeds the trip threshold."""
        cur = self.currents(self.voltages(amp, outputs))
        return [r for r in range(self.n) if cur[r] > self.overcurrent_a]

    def clear_faults(self) -> None:
        """``amp_clear_faults``: unlatch over-current and trips; the rack comes up disabled."""
        self.over_current = [False] * self.n
        self.tripped = [False] * self.n
        self.enabled = False

    def inject(self, channel: int, kind: str) -> None:
        """Fault injection: ``overcurrent``, ``dead`` or ``trip`` on channel 1..n."""
        if not 1 <= channel <= self.n:
            raise ValueError(f"channel {channel} outside 1..{self.n}")
        if kind not in FAULT_KINDS:
            raise ValueError(f"amplifier fault {kind!r}: overcurrent, dead or trip")
        flags = {"overcurrent": self.over_current, "dead": self.dead, "trip": self.tripped}
        flags[kind][channel - 1] = True

    def status(self, amp: np.ndarray, outputs: bool) -> dict[str, Any]:
        """The ``amp_status`` reply fields at drive amplitudes ``amp``."""
        volts = self.voltages(amp, outputs)
        cur = self.currents(volts)
        chans = [(self.enabled and not self._latched(r), self.over_current[r], self.dead[r],
                  self.tripped[r], float(volts[r]), float(cur[r])) for r in range(self.n)]
        return dict(enabled=self.enabled, gain_v=self.gain_v, v_max=self.v_max,
                    channels=chans)

    def faults_truth(self) -> dict[str, list[bool]]:
        """The fault flags, for the emulator's ground truth."""
        return {"over_current": list(self.over_current), "dead": list(self.dead),
                "tripped": list(self.tripped)}
