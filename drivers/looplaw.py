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

With a rest band (protocol 1.1, 0x24 ``configure_rest``, ``rest_band`` > 0) the loop runs
the *settling law* (:meth:`LoopLaw._tick_settle`, docs/control.md), two states:

    MOVE (after every new target): the PID above with a Coulomb feed-forward toward the
         target, u_dz = u_raw + deadzone sign(e), and a braking curve: moving toward the
         target at v^2 >= 2 brake_decel |e| (v from the counts), u brakes with at least
         brake_u, and keeps braking down to brake_hyst times that curve. When the count has
         not changed for rest_still ticks: FINE, the integrator cleared.
    FINE: on ec = e - 1/2 count (the count floors the angle, so this centres the band on the
         true target): |ec| <= rest_band: rest, u = u_bias (no torque: the bearing's
         stiction holds the rotor, nothing hunts). Outside it, after rest_still still ticks,
         a nudge: u ramps from the Coulomb u (deadzone) toward the target at nudge_rate
         until the count moves, then drops to u_bias at once; a nudge that came back to its
         start count (the hub's twist, not a breakaway) is continued from the u it reached
         and must move one count more. Beyond rest_exit after a nudge: back to MOVE.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

#: The ``configure_rest`` loop fields at power-up: no rest band (the protocol 1.0 law).
REST_OFF: Mapping[str, Any] = MappingProxyType(dict(
    rest_band=0.0, rest_exit=0.0, rest_still=0, nudge_rate=0.0, brake_decel=0.0, brake_u=0.0,
    brake_hyst=1.0))

#: The ``configure_loop`` fields and the device's settings at power-up (docs/protocol.md
#: 0x20), also the defaults of the driver's ``LoopSettings``: an unconfigured loop and one
#: configured with no arguments run the same law. Gains 0, so u = u_bias = 0 until configured.
POWER_UP: Mapping[str, Any] = MappingProxyType(dict(
    rate_hz=1000.0, kp=0.0, ki=0.0, kd=0.0, d_filter_hz=50.0, antiwindup=1, kaw=0.0,
    u_min=-1.0, u_max=1.0, deadzone=0.0, dz_band=0.05, kff_v=0.0, u_bias=0.0))


class LoopLaw:
    """The loop's state and its one-tick update (plain floats: it runs in tight loops)."""

    __slots__ = ("T", "kp", "ki", "kd", "kaw", "aw", "a", "u_lo", "u_hi", "dzd", "dzb", "kff",
                 "bias", "integ", "deriv", "theta_prev", "last_u", "last_udz", "rest_in",
                 "rest_out", "resting", "still", "still_n", "nrate", "fine", "nudging",
                 "n_theta", "n_dir", "n_u", "n_fail", "n_need", "ref_prev", "acoast", "ubrake",
                 "v", "k", "ka", "th_a", "q", "bhys", "braking")

    def __init__(self, cfg: Mapping[str, Any], theta0: float) -> None:
        """``cfg``: the ``configure_loop`` fields, optionally the ``configure_rest`` loop
        fields (:data:`REST_OFF` if absent) and ``count_rad`` (one encoder count, rad);
        ``theta0``: the angle at the start, rad."""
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
        # the settling law (configure_rest), on when rest_band > 0
        self.rest_in = float(cfg.get("rest_band", 0.0))
        self.rest_out = float(cfg.get("rest_exit", 0.0))
        self.still_n = int(cfg.get("rest_still", 0))
        self.nrate = float(cfg.get("nudge_rate", 0.0)) * self.T     # nudge ramp, u per tick
        self.acoast = 2.0 * float(cfg.get("brake_decel", 0.0))       # 2 a_b, rad/s^2
        self.ubrake = float(cfg.get("brake_u", 0.0))                 # u at/above the curve
        self.bhys = float(cfg.get("brake_hyst", 1.0)) or 1.0         # braking down to this
        self.q = float(cfg.get("count_rad", 2.0 * math.pi / 16384))  # one count, rad
        self.resting = self.braking = self.fine = self.nudging = False
        self.still = 0
        self.n_theta = self.n_dir = self.n_u = self.n_need = 0.0
        self.n_fail = 0                 # nudges from this same count that came back (twist)
        self.ref_prev = math.nan
        self.v = 0.0                    # speed estimate from the counts, rad/s
        self.k = self.ka = 0            # tick number, tick of the speed anchor
        self.th_a = float(theta0)

    def tick(self, e: float, theta: float, dref: float = 0.0, extra: float = 0.0) -> float:
        """One loop tick: error ``e`` and measured ``theta`` (rad), reference slope ``dref``
        (rad/s), an ``extra`` term added to u_raw (a modulation); returns u."""
        if self.rest_in > 0.0:
            return self._tick_settle(e, theta, dref, extra)
        T = self.T
        self._integrate(e)
        a = self.a
        self.deriv = a * self.deriv - (1.0 - a) * self.kd * (theta - self.theta_prev) / T
        self.theta_prev = theta
        u_raw = self.kp * e + self.integ + self.deriv + self.kff * dref + self.bias + extra
        c = u_raw / self.dzb
        u_dz = u_raw + self.dzd * (-1.0 if c < -1.0 else (1.0 if c > 1.0 else c))
        u = self.u_lo if u_dz < self.u_lo else (self.u_hi if u_dz > self.u_hi else u_dz)
        self.last_u, self.last_udz = u, u_dz
        return u

    def _integrate(self, e: float) -> None:
        """The integrator's tick with the anti-windup of ``antiwindup`` (docs/protocol.md
        0x20), shared by the 1.0 law and the settling law's MOVE state."""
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

    def _pid(self, e: float, theta: float, dref: float, extra: float) -> float:
        """PID + Coulomb feed-forward ``deadzone sign(e)`` (the MOVE state), u."""
        self._integrate(e)
        u_raw = self.kp * e + self.integ + self.deriv + self.kff * dref + self.bias + extra
        u_dz = u_raw + (self.dzd if e > 0.0 else (-self.dzd if e < 0.0 else 0.0))
        u = self.u_lo if u_dz < self.u_lo else (self.u_hi if u_dz > self.u_hi else u_dz)
        self.last_u, self.last_udz = u, u_dz
        return u

    def _tick_settle(self, e: float, theta: float, dref: float, extra: float) -> float:
        """The settling law (``rest_band`` > 0): MOVE (PID + Coulomb feed-forward, braking
        curve) until the count has stood still ``rest_still`` ticks, then FINE: rest (u =
        u_bias) inside the band, stiction-aware nudges outside it."""
        T, q = self.T, self.q
        a = self.a
        self.resting = False
        moved = theta != self.theta_prev
        self.deriv = a * self.deriv - (1.0 - a) * self.kd * (theta - self.theta_prev) / T
        self.theta_prev = theta
        self.still = 0 if moved else self.still + 1
        # speed from the counts: over >= 10 ticks, at once on a reversal; bounded by one
        # count over the ticks since the last new count
        self.k += 1
        if moved:
            n = self.k - self.ka
            if n >= 10 or (theta - self.th_a) * self.v <= 0.0:
                self.v = (theta - self.th_a) / (n * T)
                self.ka, self.th_a = self.k, theta
        else:
            lim = q / (self.still * T)
            if self.v > lim:
                self.v = lim
            elif self.v < -lim:
                self.v = -lim
        ref = e + theta
        if (ref != self.ref_prev and abs(ref - self.ref_prev) > 1e-9) or dref != 0.0:
            self.fine = self.nudging = False     # a new target (or a moving one): MOVE
            self.still = 0
        self.ref_prev = ref
        if not self.fine:
            if self.still < self.still_n:
                u = self._pid(e, theta, dref, extra)
                v = self.v
                curve = self.acoast * (e if e > 0.0 else -e) * (
                    self.bhys if self.braking else 1.0)
                self.braking = on = self.acoast > 0.0 and e * v > 0.0 and v * v >= curve
                if on:
                    # at or above the braking curve v^2 = 2 a_b |e|: brake with at least u_b
                    if e > 0.0:
                        if u > self.bias - self.ubrake:
                            u = self.bias - self.ubrake
                    elif u < self.bias + self.ubrake:
                        u = self.bias + self.ubrake
                    self.last_u = self.last_udz = u
                return u
            self.fine = True                     # it stopped: FINE
            self.integ = 0.0
        # the count is floor(angle): e counts is a true error in (e - 1, e] counts, so the
        # band and the nudges work on e - 1/2 count (centred on the true target)
        ec = e - 0.5 * q
        ae = -ec if ec < 0.0 else ec
        if self.nudging:
            if (theta - self.n_theta) * self.n_dir < self.n_need:
                self.n_u += self.nrate           # stuck: ramp the push on
                u = self.n_dir * self.n_u + self.bias
                u = self.u_lo if u < self.u_lo else (self.u_hi if u > self.u_hi else u)
                self.last_u = self.last_udz = u
                return u
            self.nudging = False                 # it moved: drop the push at once
            if ae > self.rest_out:               # still far: the PID carries it on
                self.fine = False
                self.integ = 0.0
                return self._pid(e, theta, dref, extra)
        elif ae > self.rest_in and self.still >= self.still_n:
            d = 1.0 if ec > 0.0 else -1.0
            if theta == self.n_theta and d == self.n_dir:
                # the last nudge from this count came back (the hub's twist, not a
                # breakaway): go on from the push it reached and ask for one count more
                self.n_fail += 1
            else:
                self.n_fail = 0
                self.n_u = self.dzd              # start at the Coulomb u
            self.nudging = True
            self.n_theta = theta
            self.n_dir = d
            self.n_need = (self.n_fail + 0.5) * q
            u = d * self.n_u + self.bias
            self.last_u = self.last_udz = u
            return u
        u = self.bias                            # rest (or still settling before a nudge)
        self.last_u = self.last_udz = u
        self.resting = ae <= self.rest_in
        return u
