"""Messages of the bench wire protocol, version 1: header, command table, message type.

A *message* is the payload of one frame (see :mod:`drivers.framing`). It is a fixed
16-byte little-endian header followed by a body laid out by the command table::

    offset size type  field
    0      1    u8    version   protocol major version (PROTOCOL_MAJOR)
    1      1    u8    kind      1 request, 2 reply, 3 event
    2      2    u16   seq       request sequence number; replies and events echo it
    4      1    u8    command   command id (table below)
    5      1    u8    status    0 in requests; Status code in replies and events
    6      2    u16   reserved  0 (receivers ignore it)
    8      8    u64   clock_ns  device clock in ns (0 in requests)

Body = the layout's fixed fields (``struct``, little-endian, packed) and, if the layout
has one, a *block*: a ``u32`` record count and that many packed records (binary bulk
data: float64 pairs for complex captures, int32 counts with u64 timestamps for logs).
A reply whose status is not OK carries instead a UTF-8 text detail (at most 255 bytes).

Bytes become a :class:`Message` and back in :mod:`drivers.codec`; this module is what a
message is: header layout, command table, enumerations, limits, errors. docs/protocol.md is
the specification.

The command table is declared one command a line; a layout is a string of
``name:type`` items with an optional range ``[lo,hi]`` or choice set ``{a,b}``, and an
optional block ``| blockname= name:type ...``. Types: ``u8 u16 u32 u64 i8 i16 i32 i64
f4 f8 bool sN`` (N-byte NUL-padded ASCII) and, in blocks only, ``c16`` (complex128:
float64 real, float64 imaginary). Field names carry their unit (``_hz``, ``_s``,
``_rad``, ``_ns``, ``_v``, ``_a``, ``counts``); amplitudes and u are dimensionless.
"""

from __future__ import annotations

import math
import re
import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

import numpy as np

from labctl.core import fpgalimits as FL
from labctl.core.errors import HardwareError, InputError

PROTOCOL_MAJOR = 1
PROTOCOL_MINOR = 1

HEADER = struct.Struct("<BBHBBHQ")
HEADER_SIZE = HEADER.size  # 16
#: Largest message (header + body) either side may send; a frame is at most ~65.8 kB.
MAX_MESSAGE = 65536
MAX_DETAIL = 255
#: Device log memory, in records, for encoder and loop logs (1 MiB records).
MAX_LOG_RECORDS = 1 << 20
#: Most points of a reference sequence (run_loop).
MAX_REFERENCE_POINTS = 4096


class Kind(IntEnum):
    """Message kind (header byte 1)."""

    REQUEST = 1
    REPLY = 2
    EVENT = 3


class Status(IntEnum):
    """Status / error codes (header byte 5). docs/protocol.md gives the full meanings."""

    OK = 0
    UNKNOWN_COMMAND = 1   # the device does not implement this command id
    BAD_LENGTH = 2        # the request body does not match the command's layout
    BAD_VALUE = 3         # a field outside the device's range (detail names it)
    BAD_VERSION = 4       # header protocol major version differs from the device's
    BUSY = 5              # a long operation runs and this command would interfere
    NOT_READY = 6         # a precondition is missing (detail says which)
    NO_DATA = 7           # read of a stale op id, or offset past the end of the data
    TOO_LARGE = 8         # the request exceeds device memory
    ABORTED = 9           # long operation ended by abort or by outputs switched off
    ENCODER_LOST = 10     # encoder signal lost: outputs turned off
    WATCHDOG = 11         # no host traffic within the watchdog time: outputs turned off
    AMP_FAULT = 12        # an amplifier fault (over-current, dead channel, trip)
    INTERNAL = 13         # device internal error
    TRACK_LOST = 14       # the frequency tracker lost lock: outputs turned off (capability 128)


class OpState(IntEnum):
    """State of the last long operation (``status`` reply field ``op_state``)."""

    IDLE = 0      # none since power-up
    RUNNING = 1
    DONE = 2
    ABORTED = 3
    FAILED = 4


