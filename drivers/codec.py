"""Encode and decode the messages of the bench wire protocol (:mod:`drivers.protocol`).

A message is the payload of one frame (:mod:`drivers.framing`): the 16-byte header, then a
body laid out by the command's :class:`~drivers.protocol.Layout` (fixed fields, then an
optional block of records). Every request value is checked against its layout's range
before it is sent, and again by the device when it arrives.

The same functions serve both ends: the host uses :func:`encode_request` and
:func:`decode_reply`; a device or the emulator uses :func:`decode_request`,
:func:`encode_reply` and :func:`encode_event`. docs/protocol.md is the specification.
"""

from __future__ import annotations

import functools
import math
import struct
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.protocol import (
    BY_ID,
    COMMANDS,
    HEADER,
    HEADER_SIZE,
    MAX_DETAIL,
    MAX_MESSAGE,
    PROTOCOL_MAJOR,
    Command,
    DeviceError,
    E,
    Field,
    Kind,
    Layout,
    Message,
    ProtocolError,
    RequestError,
    Status,
    as_status,
    command,
)
from labctl.core.errors import InputError

# --------------------------------------------------------------------------- values

@functools.cache
def _int_range(dtype: Any) -> tuple[int, int]:
    """The range of an integer dtype (np.iinfo, built once per type: every request and
    reply checks its integer fields, and np.iinfo costs microseconds each time)."""
    info = np.iinfo(np.dtype(dtype))
    return int(info.min), int(info.max)


def _check_value(f: Field, value: Any) -> tuple[Any, str | None]:
    """Coerce one fixed-field value; return (value, error message or None)."""
    t = f.type
    if t.startswith("s"):
        if not isinstance(value, str):
            return value, f"expected text, got {type(value).__name__}"
        raw = value.encode("ascii", "replace")
        if len(raw) > int(t[1:]):
            return value, f"text longer than {t[1:]} bytes"
        return raw, None
    if t == "bool":
        if value not in (0, 1) or isinstance(value, float):
            return value, f"expected a boolean, got {value!r}"
        return bool(value), None
    if f.is_float:
        try:
            x = float(value)
        except (TypeError, ValueError):
            return value, f"expected a number, got {value!r}"
        if not math.isfinite(x):
            return x, f"{x} is not finite"
        if f.lo is not None and f.hi is not None and not f.lo <= x <= f.hi:
            return x, f"{x:g} outside {f.describe_range()}"
        return x, None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        return value, f"expected an integer, got {value!r}"
    x = int(value)
    lo, hi = _int_range(f.dtype)
    if not lo <= x <= hi:
        return x, f"{x} does not fit {t}"
    if f.choices is not None and x not in f.choices:
        return x, f"{x} not in {f.describe_range()}"
    if f.lo is not None and f.hi is not None and not f.lo <= x <= f.hi:
        return x, f"{x} outside {f.describe_range()}"
    return x, None


def _to_block(layout: Layout, value: Any) -> tuple[np.ndarray | None, str | None]:
    """Coerce a block value (array, structured array, dict of columns, list of tuples)."""
    dt = layout.dtype
    assert dt is not None and dt.names is not None, "a layout without a block"
    names = dt.names
    try:
        if len(layout.block) == 1:
            name = layout.block[0].name
            if isinstance(value, np.ndarray) and value.dtype.names:
                value = value[name]
            arr = np.asarray(value)
            if arr.ndim != 1:
                return None, f"expected a 1-D array, got shape {arr.shape}"
            if np.iscomplexobj(arr) and layout.block[0].type != "c16":
                return None, "complex values for a real field"
            out = np.zeros(len(arr), dt)
            out[name] = arr
        elif isinstance(value, Mapping):
            n = {len(np.atleast_1d(value[k])) for k in names}
            if len(n) != 1:
                return None, "columns of different lengths"
            out = np.zeros(n.pop(), dt)
            for k in names:
                out[k] = value[k]
        elif isinstance(value, np.ndarray) and value.dtype.names:
            out = np.zeros(len(value), dt)
            for k in names:
                out[k] = value[k]
        else:
            out = np.array([tuple(r) for r in value], dtype=dt)
    except KeyError as exc:
        return None, f"missing column {exc.args[0]!r} (needs {', '.join(names)})"
    except (TypeError, ValueError) as exc:
        return None, f"cannot read records ({', '.join(names)}): {exc}"
    return out, None


