"""The FPGA's position-loop law, tick by tick (docs/protocol.md, 0x20 ``configure_loop``).

One implementation of the published law, shared by the emulator (which runs it as the
device) and by the controller design (which predicts what the device will do), so the two
cannot drift apart. Each tick, with T = 1/rate_hz and e = ref - theta (rad)::

    P = kp e
    I += ki e T                         antiwindup 1: skipped while the output is saturated
                                        and e pushes further into it
    I += kaw (u - u_dz) T               antiwindup 2: back-calculation on the saturation only
    D = a D - (1 - a) kd (theta - theta_prev)/T,   a = exp(-2 pi d_filter_hz T)
    u_raw = P + I + D + kff_v dref/dt + u_bias + extra
    u_dz  = u_raw + deadzone clip(u_raw / dz_band, -1, 1)
    u     = clip(u_dz, u_min, u_max)
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

#: The ``configure_loop`` fields and the device's settings at power-up (docs/protocol.md
#: 0x20), also the defaults of the driver's ``LoopSettings``: an unconfigured loop and one
#: configured with no arguments run the same law. Gains 0, so u = u_bias = 0 until configured.
POWER_UP: Mapping[str, Any] = MappingProxyType(dict(
    rate_hz=1000.0, kp=0.0, ki=0.0, kd=0.0, d_filter_hz=50.0, antiwindup=1, kaw=0.0,
    u_min=-1.0, u_max=1.0, deadzone=0.0, dz_band=0.05, kff_v=0.0, u_bias=0.0))


class LoopLaw:
    """The loop's state and its one-tick update (plain floats: it runs in tight loops)."""

    __slots__ = ("T", "kp", "ki", "kd", "kaw", "aw", "a", "u_lo", "u_hi", "dzd", "dzb", "kff",
                 "bias", "integ", "deriv", "theta_prev", "last_u", "last_udz")

    def __init__(self, cfg: Mapping[str, Any], theta0: float) -> None:
        """``cfg``: the ``configure_loop`` fields; ``theta0``: the angle at the start, rad."""
        self.T = 1.0 / float(cfg["rate_hz"])
        self.kp, self.ki, self.kd = float(cfg["kp"]), float(cfg["ki"]), float(cfg["kd"])
        self.kaw, self.aw = float(cfg["kaw"]), int(cfg["antiwindup"])
        self.a = math.exp(-2.0 * math.pi * float(cfg["d_filter_hz"]) * self.T)
        self.u_lo, self.u_hi = float(cfg["u_min"]), float(cfg["u_max"])
        self.dzd, self.dzb = float(cfg["deadzone"]), float(cfg["dz_band"])
        self.kff, self.bias = float(cfg["kff_v"]), float(cfg["u_bias"])
        self.integ = self.deriv = 0.0
        self.theta_prev = float(theta0)
        self.last_u = self.last_udz = 0.0

    def tick(self, e: float, theta: float, dref: float = 0.0, extra: float = 0.0) -> float:
        """One loop tick: error ``e`` and measured ``theta`` (rad), reference slope ``dref``
        (rad/s), an ``extra`` term added to u_raw (a modulation); returns u."""
        T = self.T
        if self.aw == 1:
            lu, ld = self.last_u, self.last_udz
            if not ((lu >= self.u_hi and ld > self.u_hi and e > 0)
                    or (lu <= self.u_lo and ld < self.u_lo and e < 0)):
                self.integ += self.ki * e * T
        else:
            self.integ += self.ki * e * T
            if self.aw == 2:
                self.integ += self.kaw * (self.last_u - self.last_udz) * T
        a = self.a
        self.deriv = a * self.deriv - (1.0 - a) * self.kd * (theta - self.theta_prev) / T
        self.theta_prev = theta
        u_raw = self.kp * e + self.integ + self.deriv + self.kff * dref + self.bias + extra
        c = u_raw / self.dzb
        u_dz = u_raw + self.dzd * (-1.0 if c < -1.0 else (1.0 if c > 1.0 else c))
        u = self.u_lo if u_dz < self.u_lo else (self.u_hi if u_dz > self.u_hi else u_dz)
        self.last_u, self.last_udz = u, u_dz
        return u