class DriveMode(IntEnum):
    """Where the drive's amplitudes and phases come from (``status.drive_mode``)."""

    DIRECT = 0    # set_drive values
    PATH = 1      # control path evaluated at u


class AntiWindup(IntEnum):
    """Anti-windup method of the position loop (``configure_loop.antiwindup``)."""

    NONE = 0
    CLAMP = 1         # conditional integration: freeze the integrator while saturated
    BACK_CALC = 2     # back-calculation: integrator += kaw * (u_applied - u_unclipped) dt


class EndMode(IntEnum):
    """What the position loop leaves when a ``run_loop`` ends (``configure_rest.end_mode``)."""

    KEEP = 0      # protocol 1.0: the drive stays at the loop's last u
    ZERO = 1      # u goes to 0 (the path's point of no torque)
    HOLD = 2      # the loop stays closed on the last reference until the next drive command


#: Capability bits of ``identify.capabilities``.
CAP_DRIVE, CAP_SENSORS, CAP_ENCODER, CAP_LOOP, CAP_AMPLIFIER = 1, 2, 4, 8, 16
#: protocol 1.1: ``configure_rest`` (0x24): the loop's rest band, its end and early settle end
CAP_LOOP_REST = 32
#: the watchdog also runs during long operations (one expiring ends the operation with
#: ``WATCHDOG``, outputs off); without it the watchdog is held while an operation runs
CAP_OP_WATCHDOG = 64
#: the frequency tracker (``configure_tracking`` 0x16, ``track_status`` 0x17, status
#: ``TRACK_LOST``): a compatible addition within 1.1, announced by this bit alone
CAP_TRACK = 128


class TrackState(IntEnum):
    """State of the frequency tracker (``track_status.state``)."""

    OFF = 0       # not configured, or switched off
    TRACKING = 1  # enabled and updating
    WAITING = 2   # enabled, but the outputs are off or the drive is below the tracker's floor
    LOST = 3      # lock lost: outputs off, drive commands refused until configure_tracking


class TrackLoss(IntEnum):
    """Why the tracker lost lock (``track_status.reason``)."""

    NONE = 0
    RANGE = 1      # the frequency would leave ref_hz +- range_hz
    AMPLITUDE = 2  # the response fell below min_ratio of the reference's prediction


class ProtocolError(HardwareError):
    """A message from the device that does not follow the protocol."""


class RequestError(ProtocolError):
    """A request a device must refuse; carries what the error reply needs.

    Attributes
    ----------
    status : Status
        Code to send back (BAD_LENGTH, UNKNOWN_COMMAND, BAD_VERSION, BAD_VALUE).
    seq, command_id : int or None
        From the header, if it was readable (no reply is possible without them).
    detail : str
        Text for the error reply.
    """

    def __init__(self, status: Status, detail: str, *, seq: int | None = None,
                 command_id: int | None = None) -> None:
        super().__init__(f"{status.name}: {detail}")
        self.status = status
        self.detail = detail
        self.seq = seq
        self.command_id = command_id


class DeviceError(HardwareError):
    """The device answered with an error status.

    Attributes
    ----------
    status : Status or int
        The code (an int if this labctl does not know it).
    command : str
        The command that failed.
    detail : str
        The device's text.
    """

    def __init__(self, command: str, status: Status | int, detail: str = "", *,
                 port: str | None = None) -> None:
        name = status.name if isinstance(status, Status) else f"code {status}"
        where = f" on {port}" if port else ""
        text = f"device{where} refused {command}: {name}"
        if detail:
            text += f" ({detail})"
        super().__init__(text, hint=_STATUS_HINTS.get(status))
        self.status = status
        self.command = command
        self.detail = detail


_STATUS_HINTS: dict[Any, str] = {
    Status.BAD_VERSION: "the device firmware and labctl speak different protocol versions",
    Status.BUSY: "a long operation is running: wait for it or send abort",
    Status.WATCHDOG: "the host was silent longer than the watchdog time",
    Status.AMP_FAULT: "check the amplifier status and clear the faults",
    Status.ENCODER_LOST: "check the encoder magnet and cable",
}