def _check_block(layout: Layout, arr: np.ndarray) -> str | None:
    for f in layout.block:
        col = arr[f.name]
        if f.is_float and not np.all(np.isfinite(col)):
            i = int(np.flatnonzero(~np.isfinite(col))[0])
            return f"record {i} {f.name} = {col[i]} is not finite"
        if f.choices is not None:
            bad = ~np.isin(col, f.choices)
        elif f.lo is not None:
            bad = (col < f.lo) | (col > f.hi)
        else:
            continue
        if np.any(bad):
            i = int(np.flatnonzero(bad)[0])
            return f"record {i} {f.name} = {col[i]:g} outside {f.describe_range()}"
    return None


def _validate(cmd: Command, fields: Mapping[str, Any]) -> tuple[dict[str, Any], str | None]:
    """Coerce and range-check request fields; return (fields, first problem or None)."""
    layout = cmd.request
    names = layout.names        # a property that builds the tuple: once per message
    missing = [n for n in names if n not in fields]
    extra = [n for n in fields if n not in names]
    if missing or extra:
        parts = []
        if missing:
            parts.append("missing " + ", ".join(missing))
        if extra:
            parts.append("unknown " + ", ".join(extra))
        want = ", ".join(names) or "no fields"
        return dict(fields), "; ".join(parts) + f" (takes {want})"
    out: dict[str, Any] = {}
    for f in layout.fields:
        value, err = _check_value(f, fields[f.name])
        if err:
            return out, f"{f.name}: {err}"
        out[f.name] = value
    if layout.block:
        arr, err = _to_block(layout, fields[layout.block_name])
        if arr is not None:
            err = _check_block(layout, arr)
        if err:
            return out, f"{layout.block_name}: {err}"
        out[layout.block_name] = arr
    if cmd.check is not None:
        view = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in out.items()}
        err = cmd.check(view)
        if err:
            return out, err
    return out, None


def _pack(layout: Layout, values: Mapping[str, Any]) -> bytes:
    body = layout.packer.pack(*(values[f.name] for f in layout.fields))
    if layout.block:
        arr = values[layout.block_name]
        body += struct.pack("<I", len(arr)) + arr.tobytes()
    return body


def _unpack(layout: Layout, body: bytes) -> dict[str, Any]:
    """Parse a body; raises ValueError on a length mismatch."""
    n = layout.packer.size
    if len(body) < n:
        raise ValueError(f"body of {len(body)} bytes, layout needs {layout.fixed_size}")
    values = layout.packer.unpack_from(body)
    out: dict[str, Any] = {}
    for f, v in zip(layout.fields, values, strict=True):
        if f.type.startswith("s"):
            v = v.rstrip(b"\x00").decode("ascii", "replace")
        out[f.name] = v
    if not layout.block:
        if len(body) != n:
            raise ValueError(f"body of {len(body)} bytes, layout needs {n}")
        return out
    if len(body) < n + 4:
        raise ValueError(f"body of {len(body)} bytes, too short for the block count")
    (count,) = struct.unpack_from("<I", body, n)
    size = count * layout.record_size
    if len(body) != n + 4 + size:
        raise ValueError(f"block announces {count} records ({size} bytes), body holds "
                         f"{len(body) - n - 4}")
    arr = np.frombuffer(body, dtype=layout.dtype, count=count, offset=n + 4).copy()
    out[layout.block_name] = arr[layout.block[0].name] if len(layout.block) == 1 else arr
    return out


# --------------------------------------------------------------------------- messages

@dataclass(frozen=True)
class Header:
    """The 16-byte message header."""

    version: int
    kind: int
    seq: int
    command_id: int
    status: int
    clock_ns: int


def peek_header(payload: bytes) -> Header:
    """Parse the header of a message; ProtocolError if it is shorter than 16 bytes."""
    if len(payload) < HEADER_SIZE:
        raise ProtocolError(f"message of {len(payload)} bytes is shorter than its "
                            f"{HEADER_SIZE}-byte header")
    v, kind, seq, cid, status, _reserved, clock = HEADER.unpack_from(payload)
    return Header(v, kind, seq, cid, status, clock)


