"""The rotor's magnetic encoder: counts to radians, multi-turn unwrapping, velocity estimates.

The encoder sits on the FPGA board (``identify.encoder_cpr`` counts per revolution, 16384 for
the bench's 14-bit encoder). Angles follow docs/waves.md: theta positive toward +theta
(counter-clockwise seen from the rotor side), ``theta = counts * 2 pi / cpr`` in radians.

The device reports multi-turn signed counts (``i32``). The host still unwraps, for two
reasons: a single-turn reading (a device that reports ``counts mod cpr``) and the ``i32``
wrap after 131072 turns are both handled by :func:`unwrap_counts`, which takes every step as
the shortest one modulo the reading's range; it is valid while the true change between two
samples is below half that range (half a turn for a single-turn reading: 4.9 kHz sampling
covers 30 rad/s with a 2000x margin).

Velocity (:func:`velocity`) is the slope of a local least-squares line over a centred
window: for uniform samples that is the Savitzky-Golay first-derivative filter, whose
response to quantisation noise (step q = 2 pi / cpr, variance q^2/12) has standard deviation
``q / sqrt(12) / sqrt(sum_k (k dt)^2)`` for the window's offsets k dt; near the ends the window
is one-sided (the fit uses the samples there are).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from drivers.descriptors import Device
from drivers.limits import Limits
from labctl.core.errors import HardwareError, InputError

if TYPE_CHECKING:  # pragma: no cover
    from drivers.fpga import Fpga

#: Default velocity window, s (10 ms: ~ 0.01 rad/s quantisation noise at 1 kHz sampling).
DEFAULT_WINDOW_S = 0.01


def counts_to_rad(counts: Any, cpr: int) -> Any:
    """Encoder counts to radians: ``counts * 2 pi / cpr`` (float or array)."""
    if cpr <= 0:
        raise InputError(f"encoder counts per revolution must be > 0, got {cpr}")
    return np.asarray(counts, dtype=float) * (2 * math.pi / cpr) if np.ndim(counts) else \
        float(counts) * (2 * math.pi / cpr)


def rad_to_counts(theta_rad: Any, cpr: int) -> Any:
    """Radians to the nearest encoder count (int or int64 array)."""
    c = np.rint(np.asarray(theta_rad, dtype=float) * cpr / (2 * math.pi))
    return c.astype(np.int64) if np.ndim(theta_rad) else int(c)


def unwrap_counts(raw: Any, modulus: int, start: int | None = None) -> np.ndarray:
    """Continuous (multi-turn) counts from readings taken modulo ``modulus``.

    Parameters
    ----------
    raw : array of int
        Readings; each is known only modulo ``modulus`` (``cpr`` for a single-turn reading,
        ``2**32`` for the protocol's ``i32`` multi-turn count).
    modulus : int
        The range of the reading.
    start : int, optional
        Continuous value the first reading must be congruent to and closest to (e.g. the
        last unwrapped value of a previous block). Default: the first reading itself.

    Returns
    -------
    ndarray of int64
        ``out[0]`` is ``raw[0]`` (or the value nearest ``start``), and every step
        ``out[i] - out[i-1]`` is the one in ``[-modulus/2, modulus/2)`` congruent to
        ``raw[i] - raw[i-1]``.
    """
    r = np.asarray(raw, dtype=np.int64).reshape(-1)
    if r.size == 0:
        return r
    half = modulus // 2
    steps = (np.diff(r) + half) % modulus - half
    first = int(r[0])
    if start is not None:
        first = int(start) + ((first - int(start) + half) % modulus - half)
    return first + np.concatenate(([0], np.cumsum(steps)))


def velocity(t_s: Any, theta_rad: Any, window_s: float = DEFAULT_WINDOW_S) -> np.ndarray:
    """Angular velocity, rad/s: slope of a least-squares line over a centred window.

    Parameters
    ----------
    t_s, theta_rad : array
        Sample times (s, increasing) and unwrapped angles (rad).
    window_s : float
        Full window width, s (at least 3 samples are used whatever the spacing).

    Returns
    -------
    ndarray
        One estimate per sample (one-sided windows near the ends).
    """
    t = np.asarray(t_s, dtype=float).reshape(-1)
    y = np.asarray(theta_rad, dtype=float).reshape(-1)
    if t.shape != y.shape:
        raise InputError(f"velocity: {t.size} times for {y.size} angles")
    n = t.size
    if n < 2:
        return np.zeros(n)
    if np.any(np.diff(t) <= 0):
        raise InputError("velocity: sample times must be strictly increasing")
    dt = (t[-1] - t[0]) / (n - 1)
    m = max(1, int(round(window_s / dt / 2)))
    m = min(m, (n - 1) // 2) if n >= 3 else 1
    out = np.empty(n)
    uniform = np.allclose(np.diff(t), dt, rtol=1e-6, atol=0)
    idx: Any = range(n)
    if uniform and n > 2 * m:
        # Savitzky-Golay first derivative: w_k = k / (dt sum k^2), k = -m..m
        k = np.arange(-m, m + 1, dtype=float)
        w = k / (dt * np.sum(k * k))
        # correlation of y with w on the interior (centred windows)
        out[m:n - m] = np.convolve(y - y[0], w[::-1], mode="valid")
        idx = list(range(m)) + list(range(n - m, n))
    for i in idx:
        a, b = max(0, i - m), min(n, i + m + 1)
        tt = t[a:b] - t[i]
        yy = y[a:b] - y[i]
        tc = tt - tt.mean()
        out[i] = float(np.dot(tc, yy - yy.mean()) / np.dot(tc, tc))
    return out


@dataclass(frozen=True)
class Position:
    """One encoder reading.

    Attributes
    ----------
    counts : int
        Multi-turn count (host-unwrapped).
    theta_rad : float
        Angle, rad (positive toward +theta).
    encoder_ok : bool
        The device sees the encoder signal.
    clock_s : float
        Device clock at the sample, s.
    """

    counts: int
    theta_rad: float
    encoder_ok: bool
    clock_s: float


@dataclass(frozen=True)
class EncoderLog:
    """An encoder capture: device times and multi-turn counts.

    Attributes
    ----------
    t_s : ndarray
        Device clock of each sample, s.
    counts : ndarray of int64
        Multi-turn counts (unwrapped).
    cpr : int
        Counts per revolution.
    status : str
        How the capture ended (``"OK"``, ``"ENCODER_LOST"``, ...).
    """

    t_s: np.ndarray
    counts: np.ndarray
    cpr: int
    status: str = "OK"

    @property
    def theta_rad(self) -> np.ndarray:
        """Angles, rad."""
        return counts_to_rad(self.counts, self.cpr)

    def velocity(self, window_s: float = DEFAULT_WINDOW_S) -> np.ndarray:
        """Angular velocity per sample, rad/s (see :func:`velocity`)."""
        return velocity(self.t_s, self.theta_rad, window_s)

    def mean_speed(self) -> float:
        """Least-squares slope over the whole capture, rad/s."""
        if self.t_s.size < 2:
            return 0.0
        t = self.t_s - self.t_s.mean()
        return float(np.dot(t, self.theta_rad - self.theta_rad.mean()) / np.dot(t, t))


class Encoder(Device):
    """The encoder, read through the FPGA.

    Parameters
    ----------
    fpga : Fpga
        The board the encoder is wired to (its transport, cpr and long operations).
    limits : Limits
        Over-speed limit (``max_speed_rad_s``).
    on_overspeed : callable, optional
        Called with the message before :class:`HardwareError` is raised for an over-speed
        (the Bench switches everything off there).
    """

    def __init__(self, fpga: Fpga, *, limits: Limits | None = None,
                 on_overspeed: Any = None) -> None:
        super().__init__(fpga.transport, limits=limits or fpga.limits, name="encoder")
        self.fpga = fpga
        self.on_overspeed = on_overspeed
        self._lock = threading.Lock()
        self._prev: Position | None = None

    @property
    def cpr(self) -> int:
        return self.fpga.encoder_cpr

    def read(self) -> Position:
        """The encoder now (``get_position``); checks the speed since the previous read."""
        msg = self.fpga.get_position()
        with self._lock:
            prev = self._prev
            start = prev.counts if prev is not None else None
            counts = int(unwrap_counts([msg["counts"]], 1 << 32, start)[0])
            pos = Position(counts, counts_to_rad(counts, self.cpr), bool(msg["encoder_ok"]),
                           msg.clock_s)
            self._prev = pos
        if prev is not None and pos.encoder_ok and prev.encoder_ok:
            dt = pos.clock_s - prev.clock_s
            # below 1 ms the quantisation step alone would look like a speed
            if dt >= 1e-3:
                self._check_speed(abs(pos.theta_rad - prev.theta_rad) / dt, "position reads")
        return pos

    @property
    def theta_rad(self) -> float:
        """Angle now, rad."""
        return self.read().theta_rad

    def capture(self, rate_hz: float, duration_s: float) -> EncoderLog:
        """Log the encoder at ``rate_hz`` for ``duration_s`` (device-timed long operation).

        Raises
        ------
        HardwareError
            The encoder signal was lost (the device turned the outputs off), or the rotor
            exceeded ``limits.max_speed_rad_s``.
        """
        t_ns, counts = self.fpga.capture_encoder(rate_hz, duration_s)
        log = EncoderLog(np.asarray(t_ns, dtype=np.float64) * 1e-9,
                         unwrap_counts(counts, 1 << 32), self.cpr)
        self.check_log(log.t_s, log.theta_rad, "encoder capture")
        return log

    def speed(self, duration_s: float = 0.1, rate_hz: float = 1000.0) -> float:
        """Mean angular velocity over a short capture, rad/s."""
        return self.capture(rate_hz, duration_s).mean_speed()

    def check_log(self, t_s: np.ndarray, theta_rad: np.ndarray, where: str) -> None:
        """Trip on an over-speed anywhere in a logged trajectory."""
        if len(t_s) >= 3:
            span = float(t_s[-1] - t_s[0])
            window = min(max(DEFAULT_WINDOW_S, 5 * span / (len(t_s) - 1)), span)
            v = velocity(t_s, theta_rad, window)
            self._check_speed(float(np.max(np.abs(v))), where)

    def _check_speed(self, speed: float, where: str) -> None:
        lim = self.limits.max_speed_rad_s
        if speed > lim:
            text = (f"rotor over-speed: {speed:.3g} rad/s in {where}, above "
                    f"limits.max_speed_rad_s = {lim:g} rad/s; outputs and amplifiers "
                    "switched off")
            if self.on_overspeed is not None:
                self.on_overspeed(text)
            raise HardwareError(text, hint="check the controller gains and the reference; "
                                "`labctl bench info` shows the state")