# --------------------------------------------------------------------------- layouts

_TYPES: dict[str, tuple[str, str]] = {  # type -> (struct code, numpy dtype)
    "u8": ("B", "<u1"), "u16": ("H", "<u2"), "u32": ("I", "<u4"), "u64": ("Q", "<u8"),
    "i8": ("b", "<i1"), "i16": ("h", "<i2"), "i32": ("i", "<i4"), "i64": ("q", "<i8"),
    "f4": ("f", "<f4"), "f8": ("d", "<f8"), "bool": ("?", "<u1"), "c16": ("", "<c16"),
}
_ITEM = re.compile(r"^([a-z_][a-z0-9_]*):([a-z0-9]+)(\[[^\]]*\]|\{[^}]*\})?$")


def _number(text: str) -> float:
    """Parse a bound like ``1e3``, ``-2pi`` or ``pi``."""
    text = text.strip()
    if text.endswith("pi"):
        head = text[:-2]
        return (float(head) if head not in ("", "-", "+") else float(head + "1")) * math.pi
    return float(text)


@dataclass(frozen=True)
class Field:
    """One field of a layout.

    Attributes
    ----------
    name : str
        Field name; its suffix gives the unit (``_hz``, ``_s``, ``_rad``, ``_ns``...).
    type : str
        Wire type (``u8`` ... ``f8``, ``bool``, ``sN``, ``c16``).
    lo, hi : float or None
        Closed range a request value must lie in.
    choices : tuple of int or None
        Allowed values, if the field is an enumeration.
    """

    name: str
    type: str
    lo: float | None = None
    hi: float | None = None
    choices: tuple[int, ...] | None = None

    @property
    def struct_code(self) -> str:
        if self.type.startswith("s"):
            return f"{int(self.type[1:])}s"
        return _TYPES[self.type][0]

    @property
    def dtype(self) -> str:
        if self.type.startswith("s"):
            return f"S{int(self.type[1:])}"
        return _TYPES[self.type][1]

    @property
    def is_float(self) -> bool:
        return self.type in ("f4", "f8", "c16")

    def describe_range(self) -> str:
        if self.choices is not None:
            return "{" + ", ".join(str(c) for c in self.choices) + "}"
        if self.lo is not None:
            return f"[{self.lo:g}, {self.hi:g}]"
        return ""


def _parse_field(item: str) -> Field:
    m = _ITEM.match(item)
    if not m:
        raise ValueError(f"bad layout item {item!r}")
    name, typ, rng = m.groups()
    if typ not in _TYPES and not re.fullmatch(r"s[1-9][0-9]*", typ):
        raise ValueError(f"unknown type {typ!r} in {item!r}")
    lo = hi = None
    choices = None
    if rng and rng.startswith("["):
        lo, hi = (_number(x) for x in rng[1:-1].split(","))
    elif rng:
        choices = tuple(int(x) for x in rng[1:-1].split(","))
    return Field(name, typ, lo, hi, choices)