def _header(kind: Kind, seq: int, cmd: Command, status: int, clock_ns: int,
            version: int = PROTOCOL_MAJOR) -> bytes:
    if not 0 <= seq <= 0xFFFF:
        raise InputError(f"sequence number {seq} does not fit u16")
    if not 0 <= clock_ns < 1 << 64:
        raise InputError(f"clock_ns {clock_ns} does not fit u64")
    return HEADER.pack(version, int(kind), seq, cmd.id, int(status), 0, int(clock_ns))


def _check_size(cmd: Command, data: bytes) -> bytes:
    if len(data) > MAX_MESSAGE:
        raise InputError(f"{cmd.name}: message of {len(data)} bytes exceeds the protocol "
                         f"limit of {MAX_MESSAGE}", hint="send the data in smaller blocks")
    return data


def encode_request(cmd: str | int | Command, seq: int, **fields: Any) -> bytes:
    """Build a request message (a frame payload) after validating every value.

    Parameters
    ----------
    cmd : str, int or Command
        Command name (``"set_frequency"``), id or table entry.
    seq : int
        Sequence number, 0..65535 (the transport uses 1..65535).
    **fields
        The request layout's fields, in the units their names carry; a block as an
        array, structured array, dict of columns or list of tuples.

    Raises
    ------
    InputError
        Unknown command, missing/unknown field, or a value outside its range.
    """
    c = command(cmd)
    if c.kind == E:
        raise InputError(f"{c.name} is an event: only devices send it")
    values, err = _validate(c, fields)
    if err:
        raise InputError(f"{c.name}: {err}", hint=_layout_hint(c.request))
    return _check_size(c, _header(Kind.REQUEST, seq, c, 0, 0) + _pack(c.request, values))


def _layout_hint(layout: Layout) -> str | None:
    parts = [f"{f.name} {f.describe_range()}".strip() for f in layout.fields]
    if layout.block:
        rec = ", ".join(f"{f.name} {f.describe_range()}".strip() for f in layout.block)
        parts.append(f"{layout.block_name}: records of ({rec})")
    return "fields: " + "; ".join(parts) if parts else None


def decode_request(payload: bytes) -> Message:
    """Parse and validate a request (device side).

    Raises
    ------
    RequestError
        With the status the device should answer: BAD_LENGTH (short header or body
        mismatch), BAD_VERSION, UNKNOWN_COMMAND, BAD_VALUE. ``seq`` and ``command_id``
        are set when the header was readable; without them no reply is possible.
    """
    if len(payload) < HEADER_SIZE:
        raise RequestError(Status.BAD_LENGTH, f"{len(payload)}-byte message has no header")
    h = peek_header(payload)
    ids = {"seq": h.seq, "command_id": h.command_id}
    if h.kind != Kind.REQUEST:
        raise RequestError(Status.BAD_LENGTH, f"message kind {h.kind} is not a request",
                           **ids)
    # identify keeps its layout in every version, so any host can learn the version.
    if h.version != PROTOCOL_MAJOR and h.command_id != COMMANDS["identify"].id:
        raise RequestError(Status.BAD_VERSION, f"device speaks protocol {PROTOCOL_MAJOR}, "
                           f"request is version {h.version}", **ids)
    c = BY_ID.get(h.command_id)
    if c is None or c.kind == E:
        raise RequestError(Status.UNKNOWN_COMMAND, f"command id 0x{h.command_id:02x}", **ids)
    try:
        raw = _unpack(c.request, payload[HEADER_SIZE:])
    except ValueError as exc:
        raise RequestError(Status.BAD_LENGTH, f"{c.name}: {exc}", **ids) from None
    values, err = _validate(c, raw)
    if err:
        raise RequestError(Status.BAD_VALUE, f"{c.name}: {err}", **ids)
    values = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in values.items()}
    return Message(Kind.REQUEST, c, h.seq, Status.OK, 0, values, version=h.version)


def _encode_body(c: Command, fields: Mapping[str, Any]) -> bytes:
    layout = c.reply
    names = layout.names
    missing = [n for n in names if n not in fields]
    extra = [n for n in fields if n not in names]
    if missing or extra:
        raise InputError(f"{c.name} reply: missing {missing}, unknown {extra}")
    values: dict[str, Any] = {}
    for f in layout.fields:
        v, err = _check_value(Field(f.name, f.type), fields[f.name])  # no range on replies
        if err:
            raise InputError(f"{c.name} reply: {f.name}: {err}")
        values[f.name] = v
    if layout.block:
        arr, err = _to_block(layout, fields[layout.block_name])
        if err:
            raise InputError(f"{c.name} reply: {layout.block_name}: {err}")
        values[layout.block_name] = arr
    return _pack(layout, values)


