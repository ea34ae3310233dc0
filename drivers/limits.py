"""Safety limits of a bench, checked on the host before a request leaves.

Limits (the ``[limits]`` section of the bench TOML) are enforced here, on the host, before a
request leaves: a request beyond a limit is **refused** with an :class:`InputError` that names
the limit, the value and what to do. Nothing is ever clipped silently.

* ``max_drive`` (fraction of full scale): every drive amplitude a host sends, directly
  (``set_drive``) or through a control path (``load_path``), is at most this.
* ``full_scale_V`` (V): the amplifier output amplitude at full-scale drive the bench was set
  up for. With it the voltage limit is ``V_lim = max_drive * full_scale_V``. Once the
  amplifier rack has reported its real gain ``gain_v`` (V at full scale) and rating ``v_max``,
  an amplitude ``a`` must also satisfy ``a * gain_v <= V_lim`` and ``a * gain_v <= v_max``:
  a rack with a higher gain than the TOML says can never exceed the intended voltage.
* ``max_slew_per_s`` (fraction of full scale per second): host-commanded amplitude changes
  are ramped by the **device** (``set_drive.ramp_s``, linear, all channels together). The
  drivers choose the shortest legal ramp ``max |a_new - a_old| / max_slew_per_s`` and refuse
  an explicit shorter one. A change the device applies at once (``output_enable(1)`` with a
  non-zero drive latched, ``set_u`` to a point of the path with another amplitude) is allowed
  only up to :data:`STEP_WINDOW_S` ``* max_slew_per_s``; larger ones are refused with a hint
  to ramp. ``modulate`` is checked analytically: the path's steepest ``|da/du|`` times the
  modulation's largest ``|du/dt| = 2 pi f U0`` must not exceed the slew limit. The position
  loop (``run_loop``) moves u at the loop rate by its own law; the drivers cannot bound its
  amplitude slew beyond requiring that every point of the path is within ``max_drive``.
* ``max_speed_rad_s`` (rad/s): a reference ramp faster than this is refused; every position
  the host reads (``get_position``, encoder and loop logs, the Bench's keep-alive poll) is
  checked and an over-speed trips the bench (outputs off, amplifiers off, HardwareError).
  Protocol 1.0 has no device-side speed trip, so the host is the only guard.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from labctl.core.errors import InputError

#: A change the device applies in one step is allowed up to max_slew_per_s times this, s.
STEP_WINDOW_S = 0.01
#: Tolerance on the amplitude checks (relative), so a value exactly at the limit passes.
_EPS = 1e-12


@dataclass(frozen=True)
class Limits:
    """The bench's safety limits (``[limits]``), plus what the amplifier rack reported.

    Attributes
    ----------
    max_drive : float
        Largest drive amplitude per channel, fraction of full scale (1).
    full_scale_V : float
        Amplifier output amplitude at full-scale drive the bench is set up for, V.
    max_slew_per_s : float
        Largest change of drive amplitude, fraction of full scale per second (1/s).
    max_speed_rad_s : float
        Rotor over-speed trip, rad/s.
    gain_v, v_max : float or None
        The rack's reported gain (V at full scale) and rated output amplitude (V), once
        known (:meth:`with_amplifier`).
    """

    max_drive: float = 0.8
    full_scale_V: float = 200.0
    max_slew_per_s: float = 5.0
    max_speed_rad_s: float = 30.0
    gain_v: float | None = None
    v_max: float | None = None

    @classmethod
    def from_config(cls, limits: Mapping[str, Any]) -> Limits:
        """Build from a ``BenchConfig.limits`` dict (unknown keys are ignored)."""
        names = {f.name for f in fields(cls)} - {"gain_v", "v_max"}
        return cls(**{k: float(v) for k, v in limits.items() if k in names})

    def with_amplifier(self, gain_v: float, v_max: float) -> Limits:
        """These limits plus the rack's reported gain and rating (non-positive = unknown)."""
        return replace(self, gain_v=gain_v if gain_v > 0 else None,
                       v_max=v_max if v_max > 0 else None)

    @property
    def max_voltage_V(self) -> float:
        """Largest amplifier output amplitude the bench allows, V (``max_drive * full_scale_V``)."""
        return self.max_drive * self.full_scale_V

    @property
    def max_amplitude(self) -> float:
        """Largest drive amplitude actually allowed (fraction of full scale).

        ``max_drive``, lowered if the rack's real gain would exceed the voltage limit or the
        rack's rating.
        """
        m = self.max_drive
        if self.gain_v:
            m = min(m, self.max_voltage_V / self.gain_v)
            if self.v_max:
                m = min(m, self.v_max / self.gain_v)
        return m

    @property
    def max_step(self) -> float:
        """Largest amplitude change the device may apply at once (fraction of full scale)."""
        return self.max_slew_per_s * STEP_WINDOW_S

    def _which(self) -> str:
        m = self.max_amplitude
        if m < self.max_drive - _EPS:
            return (f"{m:.4g} of full scale (limits.max_drive = {self.max_drive:g} with the "
                    f"rack's gain {self.gain_v:g} V/FS: voltage limit {self.max_voltage_V:g} V"
                    + (f", rating {self.v_max:g} V" if self.v_max else "") + ")")
        return f"limits.max_drive = {self.max_drive:g} of full scale"

    def check_amplitudes(self, amplitudes: Any, where: str) -> np.ndarray:
        """Return ``amplitudes`` as an array if every one is within the limit, else refuse.

        Raises
        ------
        InputError
            Naming ``where`` (e.g. ``"set_drive channel 2"``), the value and the limit.
        """
        a = np.asarray(amplitudes, dtype=float)
        if a.size and not np.all(np.isfinite(a)):
            raise InputError(f"{where}: drive amplitudes must be finite numbers")
        if a.size and np.min(a) < 0:
            raise InputError(f"{where}: drive amplitude {np.min(a):g} is negative",
                             hint="amplitudes are fractions of full scale in [0, max_drive]; "
                                  "use the phase for the sign")
        m = self.max_amplitude
        if a.size and np.max(a) > m * (1 + _EPS):
            flat = int(np.argmax(a))
            idx = np.unravel_index(flat, a.shape)
            chan = int(idx[-1]) + 1
            at = f" (point {int(idx[0])})" if a.ndim > 1 else ""
            raise InputError(
                f"{where}: channel {chan}{at} amplitude {a[idx]:g} exceeds the bench's limit "
                f"{self._which()}; refused, nothing sent",
                hint="lower the amplitude, or raise [limits] max_drive in the bench TOML if "
                     "the hardware allows it")
        return a

    def ramp_time(self, a_from: Any, a_to: Any) -> float:
        """Shortest legal ramp from ``a_from`` to ``a_to`` (per-channel amplitudes), s."""
        d = np.max(np.abs(np.asarray(a_to, float) - np.asarray(a_from, float)), initial=0.0)
        return float(d) / self.max_slew_per_s

    def check_ramp(self, a_from: Any, a_to: Any, ramp_s: float, where: str) -> None:
        """Refuse a ramp shorter than the slew limit allows."""
        need = self.ramp_time(a_from, a_to)
        if ramp_s + STEP_WINDOW_S < need * (1 - 1e-9):
            raise InputError(
                f"{where}: ramp_s = {ramp_s:g} s changes the amplitude at "
                f"{(need / max(ramp_s, 1e-300)) * self.max_slew_per_s:.3g}/s, above "
                f"limits.max_slew_per_s = {self.max_slew_per_s:g}/s; refused",
                hint=f"use ramp_s >= {need:.3g} s, or leave ramp_s out to get the shortest "
                     "legal ramp")

    def check_step(self, a_from: Any, a_to: Any, where: str) -> None:
        """Refuse an amplitude change the device would apply at once, if larger than a step."""
        d = float(np.max(np.abs(np.asarray(a_to, float) - np.asarray(a_from, float)),
                         initial=0.0))
        if d > self.max_step * (1 + 1e-9):
            raise InputError(
                f"{where}: would change a drive amplitude by {d:.4g} of full scale at once; "
                f"the slew limit allows {self.max_step:.3g} in one step "
                f"(limits.max_slew_per_s = {self.max_slew_per_s:g}/s x {STEP_WINDOW_S:g} s); "
                "refused",
                hint="ramp with set_drive first (Fpga.ramp_to_u does it for the path)")

    def check_speed(self, speed_rad_s: float, where: str) -> None:
        """Refuse a commanded speed (e.g. a reference ramp) above ``max_speed_rad_s``."""
        if abs(speed_rad_s) > self.max_speed_rad_s:
            raise InputError(
                f"{where}: commands {abs(speed_rad_s):.4g} rad/s, above the over-speed limit "
                f"limits.max_speed_rad_s = {self.max_speed_rad_s:g} rad/s; refused",
                hint="slow the reference down (longer ramp between its points)")