@dataclass(frozen=True)
class Layout:
    """The body layout of one message: fixed fields, then an optional block.

    Attributes
    ----------
    fields : tuple of Field
        Fixed fields, packed in order.
    block_name : str
        Keyword under which the block travels in ``**fields`` / ``Message.fields`` (empty
        without a block).
    block : tuple of Field
        Record fields of the block (empty if there is no block). A one-field block is
        exchanged as a plain 1-D array, a multi-field one as a numpy structured array.
    """

    fields: tuple[Field, ...] = ()
    block_name: str = ""
    block: tuple[Field, ...] = ()
    packer: struct.Struct = field(init=False, repr=False, compare=False)
    dtype: np.dtype | None = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if any(f.type == "c16" for f in self.fields):
            raise ValueError("c16 is allowed in blocks only")
        object.__setattr__(
            self, "packer", struct.Struct("<" + "".join(f.struct_code for f in self.fields)))
        dt = np.dtype([(f.name, f.dtype) for f in self.block]) if self.block else None
        object.__setattr__(self, "dtype", dt)

    @classmethod
    def parse(cls, spec: str) -> Layout:
        """Build a layout from ``"a:u8 b:f8[0,1] | blk= x:f8 y:i32"``."""
        head, _, tail = spec.partition("|")
        fields = tuple(_parse_field(t) for t in head.split())
        if not tail.strip():
            return cls(fields)
        tokens = tail.split()
        if not tokens[0].endswith("="):
            raise ValueError(f"block needs a name ('name= ...') in {spec!r}")
        return cls(fields, tokens[0][:-1], tuple(_parse_field(t) for t in tokens[1:]))

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.fields) + ((self.block_name,) if self.block else ())

    @property
    def fixed_size(self) -> int:
        """Bytes of the fixed part, plus the block count if there is a block."""
        return self.packer.size + (4 if self.block else 0)

    @property
    def record_size(self) -> int:
        return self.dtype.itemsize if self.dtype is not None else 0


@dataclass(frozen=True)
class Command:
    """One entry of the command table.

    Attributes
    ----------
    id : int
        Command id (header byte 4).
    name : str
        Name used by :func:`encode_request` and in logs.
    kind : str
        ``"idempotent"`` (safe to resend: the transport retries it), ``"long"`` (a long
        operation: immediate ACK reply, then an ``op_done`` event; never resent) or
        ``"event"`` (sent by the device only).
    request, reply : Layout
        Body layouts.
    check : callable or None
        Cross-field validator ``check(fields) -> message or None`` for requests.
    doc : str
        One-line meaning.
    """

    id: int
    name: str
    kind: str
    request: Layout
    reply: Layout
    check: Callable[[Mapping[str, Any]], str | None] | None = field(default=None, repr=False)
    doc: str = field(default="", repr=False)

    def __repr__(self) -> str:
        return f"Command(0x{self.id:02x} {self.name}, {self.kind})"

    @property
    def idempotent(self) -> bool:
        return self.kind == "idempotent"

    @property
    def long(self) -> bool:
        return self.kind == "long"


# --------------------------------------------------------------------------- checks

def _chk_path(f: Mapping[str, Any]) -> str | None:
    if not f["u_min"] < f["u_max"]:
        return f"u_min ({f['u_min']}) must be below u_max ({f['u_max']})"
    n = f["n_points"] * f["n_channels"]
    if len(f["points"]) != n:
        return (f"points has {len(f['points'])} records; n_points * n_channels = {n} "
                "(point-major, channel-minor)")
    return None


def _chk_modulate(f: Mapping[str, Any]) -> str | None:
    if abs(f["u0"]) + f["amp_u"] > 1.0:
        return f"|u0| + amp_u = {abs(f['u0']) + f['amp_u']:g} exceeds 1 (u is in [-1, 1])"
    return None


def _chk_loop(f: Mapping[str, Any]) -> str | None:
    if not f["u_min"] < f["u_max"]:
        return f"u_min ({f['u_min']}) must be below u_max ({f['u_max']})"
    if f["d_filter_hz"] >= f["rate_hz"] / 2:
        return (f"d_filter_hz ({f['d_filter_hz']:g}) must be below the Nyquist frequency "
                f"rate_hz/2 = {f['rate_hz'] / 2:g}")
    return None


def _chk_rest(f: Mapping[str, Any]) -> str | None:
    if f["rest_exit"] < f["rest_band"]:
        return f"rest_exit ({f['rest_exit']:g}) must be at least rest_band ({f['rest_band']:g})"
    return None


def _chk_track(f: Mapping[str, Any]) -> str | None:
    n = len(f["coefs"])
    if n % 2:
        return f"coefs needs 2 x n_sensors records (mode-major), got {n}"
    if f["enable"] and n == 0:
        return "enable = 1 needs the detector's coefs (2 x n_sensors records)"
    return None