def encode_reply(cmd: str | int | Command, seq: int, clock_ns: int,
                 status: Status | int = Status.OK, detail: str = "", **fields: Any) -> bytes:
    """Build a reply message (device side).

    With ``status`` OK the body is the command's reply layout from ``**fields``; with an
    error status the body is ``detail`` (UTF-8, truncated to 255 bytes) and no fields.
    ``clock_ns`` is the device clock at the time of the reply.
    """
    c = command(cmd)
    head = _header(Kind.REPLY, seq, c, status, clock_ns)
    if status != Status.OK:
        if fields:
            raise InputError(f"{c.name}: an error reply carries only a detail text")
        return head + detail.encode("utf-8")[:MAX_DETAIL]
    return _check_size(c, head + _encode_body(c, fields))


def encode_error(command_id: int, seq: int, clock_ns: int, status: Status | int,
                 detail: str = "") -> bytes:
    """Error reply for a request whose command id may be unknown (device side)."""
    head = HEADER.pack(PROTOCOL_MAJOR, Kind.REPLY, seq, command_id, int(status), 0,
                       int(clock_ns))
    return head + detail.encode("utf-8")[:MAX_DETAIL]


def encode_event(cmd: str | int | Command, seq: int, clock_ns: int,
                 status: Status | int = Status.OK, **fields: Any) -> bytes:
    """Build an event message (device side), e.g. ``op_done``; ``seq`` echoes the request
    that started the operation, ``status`` says how it ended."""
    c = command(cmd)
    if c.kind != E:
        raise InputError(f"{c.name} is not an event")
    return _check_size(c, _header(Kind.EVENT, seq, c, status, clock_ns) + _encode_body(c, fields))


def decode_reply(payload: bytes) -> Message:
    """Parse a reply or event (host side).

    Returns
    -------
    Message
        ``kind`` REPLY or EVENT; for an error reply ``status`` is the code (a
        :class:`Status`, or an int this labctl does not know), ``detail`` the text and
        ``fields`` empty. Nothing is raised for an error status: see :func:`check`.

    Raises
    ------
    ProtocolError
        Short header, a request (or unknown kind), another major version, an unknown
        command id, or a body that does not match the layout.
    """
    h = peek_header(payload)
    if h.kind not in (Kind.REPLY, Kind.EVENT):
        raise ProtocolError(f"expected a reply or event, got message kind {h.kind}")
    c = BY_ID.get(h.command_id)
    if c is None:
        raise ProtocolError(f"reply for unknown command id 0x{h.command_id:02x}")
    kind = Kind(h.kind)
    if (kind == Kind.EVENT) != (c.kind == E):
        raise ProtocolError(f"{c.name} arrived as message kind {kind.name}")
    status = as_status(h.status)
    body = payload[HEADER_SIZE:]
    if kind == Kind.REPLY and status != Status.OK:
        return Message(kind, c, h.seq, status, h.clock_ns, {},
                       body.decode("utf-8", "replace"), h.version)
    if h.version != PROTOCOL_MAJOR and c.name != "identify":
        raise ProtocolError(f"{c.name} reply in protocol version {h.version}; labctl "
                            f"speaks version {PROTOCOL_MAJOR}",
                            hint="update labctl or the device firmware")
    try:
        fields = _unpack(c.reply, body)
    except ValueError as exc:
        raise ProtocolError(f"{c.name} reply: {exc}") from None
    return Message(kind, c, h.seq, status, h.clock_ns, fields, "", h.version)


def check(msg: Message, port: str | None = None) -> Message:
    """Return ``msg`` if its status is OK, else raise :class:`DeviceError`."""
    if msg.kind == Kind.REPLY and msg.status != Status.OK:
        raise DeviceError(msg.name, msg.status, msg.detail, port=port)
    return msg


def path_crc(payload: bytes) -> int:
    """CRC-32 of a load_path request body: the ``path_crc`` the device reports.

    A host compares it with ``status.path_crc`` to know which calibration is loaded.
    """
    return zlib.crc32(payload[HEADER_SIZE:]) & 0xFFFFFFFF
