"""The FPGA board: drive, control path, modulation, sensor and encoder captures, position loop.

Every FPGA command of docs/protocol.md has one method or property here. Simple settings are
declared in one line each (:func:`drivers.descriptors.control` / ``measurement`` / ``action``);
the rest are short methods that add what the wire cannot check: the bench's safety limits
(:class:`drivers.limits.Limits`: refused, never clipped), units (radians and seconds on the
host, counts on the wire), chunked reads of bulk data and the control-path CRC check.

Conventions (docs/waves.md): channel r outputs ``amplitude_r cos(w t - phase_r)``, amplitudes are
fractions of full scale, ``phase_1 = 0`` is the reference; a sensor capture returns
``X = (2/N) sum_j x(t_j) e^{-i w t_j}`` in metres, phase referenced to actuator 1's drive;
u in [-1, 1], its sign is the sign of the commanded torque.

Long operations (modulate, run_loop, capture_encoder, capture_sensors) block until the
device's ``op_done`` (the transport reads the port; nothing here sleeps to time anything),
then fetch their data. They end with :class:`~drivers.protocol.DeviceError` (``ABORTED``,
Ctrl-C) or :class:`~labctl.core.errors.HardwareError` (encoder lost, amplifier fault: the message
names the channel).

Slew (see :mod:`drivers.limits`): amplitude changes are ramped by the device with
``set_drive.ramp_s``; the driver picks the shortest legal ramp and, by default, waits until
``status.ramping`` clears (polling ``status``; the device times the ramp).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

import drivers.codec as C
import drivers.protocol as P
from drivers.descriptors import Device, action, as_pairs, control, measurement, record
from drivers.limits import Limits
from drivers.looplaw import POWER_UP, REST_OFF
from drivers.transport import LinkError
from labctl.core.errors import HardwareError, InputError

CAPABILITY_NAMES = {P.CAP_DRIVE: "drive", P.CAP_SENSORS: "sensors", P.CAP_ENCODER: "encoder",
                    P.CAP_LOOP: "position loop", P.CAP_AMPLIFIER: "amplifier",
                    P.CAP_LOOP_REST: "loop rest", P.CAP_OP_WATCHDOG: "op watchdog",
                    P.CAP_TRACK: "track"}
#: Amplitude of the control path when a calibration names none (fraction of full scale;
#: lowered to the bench's limit if that is smaller).
DEFAULT_PATH_AMPLITUDE = 0.5
#: Grid points of a control path built from a calibration line.
DEFAULT_PATH_POINTS = 201
#: Longest capture operation started on a device whose watchdog is held while an operation
#: runs (no capability ``op watchdog``), device s: a longer capture runs as consecutive
#: operations of at most this length, so a host that dies leaves the outputs on for at most
#: this plus the watchdog time.
UNGUARDED_CAPTURE_S = 1.0
#: rate of the encoder log that times a wait on the device (:meth:`FpgaDriver.wait_device`),
#: Hz: 5 ms resolution, and a 2 s wait is 400 records (one read)
WAIT_LOG_HZ = 200.0
#: Smallest chunk of a bulk read, records (a few hundred bytes).
MIN_READ_RECORDS = 16
#: Failed chunk reads in a row (after the transport's own attempts) a bulk read survives.
MAX_READ_FAILURES = 8
#: Clean chunk reads in a row after which the chunk size doubles again.
READ_GROW_AFTER = 4
#: The same bound for a ``run_loop`` on such a device with protocol 1.1's held loop end
#: (capability ``loop rest``): the run goes as consecutive operations the device joins with
#: ``EndMode.HOLD``, device s.
UNGUARDED_LOOP_S = 1.0


@dataclass(frozen=True)
class Identity:
    """Reply of ``identify``: who is on the port."""

    model: str
    serial: str
    firmware: str
    proto_major: int
    proto_minor: int
    capabilities: int
    n_channels: int
    n_sensors: int
    encoder_cpr: int
    clock_s: float = 0.0

    def has(self, cap: int) -> bool:
        return bool(self.capabilities & cap)

    @property
    def capability_names(self) -> list[str]:
        return [name for bit, name in CAPABILITY_NAMES.items() if self.capabilities & bit]

    @property
    def protocol(self) -> str:
        return f"{self.proto_major}.{self.proto_minor}"


@dataclass(frozen=True)
class FpgaStatus:
    """Reply of ``status`` (see docs/protocol.md, 0x02), plus the device clock, s."""

    outputs_enabled: bool
    drive_mode: int
    ramping: bool
    freq_hz: float
    u: float
    path_points: int
    path_crc: int
    encoder_ok: bool
    watchdog_s: float
    watchdog_tripped: bool
    op_state: int
    op_cmd: int
    op_id: int
    op_seq: int
    op_status: int
    op_records: int
    op_t_start_ns: int
    clock_s: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["drive_mode"] = P.DriveMode(self.drive_mode).name.lower()
        d["op_state"] = P.OpState(self.op_state).name.lower() \
            if self.op_state in P.OpState._value2member_map_ else self.op_state
        return d


@dataclass(frozen=True)
class SensorCapture:
    """Result of ``capture_sensors``.

    Attributes
    ----------
    x : ndarray, complex, shape (repeats, n_sensors)
        Complex amplitudes X at the drive frequency, m (x(t) = Re(X e^{iwt}), phase
        referenced to actuator 1's drive).
    freq_hz : float
        Drive frequency, Hz.
    n_periods : int
        Drive periods integrated per capture.
    t_start_s, t_end_s : float
        Device clock at start and end, s.
    """

    x: np.ndarray
    freq_hz: float
    n_periods: int
    t_start_s: float
    t_end_s: float

    @property
    def mean(self) -> np.ndarray:
        """Mean over the repeats, complex per sensor, m."""
        return self.x.mean(axis=0)


@dataclass(frozen=True)
class LoopLog:
    """Log of ``run_loop`` or ``modulate``: device times, reference and position, applied u."""

    t_s: np.ndarray
    ref_counts: np.ndarray
    counts: np.ndarray
    u: np.ndarray
    cpr: int

    @property
    def theta_rad(self) -> np.ndarray:
        return self.counts * (2 * math.pi / self.cpr)

    @property
    def ref_rad(self) -> np.ndarray:
        return self.ref_counts * (2 * math.pi / self.cpr)


@dataclass(frozen=True)
class LoopSettings:
    """Position-loop settings (``configure_loop``; units as in docs/protocol.md 0x20).

    The defaults are the device's power-up settings (:data:`drivers.looplaw.POWER_UP`).
    """

    rate_hz: float = POWER_UP["rate_hz"]
    kp: float = POWER_UP["kp"]
    ki: float = POWER_UP["ki"]
    kd: float = POWER_UP["kd"]
    d_filter_hz: float = POWER_UP["d_filter_hz"]
    antiwindup: int = POWER_UP["antiwindup"]
    kaw: float = POWER_UP["kaw"]
    u_min: float = POWER_UP["u_min"]
    u_max: float = POWER_UP["u_max"]
    deadzone: float = POWER_UP["deadzone"]
    dz_band: float = POWER_UP["dz_band"]
    kff_v: float = POWER_UP["kff_v"]
    u_bias: float = POWER_UP["u_bias"]

    @classmethod
    def from_controller(cls, controller: Mapping[str, Any], **overrides: Any) -> LoopSettings:
        """Defaults from a bench's ``[controller]`` section, then ``overrides``."""
        c = dict(controller)
        lim = float(c.get("u_limit", 1.0))
        base = dict(rate_hz=c.get("loop_rate_Hz", 1000.0), kp=c.get("kp", 0.0),
                    ki=c.get("ki", 0.0), kd=c.get("kd", 0.0),
                    d_filter_hz=c.get("derivative_filter_Hz", 50.0), u_min=-lim, u_max=lim)
        base.update(overrides)
        return cls(**{k: v for k, v in base.items() if k in {f.name for f in fields(cls)}})


@dataclass(frozen=True)
class RestSettings:
    """The loop's rest band and end (``configure_rest``, protocol 1.1; docs/protocol.md 0x24).

    The defaults are the device's power-up settings: the 1.0 law, a run leaves the last u.
    """

    rest_band: float = REST_OFF["rest_band"]    # rad
    rest_exit: float = REST_OFF["rest_exit"]    # rad
    rest_still: int = REST_OFF["rest_still"]    # loop ticks
    nudge_rate: float = REST_OFF["nudge_rate"]  # u/s
    brake_decel: float = REST_OFF["brake_decel"]  # rad/s^2
    brake_u: float = REST_OFF["brake_u"]
    brake_hyst: float = REST_OFF["brake_hyst"]
    end_mode: int = int(P.EndMode.KEEP)
    settle_s: float = 0.0                       # s

    @classmethod
    def from_loop(cls, loop: Mapping[str, Any], **overrides: Any) -> RestSettings:
        """The rest fields of a loop dict (a controller entry), then ``overrides``."""
        base = {k: loop[k] for k in REST_OFF if k in loop}
        return cls(**{**base, **overrides})


@dataclass(frozen=True)
class TrackingSettings:
    """The frequency tracker's configuration (``configure_tracking``, capability ``track``).

    The detector's reference comes from a calibration (``procedures.tracking``): per doublet
    mode j the sensor weights ``w[j]`` (modal coordinate ``m_j = w[j] . X`` of the sensor
    phasors X, 1), the drive weights ``b[j]`` (the response ``b[j] . d`` the calibration
    predicts for drive phasors d, m per unit drive), its half-bandwidth ``hbw_hz[j]`` (Hz)
    and its detuning at the reference ``detune[j] = (ref_hz - f_j)/hbw_j`` (1). Loop: type
    2 with gains ``kp`` (1/s) and ``ki`` (1/s^2), frequency slew ``slew_hz_per_s``, lock range
    ``ref_hz +- range_hz``, lost below ``min_ratio`` of the predicted response amplitude; one
    update per ``n_periods`` drive periods.
    """

    ref_hz: float
    w: np.ndarray                 # (2, n_sensors) complex
    b: np.ndarray                 # (2, n_channels) complex, m
    hbw_hz: tuple[float, float]
    detune: tuple[float, float]
    range_hz: float = 50.0
    slew_hz_per_s: float = 5.0
    kp: float = 4.0
    ki: float = 4.0
    n_periods: int = 128
    min_ratio: float = 0.5

    def request_fields(self, enable: bool = True) -> dict[str, Any]:
        """The ``configure_tracking`` request fields."""
        coefs = np.zeros(int(np.size(self.w)), P.COMMANDS["configure_tracking"].request.dtype)
        w, b = np.asarray(self.w, complex).ravel(), np.asarray(self.b, complex).ravel()
        coefs["w_re"], coefs["w_im"], coefs["b_re"], coefs["b_im"] = w.real, w.imag, b.real, \
            b.imag
        return dict(enable=enable, ref_hz=self.ref_hz, range_hz=self.range_hz,
                    slew_hz_per_s=self.slew_hz_per_s, kp=self.kp, ki=self.ki,
                    n_periods=self.n_periods, min_ratio=self.min_ratio,
                    hbw1_hz=self.hbw_hz[0], hbw2_hz=self.hbw_hz[1], detune1=self.detune[0],
                    detune2=self.detune[1], coefs=coefs)

    @classmethod
    def from_reference(cls, ref: Mapping[str, Any], **overrides: Any) -> TrackingSettings:
        """From a calibration's stored ``tracking`` reference (real/imaginary lists)."""
        w = np.asarray(ref["w_re"], float) + 1j * np.asarray(ref["w_im"], float)
        b = np.asarray(ref["b_re"], float) + 1j * np.asarray(ref["b_im"], float)
        return cls(ref_hz=float(ref["ref_hz"]), w=w, b=b,
                   hbw_hz=(float(ref["hbw_hz"][0]), float(ref["hbw_hz"][1])),
                   detune=(float(ref["detune"][0]), float(ref["detune"][1])), **overrides)


@dataclass(frozen=True)
class TrackStatus:
    """The tracker now (``track_status``): state (``protocol.TrackState`` name, lower
    case), why it lost lock (``TrackLoss`` name), the drive frequency (Hz), the last
    detector error (Hz), the loop's rate integrator (Hz/s), the response ratio (1), the
    updates since it was configured and its reference frequency (Hz)."""

    state: str
    reason: str
    freq_hz: float
    error_hz: float
    rate_hz_per_s: float
    ratio: float
    updates: int
    ref_hz: float

    @property
    def lost(self) -> bool:
        return self.state == "lost"


@dataclass(frozen=True)
class ControlPath:
    """A control path: per-channel amplitude and phase on a uniform grid of u.

    Attributes
    ----------
    u_min, u_max : float
        Grid ends (the FPGA holds the end values outside).
    amplitudes, phases_rad : ndarray, shape (n_points, n_channels)
        Fractions of full scale, and phases (rad, unwrapped along u: the FPGA interpolates
        linearly as given).
    source : str
        Where it came from (a calibration run file), for messages.
    """

    u_min: float
    u_max: float
    amplitudes: np.ndarray
    phases_rad: np.ndarray
    source: str = ""

    @property
    def n_points(self) -> int:
        return int(self.amplitudes.shape[0])

    @property
    def n_channels(self) -> int:
        return int(self.amplitudes.shape[1])

    @property
    def u(self) -> np.ndarray:
        return np.linspace(self.u_min, self.u_max, self.n_points)

    def at(self, u: float) -> tuple[np.ndarray, np.ndarray]:
        """Amplitudes and phases at ``u``, interpolated as the FPGA does (ends held)."""
        grid = self.u
        a = np.array([np.interp(u, grid, self.amplitudes[:, r]) for r in range(self.n_channels)])
        p = np.array([np.interp(u, grid, self.phases_rad[:, r]) for r in range(self.n_channels)])
        return a, p

    def max_slope(self, lo: float = -1.0, hi: float = 1.0) -> float:
        """Steepest |d amplitude / du| on [lo, hi], per unit u (fraction of full scale)."""
        grid = self.u
        slope = np.abs(np.diff(self.amplitudes, axis=0)) / np.diff(grid)[:, None]
        seg_lo, seg_hi = grid[:-1], grid[1:]
        inside = (seg_hi >= lo) & (seg_lo <= hi)
        return float(np.max(slope[inside], initial=0.0))

    def request_fields(self) -> dict[str, Any]:
        """The ``load_path`` request fields (records point-major, channel-minor)."""
        return dict(u_min=self.u_min, u_max=self.u_max, n_points=self.n_points,
                    n_channels=self.n_channels,
                    points={"amplitude": self.amplitudes.reshape(-1),
                            "phase_rad": self.phases_rad.reshape(-1)})

    def compact(self, tol: float = 1e-12) -> ControlPath:
        """The same path on the coarsest uniform subgrid that the device's linear
        interpolation turns back into every point (to ``tol``): a line calibration at
        constant amplitude needs 2 points, not 201. The drive is the same at every u, and
        the ``load_path`` frame, the one long request, is as short as it can be (on a line
        with 1e-3 byte errors a 9.7 kB frame practically never arrives whole)."""
        n = self.n_points
        grid = self.u
        for step in range(n - 1, 1, -1):
            if (n - 1) % step:
                continue
            idx = np.arange(0, n, step)
            sub = ControlPath(self.u_min, self.u_max, self.amplitudes[idx],
                              self.phases_rad[idx], self.source)
            a, p = sub.at_grid(grid)
            if np.allclose(a, self.amplitudes, rtol=0, atol=tol) \
                    and np.allclose(p, self.phases_rad, rtol=0, atol=tol):
                return sub
        return self

    def at_grid(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Amplitudes and phases at every u of ``u`` (points, channels), as :meth:`at`."""
        grid = self.u
        a = np.stack([np.interp(u, grid, self.amplitudes[:, r])
                      for r in range(self.n_channels)], axis=1)
        p = np.stack([np.interp(u, grid, self.phases_rad[:, r])
                      for r in range(self.n_channels)], axis=1)
        return a, p

    def crc(self) -> int:
        """CRC-32 of the ``load_path`` body: what the device reports as ``path_crc``."""
        return C.path_crc(C.encode_request("load_path", 1, **self.request_fields()))

    @classmethod
    def from_calibration(cls, cal: Mapping[str, Any], n_channels: int, *,
                         default_amplitude: float = DEFAULT_PATH_AMPLITUDE,
                         n_points: int | None = None, source: str = ""
                         ) -> ControlPath:
        """The path of a calibration: the line ``phi_2 = (s2 u + c2) pi``,
        ``phi_3 = (-s3 u + c3) pi``, ``phi_1 = 0`` (docs/paper.md: the general form of Eq. 28).

        Parameters
        ----------
        cal : mapping
            ``{"table": {"u_min", "u_max", "amplitudes", "phases_rad"}}`` (the calibrated
            path as the FPGA holds it; takes precedence), or
            ``{"line": {"s2", "c2", "s3", "c3"}, "amplitudes": ...}``. ``amplitudes`` is
            optional: one number (every channel), one per channel, or one row per point of
            a grid ``"u"`` (a list of increasing u; interpolated onto this path's grid).
            Without it every channel runs at ``default_amplitude``.
        n_channels : int
            The FPGA's drive channels; the line is defined for 3.
        n_points : int, optional
            Grid points of a path built from the line. Default: the
            :data:`DEFAULT_PATH_POINTS` grid made :meth:`compact` (a line at constant
            amplitude goes to the device as 2 points).

        Raises
        ------
        InputError
            A calibration without a line, with missing or non-finite coefficients, for
            another number of actuators, or with amplitudes of the wrong shape.
        """
        where = f"calibration{f' from {source}' if source else ''}"
        table = cal.get("table") if isinstance(cal, Mapping) else None
        if table is not None:  # a calibrated path table (remapped u, levelled amplitudes)
            try:
                amps = np.asarray(table["amplitudes"], float)
                phases = np.asarray(table["phases_rad"], float)
                u_lo, u_hi = float(table["u_min"]), float(table["u_max"])
            except (KeyError, TypeError, ValueError) as exc:
                raise InputError(f"{where}: bad control-path table ({exc})") from None
            if amps.ndim != 2 or amps.shape != phases.shape or amps.shape[1] != n_channels \
                    or not (np.all(np.isfinite(amps)) and np.all(np.isfinite(phases))):
                raise InputError(f"{where}: the control-path table must hold finite "
                                 f"(points, {n_channels}) amplitudes and phases")
            return cls(u_lo, u_hi, amps, phases, source)
        line = cal.get("line") if isinstance(cal, Mapping) else None
        if not isinstance(line, Mapping):
            raise InputError(f"{where}: no 'line' entry (s2, c2, s3, c3)",
                             hint="run the calibration procedure again, or pass another "
                                  "calibration run")
        try:
            s2, c2, s3, c3 = (float(line[k]) for k in ("s2", "c2", "s3", "c3"))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{where}: line needs numbers s2, c2, s3, c3 ({exc})") from None
        if not all(math.isfinite(v) for v in (s2, c2, s3, c3)):
            raise InputError(f"{where}: line coefficients must be finite")
        if n_channels != 3:
            raise InputError(f"{where}: the calibration line (phi_2, phi_3) is defined for 3 "
                             f"actuators; this FPGA drives {n_channels}")
        u = np.linspace(-1.0, 1.0, n_points or DEFAULT_PATH_POINTS)
        phases = np.stack([np.zeros_like(u), (s2 * u + c2) * math.pi,
                           (-s3 * u + c3) * math.pi], axis=1)
        if cal.get("u") is not None and cal.get("amplitudes") is not None:
            amps = _grid_amplitudes(cal, u, n_channels, where)
        else:
            amps = _path_amplitudes(cal.get("amplitudes"), u, n_channels, default_amplitude,
                                    where)
        path = cls(-1.0, 1.0, amps, phases, source)
        return path.compact() if n_points is None else path


def _path_amplitudes(spec: Any, u: np.ndarray, n: int, default: float, where: str
                     ) -> np.ndarray:
    if spec is None:
        return np.full((u.size, n), float(default))
    a = np.asarray(spec, dtype=float)
    if a.ndim == 0:
        return np.full((u.size, n), float(a))
    if a.ndim == 1 and a.size == n:
        return np.tile(a, (u.size, 1))
    if a.ndim == 2 and a.shape[1] == n:
        raise InputError(f"{where}: per-point amplitudes need their own grid 'u'")
    raise InputError(f"{where}: 'amplitudes' must be one number, {n} numbers (one per "
                     f"channel) or rows of {n} on a grid 'u'; got shape {a.shape}")


def _grid_amplitudes(cal: Mapping[str, Any], u: np.ndarray, n: int, where: str) -> np.ndarray:
    grid = np.asarray(cal["u"], dtype=float)
    a = np.asarray(cal["amplitudes"], dtype=float)
    if a.shape != (grid.size, n) or np.any(np.diff(grid) <= 0):
        raise InputError(f"{where}: 'amplitudes' on a grid 'u' must be {grid.size} rows of "
                         f"{n} with u increasing")
    return np.stack([np.interp(u, grid, a[:, r]) for r in range(n)], axis=1)


def _reference_value(ref: np.ndarray, t: float) -> float:
    """The value at ``t`` of a ``run_loop`` reference ((t_s, counts) rows, points joined
    linearly, equal times a step (the later value from its time on), the last value held)."""
    times, c = ref[:, 0], ref[:, 1]
    i = int(np.searchsorted(times, t, side="right")) - 1     # the last point at or before t
    if i < 0:
        return float(c[0])
    if i + 1 < len(times):
        return float(c[i] + (c[i + 1] - c[i]) * (t - times[i]) / (times[i + 1] - times[i]))
    return float(c[i])


def _reference_between(ref: np.ndarray, t0: float, t1: float) -> np.ndarray:
    """The part of a ``run_loop`` reference between ``t0`` and ``t1`` (s), times from
    ``t0``; the ends interpolated (whole counts, as the wire carries them)."""
    times = ref[:, 0]
    inside = (times > t0) & (times <= t1)
    rows = [[0.0, np.rint(_reference_value(ref, t0))]]
    rows += [[t - t0, c] for t, c in ref[inside]]
    if np.any(times > t1):
        rows.append([t1 - t0, np.rint(_reference_value(ref, t1))])
    return np.array(rows, float)


class Fpga(Device):
    """The FPGA board (every FPGA command of protocol 1.0).

    Parameters
    ----------
    transport : drivers.transport.Transport
        Its link.
    limits : Limits
        The bench's safety limits.
    identity : Identity, optional
        Its ``identify`` reply, if already known (else asked now).

    Notes
    -----
    The driver tracks what the device outputs (outputs on/off, the drive it ramps towards,
    the loaded path) to apply the slew limit; :meth:`sync` re-reads it from ``status``.
    """

    # ---- one line per command (PyMeasure style) -------------------------------------------
    status_record = measurement("status", FpgaStatus, "Snapshot: outputs, watchdog, last op.")
    frequency_hz = control("set_frequency", "freq_hz", readback="freq_hz",
                           doc="Drive frequency of all channels, Hz (phase-continuous).")
    watchdog_s = control("set_watchdog", "timeout_s", readback="watchdog_s",
                         doc="Watchdog time, s: outputs off after this long without traffic.")
    abort = action("abort", "End the running long operation at once (outputs keep values).")
    get_position = measurement("get_position", None, "The encoder now: the raw reply "
                               "(multi-turn ``counts``, ``encoder_ok``; see drivers.encoder).")

    def __init__(self, transport: Any, *, limits: Limits | None = None,
                 identity: Identity | None = None) -> None:
        super().__init__(transport, limits=limits, name="FPGA")
        self.identity = identity or self.identify()
        self.path: ControlPath | None = None
        self.path_crc = 0
        n = self.identity.n_channels
        self._outputs_on = False
        self._drive = np.zeros(n)        # amplitudes the device outputs (after its ramp)
        self._ramp_from = np.zeros(n)    # where the last ramp started (worst case mid-ramp)
        self._mode = P.DriveMode.DIRECT
        self._u = 0.0
        self._pending_ramp: tuple[float, float] | None = None   # (u, ramp_s), not waited
        #: The rest settings last sent (None: the device's power-up ones).
        self.rest_settings: RestSettings | None = None
        #: The tracker settings last sent (None: off).
        self.tracking: TrackingSettings | None = None
        #: Records per chunk of each bulk read, as the line allowed last (see _read_all).
        self._read_chunk: dict[str, int] = {}
        #: Called with the device's text on an AMP_FAULT; returns the channels' description.
        self.describe_amp_fault: Callable[[], str] | None = None

    # ---- identity and state ----------------------------------------------------------------
    @property
    def n_channels(self) -> int:
        return self.identity.n_channels

    @property
    def n_sensors(self) -> int:
        return self.identity.n_sensors

    @property
    def encoder_cpr(self) -> int:
        return self.identity.encoder_cpr

    @property
    def serial(self) -> str:
        return self.identity.serial

    def identify(self) -> Identity:
        """Who is on the port; refuses a device of another protocol major version."""
        ident = record(Identity, self.transport.request("identify"))
        if ident.proto_major != P.PROTOCOL_MAJOR:
            raise HardwareError(
                f"the device on {self.port} speaks protocol {ident.protocol}; labctl speaks "
                f"{P.PROTOCOL_MAJOR}.{P.PROTOCOL_MINOR}",
                hint="update labctl or the device firmware")
        return ident

    def status(self) -> FpgaStatus:
        """Snapshot of the device (``status``)."""
        return self.status_record()

    def sync(self) -> FpgaStatus:
        """Re-read the outputs state from the device (after an open, a trip, a watchdog)."""
        st = self.status()
        self._outputs_on = bool(st.outputs_enabled)
        self._mode = P.DriveMode(st.drive_mode) if st.drive_mode in (0, 1) else self._mode
        self._u = st.u
        if not st.path_points:
            self.path, self.path_crc = None, 0
        elif st.path_crc != self.path_crc:
            self.path = None      # the device holds a path this driver did not load
            self.path_crc = st.path_crc
        return st

    @property
    def outputs_enabled(self) -> bool:
        """Drive outputs on (from the device's ``status``)."""
        return bool(self.status().outputs_enabled)

    @outputs_enabled.setter
    def outputs_enabled(self, on: bool) -> None:
        self.output_enable(on)

    @property
    def outputs_on(self) -> bool:
        """Drive outputs on, as this driver last set or saw them (no request)."""
        return self._outputs_on

    def note_outputs_off(self) -> None:
        """Record that the outputs are off (switched off by someone else, or a request to
        switch them off that may not have arrived), without a request."""
        self._outputs_on = False

    def assume_drive(self, amplitudes: Sequence[float] | np.ndarray) -> None:
        """Take ``amplitudes`` (per channel) as what the device outputs, e.g. full scale for a
        drive of unknown amplitude left on: the next ramp is timed from there."""
        self._drive = as_pairs(amplitudes, self.n_channels, "assume_drive")
        self._ramp_from = self._drive.copy()

    def outputs_off(self) -> None:
        """Drive outputs off at once (the emergency stop; always accepted)."""
        self._request("output_enable", enable=False)
        self._outputs_on = False

    def output_enable(self, on: bool) -> None:
        """Outputs on or off. On applies the latched drive at once, so it is refused if that
        drive is larger than one slew step: enable at zero, then ramp with :meth:`set_drive`.
        """
        if not on:
            self.outputs_off()
            return
        if not self._outputs_on:
            self.limits.check_step(np.zeros_like(self._drive), self._drive, "output_enable(1)")
        self._request("output_enable", enable=True)
        self._outputs_on = True
        self._ramp_from = self._drive.copy()

    # ---- direct drive ------------------------------------------------------------------------
    def set_drive(self, amplitudes: Sequence[float] | np.ndarray,
                  phases_rad: Sequence[float] | np.ndarray, *,
                  ramp_s: float | None = None, wait: bool = True) -> float:
        """Set every channel's amplitude and phase atomically (device-ramped).

        Parameters
        ----------
        amplitudes : sequence of float
            Per channel, fraction of full scale, each within the bench's limit.
        phases_rad : sequence of float
            Per channel, rad (channel r outputs a_r cos(w t - phi_r)); phase_1 = 0 is the
            reference by convention (not enforced).
        ramp_s : float, optional
            Ramp time, s. Default: the shortest the slew limit allows (0 with outputs off).
            A shorter one is refused.
        wait : bool
            Wait until the device reports the ramp finished.

        Returns
        -------
        float
            The ramp time used, s.

        Raises
        ------
        InputError
            Wrong number of channels, an amplitude above the limit, a ramp too fast.
        """
        n = self.n_channels
        a = as_pairs(amplitudes, n, "set_drive amplitudes")
        ph = as_pairs(phases_rad, n, "set_drive phases_rad")
        self.limits.check_amplitudes(a, "set_drive")
        if self._outputs_on:
            # mid-ramp the device may be anywhere between the last start and target
            worst = np.maximum(np.abs(a - self._drive), np.abs(a - self._ramp_from))
            need = float(np.max(worst, initial=0.0)) / self.limits.max_slew_per_s
            if ramp_s is None:
                ramp_s = need
            else:
                self.limits.check_ramp(np.zeros(n), worst, float(ramp_s), "set_drive")
        ramp_s = float(ramp_s or 0.0)
        if ramp_s > 60.0:
            raise InputError(f"set_drive: a {ramp_s:.3g} s ramp exceeds the protocol's 60 s",
                             hint="change the amplitude in smaller steps")
        self._request("set_drive", ramp_s=ramp_s, channels={"amplitude": a, "phase_rad": ph})
        self._pending_ramp = None       # this drive replaces any ramp not waited for
        self._ramp_from = self._drive.copy() if self._outputs_on else a.copy()
        self._drive = a.copy()
        self._mode = P.DriveMode.DIRECT
        if wait and ramp_s > 0 and self._outputs_on:
            self.wait_ramp(ramp_s)
        return ramp_s

    def wait_ramp(self, ramp_s: float) -> None:
        """Wait until the device's ramp has ended, timed by the device.

        The wait is an encoder capture as long as the ramp (:meth:`wait_device`), so the
        device times it: a bench in real time, an emulator at its own speed. The host then
        polls ``status`` (bounded wall time) for the end; a device that cannot capture
        (no encoder capability, no encoder signal) is only polled.
        """
        self.wait_device(ramp_s)
        t_end = time.monotonic() + 1.25 * ramp_s + 5 * getattr(self.transport, "timeout", 1.0)
        pause = min(0.02, max(ramp_s / 20, 0.001))
        while self.transport.request("status")["ramping"]:
            if time.monotonic() > t_end:
                raise HardwareError(f"the FPGA on {self.port} still ramps after "
                                    f"{1.25 * ramp_s:.3g} s (ramp of {ramp_s:.3g} s)")
            time.sleep(pause)   # a poll interval; the device times the ramp itself
        self._ramp_from = self._drive.copy()

    def wait_device(self, duration_s: float, rate_hz: float = WAIT_LOG_HZ
                    ) -> tuple[np.ndarray, np.ndarray] | None:
        """Let ``duration_s`` (s) of device time pass, timed by the device: an encoder
        capture at ``rate_hz``, whose log is returned as ``(t_ns, counts)``.

        Returns None, having waited for nothing, where the device cannot capture the
        encoder (no ``encoder`` capability, no signal: refused ``NOT_READY``); the caller
        then polls. Other errors propagate.
        """
        if duration_s <= 0 or not self.identity.has(P.CAP_ENCODER):
            return None
        # records are 1/rate apart from the start: one more than the duration holds, so the
        # capture ends at or after duration_s
        n = math.ceil(duration_s * rate_hz - 1e-9) + 1
        try:
            return self.capture_encoder(rate_hz, n / rate_hz)
        except P.DeviceError as exc:
            if exc.status == P.Status.NOT_READY:
                return None
            raise

    def ramp_to_zero(self, wait: bool = True, ramp_s: float | None = None) -> float:
        """Ramp every amplitude to zero (phases kept where known) over ``ramp_s`` (s;
        default and at least: the shortest the slew limit allows)."""
        n = self.n_channels
        phases = self.path.at(self._u)[1] if (self._mode == P.DriveMode.PATH and self.path) \
            else np.zeros(n)
        if ramp_s is not None and self._outputs_on:
            worst = np.maximum(np.abs(self._drive), np.abs(self._ramp_from))
            ramp_s = max(float(ramp_s),
                         float(np.max(worst, initial=0.0)) / self.limits.max_slew_per_s)
        return self.set_drive(np.zeros(n), phases, ramp_s=ramp_s, wait=wait)

    def ramp_down_from_worst(self) -> float:
        """Ramp to zero (waiting for the device) from the largest drive it may output: in
        path mode the position loop may have left any u, so from the path's largest
        amplitudes. The shutdown's ramp."""
        if self.path is not None and self._mode == P.DriveMode.PATH:
            self._drive = np.maximum(self._drive, self.path.amplitudes.max(axis=0))
        return self.ramp_to_zero(wait=True)

    # ---- control path ------------------------------------------------------------------------
    def load_path(self, path: ControlPath) -> int:
        """Load a control path; check the device's CRC of it. Returns the CRC.

        Raises
        ------
        InputError
            An amplitude of the path above the bench's limit, or a channel count other
            than the FPGA's.
        HardwareError
            The device reports another CRC than the one of the path sent.
        """
        if path.n_channels != self.n_channels:
            raise InputError(f"load_path: the path has {path.n_channels} channels, the FPGA "
                             f"on {self.port} drives {self.n_channels}")
        self.limits.check_amplitudes(path.amplitudes, "load_path")
        want = path.crc()
        got = self._request("load_path", **path.request_fields())["path_crc"]
        if got != want:
            raise HardwareError(f"the FPGA on {self.port} reports path CRC {got:08x} for a "
                                f"path with CRC {want:08x}: the path was corrupted on load",
                                hint="load it again; if it persists the firmware is faulty")
        self.path, self.path_crc = path, want
        return want

    def calibration_path(self, cal: Mapping[str, Any], *, source: str = "") -> ControlPath:
        """The control path of a calibration on this FPGA (:meth:`ControlPath.from_calibration`
        with its channels and the bench's amplitude limit); nothing is sent."""
        return ControlPath.from_calibration(
            cal, self.n_channels, source=source,
            default_amplitude=min(DEFAULT_PATH_AMPLITUDE, self.limits.max_amplitude))

    def load_calibration(self, cal: Mapping[str, Any], *, source: str = "") -> ControlPath:
        """Build the control path of a calibration (:meth:`calibration_path`) and load it."""
        path = self.calibration_path(cal, source=source)
        self.load_path(path)
        return path

    def _check_u(self, u: float) -> None:
        if self.path is None:
            raise InputError("set_u: no control path loaded on this FPGA",
                             hint="load a calibration (Fpga.load_calibration) first; the "
                                  "Bench loads the bench's current calibration on opening")
        a, _ = self.path.at(float(u))
        if self._outputs_on:
            self.limits.check_step(self._drive, a, f"set_u({u:g})")

    def set_u(self, u: float) -> None:
        """Drive from the control path at ``u`` (atomic; a step larger than the slew limit
        allows is refused: use :meth:`ramp_to_u`)."""
        self._check_u(u)
        self._request("set_u", u=float(u))
        self._pending_ramp = None
        a, _ = self.path.at(float(u))   # type: ignore[union-attr]
        self._ramp_from = self._drive.copy()
        self._drive, self._mode, self._u = a, P.DriveMode.PATH, float(u)

    def ramp_to_u(self, u: float, *, wait: bool = True) -> None:
        """Ramp (direct drive, at the slew limit) to the path's drive at ``u``, then switch
        to the path there: the slew-safe way to enter path mode with outputs on.

        With ``wait=False`` the ramp is started and not waited for (waiting is a device
        operation, which would make the last operation's log unreadable);
        :meth:`finish_ramp` later waits for it and enters the path.
        """
        if self.path is None:
            self._check_u(u)
        a, p = self.path.at(float(u))   # type: ignore[union-attr]
        ramp_s = self.set_drive(a, p, wait=wait)
        if wait or ramp_s <= 0 or not self._outputs_on:
            self.set_u(u)
        else:
            self._pending_ramp = (float(u), ramp_s)

    def finish_ramp(self) -> None:
        """Wait for a ramp started by ``ramp_to_u(u, wait=False)``, then drive from the
        path at that ``u`` (nothing to do if none is pending)."""
        pending, self._pending_ramp = self._pending_ramp, None
        if pending is not None:
            u, ramp_s = pending
            self.wait_ramp(ramp_s)
            self.set_u(u)

    def _after_loop(self) -> None:
        """Take the drive the device's loop left (its u moved through the path while it
        ran) as the host's idea of the drive: the next ramp's slew bound starts there."""
        if self.path is None or self._mode != P.DriveMode.PATH:
            return
        st = self.status_record()
        if st.drive_mode != P.DriveMode.PATH:
            return
        a, _ = self.path.at(float(np.clip(st.u, -1.0, 1.0)))
        self._drive, self._ramp_from, self._u = a, a.copy(), float(st.u)

    # ---- long operations ---------------------------------------------------------------------
    def _run(self, cmd: str, **fields_: Any) -> tuple[P.Message, P.Message]:
        self._check_guard(cmd, fields_)
        t = self.transport
        ack = t.start(cmd, **fields_)
        done = t.wait_done(ack, check=False)
        st = done.status
        if st != P.Status.OK:
            name = st.name if isinstance(st, P.Status) else f"code {st}"
            if st in (P.Status.ENCODER_LOST, P.Status.AMP_FAULT, P.Status.TRACK_LOST):
                self._outputs_on = False
            if st == P.Status.TRACK_LOST:
                raise HardwareError(f"{cmd} on {self.port}: the frequency tracker lost lock; "
                                    "the device switched the outputs off",
                                    hint="`labctl calibrate --check` tells whether the ring "
                                    "drifted out of the tracker's range; recalibrate")
            if st == P.Status.AMP_FAULT:
                which = self.describe_amp_fault() if self.describe_amp_fault else ""
                raise HardwareError(f"{cmd} on {self.port} ended by an amplifier fault"
                                    + (f": {which}" if which else ""),
                                    hint="`labctl bench info` shows the amplifier status")
            if st == P.Status.ENCODER_LOST:
                raise HardwareError(f"{cmd} on {self.port}: the encoder signal was lost; the "
                                    "device switched the outputs off",
                                    hint="check the encoder magnet and cable")
            raise P.DeviceError(cmd, st, f"op {ack['op_id']} ended {name} after "
                                f"{done['records']} records", port=self.port)
        return ack, done

    def _read_all(self, read_cmd: str, op_id: int, total: int, block: str) -> list[Any]:
        """Every record of operation ``op_id``, in chunks whose size follows the line.

        A chunk is one frame, CRC-checked; a lost or corrupted one is asked again (the
        reads are idempotent). On a clean line every chunk is the largest a message holds;
        a read that needed another attempt, or failed, shrinks the chunks (a long frame is
        the likeliest to be hit: at 1e-3 per byte a 64 kB frame never arrives whole), and
        :data:`READ_GROW_AFTER` clean reads in a row double them again. The size is kept
        between operations: a noisy line stays noisy.
        """
        full = P.max_records(read_cmd)
        chunk = min(full, self._read_chunk.get(read_cmd, full))
        stats = getattr(self.transport, "stats", None)
        parts: list[Any] = []
        got = clean = failures = 0
        first: P.Message | None = None
        while got < total:
            before = stats["failed_exchanges"] if stats is not None else 0
            try:
                # a long chunk hit twice: ask for a shorter one rather than again
                r = self.transport.request(read_cmd, op_id=op_id, offset=got,
                                           count=min(chunk, total - got),
                                           noisy_retries=1 if chunk > MIN_READ_RECORDS
                                           else None)
            except LinkError:
                failures += 1
                if chunk <= MIN_READ_RECORDS or failures > MAX_READ_FAILURES:
                    raise
                chunk, clean = max(MIN_READ_RECORDS, chunk // 8), 0
                continue
            failures = 0
            if stats is not None and stats["failed_exchanges"] > before:
                chunk, clean = max(MIN_READ_RECORDS, chunk // 2), 0
            else:
                clean += 1
                if clean >= READ_GROW_AFTER and chunk < full:
                    chunk, clean = min(full, chunk * 2), 0
            first = first or r
            n = len(r[block])
            if n == 0:
                raise HardwareError(f"{read_cmd} on {self.port}: no records at offset {got} "
                                    f"of {total}")
            parts.append(r[block])
            got += n
        self._last_read = first
        self._read_chunk[read_cmd] = chunk
        return parts

    def capture_sensors(self, n_periods: int, repeats: int = 1) -> SensorCapture:
        """Capture ``repeats`` x ``n_periods`` drive periods of every vibration sensor.

        Returns
        -------
        SensorCapture
            ``x[repeat, sensor]`` complex amplitudes, m, phase referenced to actuator 1.
        """
        n_periods, repeats = int(n_periods), int(repeats)
        step = repeats
        if not self.has_op_watchdog:
            freq = self.status().freq_hz
            if freq > 0 and n_periods / freq > UNGUARDED_CAPTURE_S:
                return self._capture_in_pieces(n_periods, repeats, freq)
            if freq > 0:     # else the device refuses the capture (NOT_READY) and says so
                step = max(1, int(UNGUARDED_CAPTURE_S * freq / n_periods))
        parts: list[Any] = []
        t_start: float | None = None
        head: P.Message | None = None
        done_at = 0.0
        for first in range(0, repeats, step):
            ack, done = self._run("capture_sensors", n_periods=n_periods,
                                  repeats=min(step, repeats - first))
            parts += self._read_all("read_sensors", ack["op_id"], done["records"], "x")
            head = head or self._last_read
            t_start = done["t_start_ns"] * 1e-9 if t_start is None else t_start
            done_at = done.clock_s
        x = np.concatenate(parts) if parts else np.zeros(0, complex)
        ns = int(head["n_sensors"]) if head is not None else self.n_sensors
        return SensorCapture(x.reshape(-1, ns), float(head["freq_hz"]) if head else 0.0,
                             n_periods, t_start or 0.0, done_at)

    def _capture_in_pieces(self, n_periods: int, repeats: int, freq_hz: float
                           ) -> SensorCapture:
        """Captures longer than :data:`UNGUARDED_CAPTURE_S`, each as consecutive captures of
        whole periods. X over N periods is the period-weighted mean of the X of its pieces
        (the sum over every sample, referenced to the same drive phase clock), so the result
        is the one capture's, but for the drive's drift between pieces."""
        pieces = math.ceil(n_periods / freq_hz / UNGUARDED_CAPTURE_S)
        sizes = [n_periods // pieces + (k < n_periods % pieces) for k in range(pieces)]
        rows: list[np.ndarray] = []
        t_start: float | None = None
        freq, done_at = freq_hz, 0.0
        for _ in range(repeats):
            x = np.zeros(self.n_sensors, complex)
            for m in sizes:
                ack, done = self._run("capture_sensors", n_periods=m, repeats=1)
                part = np.concatenate(self._read_all("read_sensors", ack["op_id"],
                                                     done["records"], "x"))
                x = x + part.reshape(-1)[: x.size] * (m / n_periods)
                if self._last_read is not None:
                    freq = float(self._last_read["freq_hz"])
                t_start = done["t_start_ns"] * 1e-9 if t_start is None else t_start
                done_at = done.clock_s
            rows.append(x)
        return SensorCapture(np.array(rows), freq, n_periods, t_start or 0.0, done_at)

    def capture_encoder(self, rate_hz: float, duration_s: float
                        ) -> tuple[np.ndarray, np.ndarray]:
        """Log the encoder (device-timed). Returns ``(t_ns, counts)`` arrays (raw; see
        :class:`drivers.encoder.Encoder` for radians and velocity)."""
        rate, total = float(rate_hz), float(duration_s)
        chunks = [total]
        if not self.has_op_watchdog and total > UNGUARDED_CAPTURE_S:
            # whole records per chunk, as many as the one operation would have logged
            n = max(1, round(rate * total))
            per = max(1, int(UNGUARDED_CAPTURE_S * rate))
            chunks = [min(per, n - k) / rate for k in range(0, n, per)]
        parts = []
        for d in chunks:
            ack, done = self._run("capture_encoder", rate_hz=rate, duration_s=d)
            parts += self._read_all("read_encoder_log", ack["op_id"], done["records"],
                                    "records")
        rec = np.concatenate(parts) if parts else np.zeros(0, P.COMMANDS[
            "read_encoder_log"].reply.dtype)
        return rec["t_ns"].astype(np.uint64), rec["counts"].astype(np.int64)

    def _loop_records(self, ack: P.Message, done: P.Message) -> np.ndarray:
        parts = self._read_all("read_loop_log", ack["op_id"], done["records"], "records")
        return np.concatenate(parts) if parts else np.zeros(0, P.COMMANDS[
            "read_loop_log"].reply.dtype)

    def _loop_log(self, ack: P.Message, done: P.Message) -> LoopLog:
        return self._as_loop_log(self._loop_records(ack, done))

    def _as_loop_log(self, rec: np.ndarray) -> LoopLog:
        return LoopLog(rec["t_ns"] * 1e-9, rec["ref_counts"].astype(np.int64),
                       rec["counts"].astype(np.int64), rec["u"].astype(float),
                       self.encoder_cpr)

    def configure_loop(self, settings: LoopSettings | None = None, **overrides: Any
                       ) -> LoopSettings:
        """Send the position-loop settings (``settings`` with ``overrides`` applied)."""
        s = settings or LoopSettings()
        if overrides:
            s = LoopSettings(**{**asdict(s), **overrides})
        self._request("configure_loop", **asdict(s))
        self.loop_settings = s
        return s

    @property
    def has_op_watchdog(self) -> bool:
        """The device's watchdog runs during long operations (capability ``op watchdog``):
        the host keeps it fed while it waits. Without it the watchdog is held while an
        operation runs, so captures are split into operations of at most
        :data:`UNGUARDED_CAPTURE_S` (docs/protocol.md, *Watchdog*)."""
        return self.identity.has(P.CAP_OP_WATCHDOG)

    @property
    def has_loop_rest(self) -> bool:
        """The firmware has protocol 1.1's ``configure_rest`` (capability ``loop rest``)."""
        return self.identity.has(P.CAP_LOOP_REST)

    def configure_rest(self, settings: RestSettings) -> RestSettings:
        """Send the rest band and loop end (``configure_rest``).

        Raises
        ------
        HardwareError
            If the firmware lacks the capability (:attr:`has_loop_rest`).
        """
        if not self.has_loop_rest:
            raise HardwareError(f"the FPGA on {self.port} (firmware {self.identity.firmware}, "
                                f"protocol {self.identity.protocol}) has no loop rest band",
                                hint="update the FPGA firmware to protocol 1.1")
        self._request("configure_rest", **asdict(settings))
        self.rest_settings = settings
        return settings

    @property
    def has_tracking(self) -> bool:
        """The firmware has the frequency tracker (capability ``track``)."""
        return self.identity.has(P.CAP_TRACK)

    def configure_tracking(self, settings: TrackingSettings | None) -> None:
        """Start the frequency tracker from the present drive frequency (``settings``), or
        stop it (None: the frequency stays where the tracker left it).

        Raises
        ------
        HardwareError
            If the firmware lacks the capability (:attr:`has_tracking`).
        """
        if not self.has_tracking:
            raise HardwareError(f"the FPGA on {self.port} (firmware {self.identity.firmware}) "
                                "has no frequency tracker",
                                hint="run with --no-track, or update the FPGA firmware")
        if settings is None:
            dt = P.COMMANDS["configure_tracking"].request.dtype
            self._request("configure_tracking", enable=False, ref_hz=28000.0, range_hz=1.0,
                          slew_hz_per_s=1.0, kp=0.0, ki=0.0, n_periods=128, min_ratio=0.0,
                          hbw1_hz=1.0, hbw2_hz=1.0, detune1=0.0, detune2=0.0,
                          coefs=np.zeros(0, dt))
        else:
            self._request("configure_tracking", **settings.request_fields())
        self.tracking = settings

    def track_status(self) -> TrackStatus | None:
        """The tracker's state (None on a firmware without one)."""
        if not self.has_tracking:
            return None
        r = self._request("track_status")
        return TrackStatus(state=P.TrackState(int(r["state"])).name.lower(),
                           reason=P.TrackLoss(int(r["reason"])).name.lower(),
                           freq_hz=float(r["freq_hz"]), error_hz=float(r["error_hz"]),
                           rate_hz_per_s=float(r["rate_hz_per_s"]), ratio=float(r["ratio"]),
                           updates=int(r["updates"]), ref_hz=float(r["ref_hz"]))

    def modulate(self, u0: float, amp_u: float, freq_hz: float, duration_s: float, *,
                 closed_loop: bool = False, log_every: int = 1) -> LoopLog:
        """Drive u(t) = u0 + amp_u sin(2 pi freq_hz t) through the path (device-timed).

        Refused if the path's amplitude would change faster than the slew limit
        (steepest |da/du| on the swept range x 2 pi f amp_u).
        """
        if self.path is not None:
            rate = self.path.max_slope(u0 - amp_u, u0 + amp_u) * 2 * math.pi * freq_hz * amp_u
            if rate > self.limits.max_slew_per_s:
                raise InputError(
                    f"modulate: the path's amplitude would change at {rate:.3g}/s, above "
                    f"limits.max_slew_per_s = {self.limits.max_slew_per_s:g}/s; refused",
                    hint="lower amp_u or freq_hz")
        ack, done = self._run("modulate", u0=float(u0), amp_u=float(amp_u),
                              freq_hz=float(freq_hz), closed_loop=bool(closed_loop),
                              duration_s=float(duration_s), log_every=int(log_every))
        self._after_loop()
        return self._loop_log(ack, done)

    def run_loop(self, reference: Sequence[tuple[float, float]] | np.ndarray,
                 duration_s: float, *, relative: bool = True, log_every: int = 1,
                 on_done: Callable[[], None] | None = None) -> LoopLog:
        """Run the configured position loop on a reference sequence (device-timed).

        Parameters
        ----------
        reference : sequence of (t_s, ref_rad)
            Points joined linearly; equal times make a step; the last value holds.
        duration_s : float
            Length of the run, s (device time).
        relative : bool
            The reference is an offset from the position at the start.
        on_done : callable, optional
            Called when the device reports the end, before the log is read (a 1.0 firmware
            keeps driving the loop's last u until told otherwise).

        Raises
        ------
        InputError
            A reference ramp faster than ``limits.max_speed_rad_s`` (steps are allowed:
            the loop's own limits bound them).
        """
        ref = np.asarray(reference, dtype=float)
        if ref.ndim != 2 or ref.shape[1] != 2 or len(ref) == 0:
            raise InputError("run_loop: reference must be a list of (t_s, ref_rad) points")
        dt, dr = np.diff(ref[:, 0]), np.diff(ref[:, 1])
        ramps = dt > 0
        if np.any(ramps):
            self.limits.check_speed(float(np.max(np.abs(dr[ramps] / dt[ramps]))),
                                    "run_loop reference")
        counts = np.rint(ref[:, 1] * self.encoder_cpr / (2 * math.pi))
        if np.any(np.abs(counts) > 2**31 - 1):
            raise InputError("run_loop: reference beyond the encoder's i32 count range")
        if not self.has_op_watchdog and self.has_loop_rest \
                and float(duration_s) > UNGUARDED_LOOP_S:
            rec = self._run_loop_chained(np.stack([ref[:, 0], counts], axis=1),
                                         float(duration_s), bool(relative), int(log_every))
            self._after_loop()
            if on_done is not None:
                on_done()
            return self._as_loop_log(rec)
        ack, done = self._run("run_loop", duration_s=float(duration_s),
                              log_every=int(log_every), relative=bool(relative),
                              reference={"t_s": ref[:, 0], "ref_counts": counts.astype(np.int32)})
        self._after_loop()
        if on_done is not None:
            on_done()       # before the (long) log read: e.g. end a 1.0 loop's stale u
        return self._loop_log(ack, done)

    def _run_loop_chained(self, ref: np.ndarray, duration_s: float, relative: bool,
                          log_every: int) -> np.ndarray:
        """One ``run_loop`` as consecutive operations of at most :data:`UNGUARDED_LOOP_S`
        on a device whose watchdog is held while an operation runs.

        The device joins them with ``EndMode.HOLD`` (the loop stays closed, its state kept);
        the requested end (``KEEP``/``ZERO``) is applied after the last one. ``ref`` holds
        (t_s, counts) rows; a relative run is made absolute from the position at the start.
        A run that ends early by the settle end, with no reference point still to come, ends
        the chain. Returns the concatenated log records.
        """
        rest = self.rest_settings or RestSettings()
        hold = int(P.EndMode.HOLD)
        if rest.end_mode != hold:
            self._request("configure_rest", **{**asdict(rest), "end_mode": hold})
        rate = float(getattr(self, "loop_settings", LoopSettings()).rate_hz)
        per_s = max(1, int(UNGUARDED_LOOP_S * rate / log_every)) * log_every / rate
        ref = ref.copy()
        if relative:
            ref[:, 1] += int(self.get_position()["counts"])
        records: list[Any] = []
        t = 0.0
        while duration_s - t > 0.5 / rate:
            d = min(per_s, duration_s - t)
            pts = _reference_between(ref, t, t + d)
            ack, done = self._run("run_loop", duration_s=d, log_every=log_every, relative=False,
                                  reference={"t_s": pts[:, 0],
                                             "ref_counts": pts[:, 1].astype(np.int32)})
            records.append(self._loop_records(ack, done))
            ran = (done.clock_ns - int(done["t_start_ns"])) * 1e-9
            t += ran
            if ran <= 0 or (ran < d - 0.5 / rate and not np.any(ref[:, 0] > t)):
                break       # the settle end: resting at the last reference
        if rest.end_mode != hold:
            last_u = float(records[-1]["u"][-1]) if len(records[-1]) else 0.0
            self._request("set_u", u=0.0 if rest.end_mode == P.EndMode.ZERO else last_u)
            self._request("configure_rest", **asdict(rest))
        return np.concatenate(records)

    # ---- summary -------------------------------------------------------------------------
    def describe(self) -> dict[str, Any]:
        """Identity and status as a JSON-able dict (for ``labctl bench info``)."""
        i = self.identity
        st = self.status()
        return {"port": self.port, "model": i.model, "serial": i.serial, "firmware": i.firmware,
                "protocol": i.protocol, "capabilities": i.capability_names,
                "n_channels": i.n_channels, "n_sensors": i.n_sensors,
                "encoder_cpr": i.encoder_cpr, "status": st.as_dict()}