def _chk_run_loop(f: Mapping[str, Any]) -> str | None:
    ref = f["reference"]
    if not 1 <= len(ref) <= MAX_REFERENCE_POINTS:
        return f"reference needs 1..{MAX_REFERENCE_POINTS} points, got {len(ref)}"
    t = ref["t_s"]
    if t[0] != 0.0:
        return f"reference must start at t_s = 0 (got {t[0]:g})"
    if np.any(np.diff(t) < 0):
        return "reference t_s must be non-decreasing (equal times make a step)"
    if t[-1] > f["duration_s"]:
        return f"reference runs to {t[-1]:g} s, past duration_s = {f['duration_s']:g} s"
    return None


def _chk_encoder(f: Mapping[str, Any]) -> str | None:
    n = f["rate_hz"] * f["duration_s"]
    if n > MAX_LOG_RECORDS:
        return f"rate_hz * duration_s = {n:.0f} records exceeds the log memory " \
               f"({MAX_LOG_RECORDS})"
    return None


def _chk_drive(f: Mapping[str, Any]) -> str | None:
    if not 1 <= len(f["channels"]) <= 16:
        return f"channels needs 1..16 records (one per channel), got {len(f['channels'])}"
    return None


# --------------------------------------------------------------------------- the table

_ACK = "op_id:u16 duration_s:f8 records:u32"
_READ = "op_id:u16 offset:u32 count:u32[1,65536]"
_STATUS = ("outputs_enabled:bool drive_mode:u8 ramping:bool freq_hz:f8 u:f8 path_points:u16 "
           "path_crc:u32 encoder_ok:bool watchdog_s:f8 watchdog_tripped:bool op_state:u8 op_cmd:u8 "
           "op_id:u16 op_seq:u16 op_status:u8 op_records:u32 op_t_start_ns:u64")
_IDENTIFY = ("model:s16 serial:s16 firmware:s16 proto_major:u8 proto_minor:u8 "
             "capabilities:u32 n_channels:u8 n_sensors:u8 encoder_cpr:u32")
def _rng(lo_hi: tuple[float, float]) -> str:
    return f"[{lo_hi[0]:g},{lo_hi[1]:g}]"


# the documented limits are core's (the bench-file validator checks the same numbers)
_G = _rng((0.0, FL.LOOP_GAIN_MAX))
_LOOP = (f"rate_hz:f8{_rng(FL.LOOP_RATE_HZ)} kp:f8{_G} ki:f8{_G} kd:f8{_G} "
         f"d_filter_hz:f8{_rng(FL.D_FILTER_HZ)} "
         "antiwindup:u8{0,1,2} kaw:f8[0,1e6] u_min:f8[-1,1] u_max:f8[-1,1] "
         "deadzone:f8[0,0.5] dz_band:f8[1e-6,0.5] kff_v:f8[-1e3,1e3] u_bias:f8[-1,1]")
_REST = ("rest_band:f8[0,0.1] rest_exit:f8[0,0.1] rest_still:u16[0,10000] "
         "nudge_rate:f8[0,100] brake_decel:f8[0,10000] brake_u:f8[0,1] brake_hyst:f8[0.01,1] "
         "end_mode:u8{0,1,2} settle_s:f8[0,60]")
_TRACK = ("enable:bool ref_hz:f8[1000,100000] range_hz:f8[0.1,1000] "
          "slew_hz_per_s:f8[0.001,100] kp:f8[0,1000] ki:f8[0,10000] "
          "n_periods:u32[16,100000] min_ratio:f8[0,1] hbw1_hz:f8[0.01,1000] "
          "hbw2_hz:f8[0.01,1000] detune1:f8[-10,10] detune2:f8[-10,10] "
          "| coefs= w_re:f8[-1e3,1e3] w_im:f8[-1e3,1e3] b_re:f8[-1,1] b_im:f8[-1,1]")
_TRACK_STATUS = ("state:u8 reason:u8 freq_hz:f8 error_hz:f8 rate_hz_per_s:f8 ratio:f8 "
                 "updates:u32 ref_hz:f8")
_AMP = ("enabled:bool gain_v:f8 v_max:f8 | channels= enabled:bool over_current:bool "
        "dead:bool tripped:bool voltage_v:f8 current_a:f8")

I, L, E = "idempotent", "long", "event"


def _c(id_: int, name: str, kind: str, request: str | None, reply: str,
       check: Callable[[Mapping[str, Any]], str | None] | None = None, doc: str = ""
       ) -> Command:
    return Command(id_, name, kind, Layout.parse(request or ""), Layout.parse(reply),
                   check, doc)


_TABLE: tuple[Command, ...] = (
    # id  name                kind request                                 reply
    _c(0x01, "identify", I, "", _IDENTIFY, doc="device, serial number, protocol version"),
    _c(0x02, "status", I, "", _STATUS, doc="outputs, watchdog, last long operation"),
    _c(0x03, "set_watchdog", I, "timeout_s:f8[0.01,600]", "", doc="watchdog time, s"),
    _c(0x04, "abort", I, "", "op_id:u16 was_running:bool", doc="stop the long operation"),
    _c(0x10, "set_frequency", I, f"freq_hz:f8{_rng(FL.DRIVE_FREQ_HZ)}", "",
       doc="drive frequency, Hz"),
    _c(0x11, "set_drive", I, "ramp_s:f8[0,60] | channels= amplitude:f8[0,1] "
       "phase_rad:f8[-4pi,4pi]", "", _chk_drive, "all channels' amplitude+phase, atomically"),
    _c(0x12, "output_enable", I, "enable:bool", "", doc="drive outputs on/off"),
    _c(0x13, "load_path", I, "u_min:f8[-1,1] u_max:f8[-1,1] n_points:u16[2,1024] "
       "n_channels:u8[1,16] | points= amplitude:f8[0,1] phase_rad:f8[-16pi,16pi]",
       "path_crc:u32", _chk_path, "control path: amplitude, phase per channel vs u"),
    _c(0x14, "set_u", I, "u:f8[-1,1]", "", doc="drive from the control path at u"),
    _c(0x15, "modulate", L, "u0:f8[-1,1] amp_u:f8[0,1] freq_hz:f8[0.001,500] "
       "closed_loop:bool duration_s:f8[0.001,3600] log_every:u16[1,10000]", _ACK,
       _chk_modulate, "u = u0 + amp_u sin(2 pi f t), open loop or added to the loop"),
    _c(0x16, "configure_tracking", I, _TRACK, "", _chk_track,
       doc="frequency tracker: reference, detector, loop gains, lock range (capability 128)"),
    _c(0x17, "track_status", I, "", _TRACK_STATUS,
       doc="frequency tracker state, tracked frequency, last error (capability 128)"),
    _c(0x20, "configure_loop", I, _LOOP, "", _chk_loop, doc="position loop settings"),
    _c(0x21, "run_loop", L, "duration_s:f8[0.001,3600] log_every:u16[1,10000] relative:bool "
       "| reference= t_s:f8[0,3600] ref_counts:i32", _ACK, _chk_run_loop,
       "position loop on a reference sequence"),
    _c(0x22, "capture_encoder", L, "rate_hz:f8[1,100000] duration_s:f8[0.001,3600]", _ACK,
       _chk_encoder, "log encoder counts at a rate for a duration"),
    _c(0x24, "configure_rest", I, _REST, "", _chk_rest,
       doc="loop rest band, end of a run, settle end"),
    _c(0x23, "get_position", I, "", "counts:i32 encoder_ok:bool", doc="encoder now"),
    _c(0x30, "capture_sensors", L, "n_periods:u32[1,10000000] repeats:u32[1,100000]", _ACK,
       doc="complex sensor amplitudes over N drive periods"),
    _c(0x40, "read_sensors", I, _READ, "op_id:u16 offset:u32 total:u32 n_sensors:u8 "
       "n_periods:u32 freq_hz:f8 | x= x:c16", doc="fetch a sensor capture"),
    _c(0x41, "read_encoder_log", I, _READ,
       "op_id:u16 offset:u32 total:u32 | records= t_ns:u64 counts:i32",
       doc="fetch an encoder log"),
    _c(0x42, "read_loop_log", I, _READ, "op_id:u16 offset:u32 total:u32 | records= "
       "t_ns:u64 ref_counts:i32 counts:i32 u:f8", doc="fetch a loop/modulation log"),
    _c(0x50, "amp_enable", I, "enable:bool", "", doc="all amplifier channels on/off"),
    _c(0x51, "amp_status", I, "", _AMP, doc="amplifier state and per-channel faults"),
    _c(0x52, "amp_clear_faults", I, "", "faults_left:bool", doc="clear latched faults"),
    _c(0x70, "op_done", E, None, "op_id:u16 op_cmd:u8 records:u32 t_start_ns:u64",
       doc="a long operation ended (status says how)"),
)

COMMANDS: dict[str, Command] = {c.name: c for c in _TABLE}
BY_ID: dict[int, Command] = {c.id: c for c in _TABLE}
assert len(COMMANDS) == len(BY_ID) == len(_TABLE), "duplicate command name or id"


def command(cmd: str | int | Command) -> Command:
    """Look a command up by name, id or pass it through; InputError if unknown."""
    if isinstance(cmd, Command):
        return cmd
    table = BY_ID if isinstance(cmd, int) else COMMANDS
    try:
        return table[cmd]  # type: ignore[index]
    except KeyError:
        raise InputError(f"unknown protocol command {cmd!r}",
                         hint="known: " + ", ".join(COMMANDS)) from None


def max_records(cmd: str | int | Command, side: str = "reply") -> int:
    """Most block records one ``side`` ("request"/"reply") message of ``cmd`` can hold."""
    layout = getattr(command(cmd), side)
    if not layout.block:
        return 0
    return (MAX_MESSAGE - HEADER_SIZE - layout.fixed_size) // layout.record_size


# --------------------------------------------------------------------------- messages

@dataclass(frozen=True)
class Message:
    """A decoded message of any kind.

    ``msg["name"]`` gives a field (a block is a numpy array under its block name).
    ``clock_ns`` is the device clock (replies and events), ns since device power-up.
    """

    kind: Kind
    command: Command
    seq: int
    status: Status | int = Status.OK
    clock_ns: int = 0
    fields: dict[str, Any] = field(default_factory=dict)
    detail: str = ""
    version: int = PROTOCOL_MAJOR

    def __getitem__(self, key: str) -> Any:
        return self.fields[key]

    def __repr__(self) -> str:
        return f"<Message {describe(self)}>"

    @property
    def name(self) -> str:
        return self.command.name

    @property
    def ok(self) -> bool:
        return self.status == Status.OK

    @property
    def clock_s(self) -> float:
        """Device clock in seconds."""
        return self.clock_ns * 1e-9


def as_status(code: int) -> Status | int:
    """``Status(code)``, or the plain int for a code this labctl does not know."""
    try:
        return Status(code)
    except ValueError:
        return code


def describe(msg: Message, limit: int = 6) -> str:
    """One-line human summary of a message for logs: name, seq, status, fields."""
    parts = [f"{msg.kind.name.lower()} {msg.name} seq={msg.seq}"]
    if msg.kind != Kind.REQUEST:
        st = msg.status.name if isinstance(msg.status, Status) else str(msg.status)
        parts.append(f"status={st} clock={msg.clock_ns * 1e-9:.6f}s")
    if msg.detail:
        parts.append(repr(msg.detail))
    shown = 0
    for k, v in msg.fields.items():
        if isinstance(v, np.ndarray):
            parts.append(f"{k}=[{len(v)} records]")
        elif shown < limit:
            parts.append(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v!r}")
            shown += 1
    return " ".join(parts)
