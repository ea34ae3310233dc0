"""Protocol messages: exact bytes, recorded replies, validation, the table, fuzzing."""

from __future__ import annotations

import math
import re
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import codec as C
from drivers import protocol as P
from drivers.framing import encode_frame
from labctl.core.errors import HardwareError, InputError

DOC = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"


def hdr(kind: int, seq: int, cmd: int, status: int = 0, clock: int = 0, ver: int = 1) -> bytes:
    """The 16-byte header, written out from the spec (independent of the code under test)."""
    return (bytes([ver, kind]) + seq.to_bytes(2, "little") + bytes([cmd, status, 0, 0])
            + clock.to_bytes(8, "little"))


def f8(x: float) -> bytes:
    return struct.pack("<d", x)


# ------------------------------------------------------------------ exact request bytes

def test_set_frequency_exact_bytes() -> None:
    msg = C.encode_request("set_frequency", 1, freq_hz=28000.0)
    # 28000.0 = 0x40DB580000000000
    assert msg == bytes.fromhex("01 01 0100 10 00 0000 0000000000000000 000000000058db40")
    # the frame on the wire: COBS(message + CRC-32 LE) + 0x00; CRC = 0x38c6a87a
    assert encode_frame(msg) == bytes.fromhex(
        "04 010101 02 10" + " 01" * 15 + " 08 58db40 7aa8c638 00")


def test_set_drive_exact_bytes() -> None:
    msg = C.encode_request("set_drive", 0x1234, ramp_s=0.5,
                           channels=[(1.0, 0.0), (0.8, math.pi)])
    want = (hdr(1, 0x1234, 0x11) + f8(0.5) + (2).to_bytes(4, "little")
            + f8(1.0) + f8(0.0) + f8(0.8) + f8(math.pi))
    assert msg == want
    # same message from columns or a structured array
    cols = {"amplitude": np.array([1.0, 0.8]), "phase_rad": np.array([0.0, math.pi])}
    assert C.encode_request("set_drive", 0x1234, ramp_s=0.5, channels=cols) == want
    rec = np.zeros(2, [("phase_rad", "f8"), ("amplitude", "f8")])   # other field order
    rec["amplitude"], rec["phase_rad"] = [1.0, 0.8], [0.0, math.pi]
    assert C.encode_request("set_drive", 0x1234, ramp_s=0.5, channels=rec) == want


def test_requests_without_fields_and_bools() -> None:
    assert C.encode_request("identify", 7) == hdr(1, 7, 0x01)
    assert C.encode_request("output_enable", 8, enable=True) == hdr(1, 8, 0x12) + b"\x01"
    assert C.encode_request("capture_sensors", 9, n_periods=1000, repeats=4) == (
        hdr(1, 9, 0x30) + (1000).to_bytes(4, "little") + (4).to_bytes(4, "little"))


def test_run_loop_reference_block_bytes() -> None:
    msg = C.encode_request("run_loop", 3, duration_s=2.0, log_every=1, relative=True,
                           reference=[(0.0, 0), (0.5, -4096)])
    want = (hdr(1, 3, 0x21) + f8(2.0) + (1).to_bytes(2, "little") + b"\x01"
            + (2).to_bytes(4, "little")
            + f8(0.0) + (0).to_bytes(4, "little", signed=True)
            + f8(0.5) + (-4096).to_bytes(4, "little", signed=True))
    assert msg == want


# ------------------------------------------------------------------ recorded replies

IDENTIFY_REPLY = (hdr(2, 5, 0x01, 0, 123_456_789_000)
                  + b"labctl-emu".ljust(16, b"\0") + b"EMU-0001".ljust(16, b"\0")
                  + b"0.1.0".ljust(16, b"\0") + bytes([1, 0])
                  + (0x1F).to_bytes(4, "little") + bytes([3, 3])
                  + (16384).to_bytes(4, "little"))


def test_decode_recorded_identify() -> None:
    r = C.decode_reply(IDENTIFY_REPLY)
    assert r.kind == P.Kind.REPLY and r.name == "identify" and r.seq == 5 and r.ok
    assert r.clock_s == pytest.approx(123.456789)
    assert r["model"] == "labctl-emu" and r["serial"] == "EMU-0001"
    assert (r["proto_major"], r["proto_minor"]) == (1, 0)
    assert r["capabilities"] & P.CAP_AMPLIFIER
    assert (r["n_channels"], r["n_sensors"], r["encoder_cpr"]) == (3, 3, 16384)
    # the device side produces exactly the recorded bytes
    assert C.encode_reply("identify", 5, 123_456_789_000, **r.fields) == IDENTIFY_REPLY


def test_decode_recorded_sensor_block() -> None:
    xs = [1e-6 + 2e-6j, -3.5e-7 + 0j, 0 - 1j]
    body = ((7).to_bytes(2, "little") + (0).to_bytes(4, "little") + (3).to_bytes(4, "little")
            + bytes([3]) + (1000).to_bytes(4, "little") + f8(28000.0)
            + (3).to_bytes(4, "little") + b"".join(f8(x.real) + f8(x.imag) for x in xs))
    r = C.decode_reply(hdr(2, 40, 0x40, 0, 10) + body)
    assert r["x"].dtype == np.complex128
    np.testing.assert_array_equal(r["x"], xs)
    assert (r["op_id"], r["total"], r["n_sensors"], r["freq_hz"]) == (7, 3, 3, 28000.0)


def test_decode_recorded_loop_log_and_event() -> None:
    rec = ((1_000_000).to_bytes(8, "little") + (5).to_bytes(4, "little", signed=True)
           + (-2).to_bytes(4, "little", signed=True) + f8(0.25))
    body = (2).to_bytes(2, "little") + (0).to_bytes(4, "little") + (1).to_bytes(4, "little")
    r = C.decode_reply(hdr(2, 41, 0x42) + body + (1).to_bytes(4, "little") + rec)
    log = r["records"]
    assert log.dtype.itemsize == 24
    assert (int(log["t_ns"][0]), int(log["ref_counts"][0]), int(log["counts"][0]),
            float(log["u"][0])) == (1_000_000, 5, -2, 0.25)
    ev = C.decode_reply(hdr(3, 9, 0x70, P.Status.ENCODER_LOST, 99)
                        + (2).to_bytes(2, "little") + bytes([0x21])
                        + (17).to_bytes(4, "little") + (50).to_bytes(8, "little"))
    assert ev.kind == P.Kind.EVENT and ev.status == P.Status.ENCODER_LOST
    assert ev["op_cmd"] == P.COMMANDS["run_loop"].id and ev["records"] == 17


def test_error_replies() -> None:
    raw = hdr(2, 3, 0x14, P.Status.NOT_READY, 5) + b"no control path loaded"
    r = C.decode_reply(raw)
    assert r.status == P.Status.NOT_READY and r.detail == "no control path loaded"
    assert not r.ok and r.fields == {}
    with pytest.raises(P.DeviceError, match="NOT_READY.*no control path") as info:
        C.check(r, port="socket://x:1")
    assert isinstance(info.value, HardwareError) and "socket://x:1" in str(info.value)
    assert C.encode_reply("set_u", 3, 5, P.Status.NOT_READY, "no control path loaded") == raw
    # a code this labctl does not know stays an int
    r = C.decode_reply(hdr(2, 3, 0x14, 200))
    assert r.status == 200 and "code 200" in str(P.DeviceError("set_u", r.status))
    # error text is truncated to 255 bytes
    assert len(C.encode_reply("set_u", 1, 0, P.Status.INTERNAL, "x" * 999)) == 16 + 255


def test_decode_reply_rejects_malformed() -> None:
    good = C.encode_reply("get_position", 1, 0, counts=-5, encoder_ok=True)
    assert C.decode_reply(good)["counts"] == -5
    cases = {
        "shorter than": good[:10],
        "kind 1": C.encode_request("get_position", 1),
        "unknown command": hdr(2, 1, 0x7E),
        "layout needs": good[:-1],
        "version 2": hdr(2, 1, 0x23, ver=2) + good[16:],
        "as message kind": hdr(3, 1, 0x23) + good[16:],
    }
    for text, raw in cases.items():
        with pytest.raises(P.ProtocolError, match=text):
            C.decode_reply(raw)
    ok = C.encode_reply("read_encoder_log", 1, 0, op_id=1, offset=0, total=2,
                        records=[(1, 2), (3, 4)])
    with pytest.raises(P.ProtocolError, match="block announces 2 records"):
        C.decode_reply(ok[:-1])
    # identify is readable whatever the major version
    assert C.decode_reply(bytes([9]) + IDENTIFY_REPLY[1:]).version == 9


# ------------------------------------------------------------------ validation

@pytest.mark.parametrize(("cmd", "fields", "text"), [
    ("set_frequency", {"freq_hz": 10.0}, r"freq_hz: 10 outside \[1000, 100000\]"),
    ("set_frequency", {"freq_hz": float("nan")}, "not finite"),
    ("set_frequency", {"freq_hz": "fast"}, "expected a number"),
    ("set_frequency", {}, "missing freq_hz"),
    ("set_frequency", {"freq_hz": 28e3, "f": 1}, "unknown f"),
    ("output_enable", {"enable": 2}, "expected a boolean"),
    ("capture_sensors", {"n_periods": 0, "repeats": 1}, "n_periods: 0 outside"),
    ("capture_sensors", {"n_periods": 1.5, "repeats": 1}, "expected an integer"),
    ("set_drive", {"ramp_s": 0, "channels": [(1.2, 0.0)]}, "record 0 amplitude = 1.2"),
    ("set_drive", {"ramp_s": 0, "channels": [(1, 0)] * 17}, "1..16 records"),
    ("set_drive", {"ramp_s": 0, "channels": {"amplitude": [1]}}, "missing column"),
    ("set_drive", {"ramp_s": 0, "channels": [(1.0, float("inf"))]}, "not finite"),
    ("modulate", {"u0": 0.5, "amp_u": 0.6, "freq_hz": 1, "closed_loop": False,
                  "duration_s": 1, "log_every": 1}, r"\|u0\| \+ amp_u = 1.1 exceeds 1"),
    ("configure_loop", {"rate_hz": 1000, "kp": 1, "ki": 0, "kd": 0, "d_filter_hz": 600,
                        "antiwindup": 1, "kaw": 0, "u_min": -1, "u_max": 1, "deadzone": 0,
                        "dz_band": 0.01, "kff_v": 0, "u_bias": 0}, "Nyquist"),
    ("configure_loop", {"rate_hz": 1000, "kp": 1, "ki": 0, "kd": 0, "d_filter_hz": 100,
                        "antiwindup": 3, "kaw": 0, "u_min": -1, "u_max": 1, "deadzone": 0,
                        "dz_band": 0.01, "kff_v": 0, "u_bias": 0}, r"antiwindup: 3 not in"),
    ("run_loop", {"duration_s": 1, "log_every": 1, "relative": True,
                  "reference": [(0.1, 5)]}, "start at t_s = 0"),
    ("run_loop", {"duration_s": 1, "log_every": 1, "relative": True,
                  "reference": [(0.0, 5), (0.5, 1), (0.4, 2)]}, "non-decreasing"),
    ("run_loop", {"duration_s": 1, "log_every": 1, "relative": True,
                  "reference": [(0.0, 5), (2.0, 1)]}, "past duration_s"),
    ("capture_encoder", {"rate_hz": 100000, "duration_s": 100}, "exceeds the log memory"),
    ("load_path", {"u_min": -1, "u_max": 1, "n_points": 2, "n_channels": 3,
                   "points": [(1, 0)] * 5}, "points has 5 records; n_points \\* n_channels = 6"),
    ("load_path", {"u_min": 1, "u_max": -1, "n_points": 2, "n_channels": 1,
                   "points": [(1, 0)] * 2}, "u_min .* below u_max"),
])
def test_invalid_requests_name_command_and_field(cmd: str, fields: dict, text: str) -> None:
    with pytest.raises(InputError, match=text) as info:
        C.encode_request(cmd, 1, **fields)
    assert str(info.value).startswith(cmd)


def test_unknown_command_and_oversize() -> None:
    with pytest.raises(InputError, match="unknown protocol command 'warp'"):
        C.encode_request("warp", 1)
    with pytest.raises(InputError, match="only devices send"):
        C.encode_request("op_done", 1)
    n = P.max_records("read_loop_log")
    fields = {"op_id": 1, "offset": 0, "total": n}
    recs = np.zeros(n, P.COMMANDS["read_loop_log"].reply.dtype)
    assert len(C.encode_reply("read_loop_log", 1, 0, records=recs, **fields)) <= P.MAX_MESSAGE
    with pytest.raises(InputError, match="exceeds the protocol limit"):
        C.encode_reply("read_loop_log", 1, 0, records=np.zeros(n + 1, recs.dtype), **fields)


def test_device_side_decode_errors_carry_status_and_seq() -> None:
    req = C.encode_request("set_frequency", 77, freq_hz=28e3)
    assert C.decode_request(req)["freq_hz"] == 28e3
    cases = [
        (req[:-1], P.Status.BAD_LENGTH),
        (req + b"\x00", P.Status.BAD_LENGTH),
        (bytes([2]) + req[1:], P.Status.BAD_VERSION),
        (req[:4] + b"\x7e" + req[5:], P.Status.UNKNOWN_COMMAND),
        (req[:4] + b"\x70" + req[5:], P.Status.UNKNOWN_COMMAND),       # op_done is an event
        (req[:16] + f8(5.0), P.Status.BAD_VALUE),
        (req[:1] + b"\x02" + req[2:], P.Status.BAD_LENGTH),            # a reply, not a request
    ]
    for raw, status in cases:
        with pytest.raises(P.RequestError) as info:
            C.decode_request(raw)
        assert info.value.status == status and info.value.seq == 77
    with pytest.raises(P.RequestError) as info:
        C.decode_request(b"\x01\x01")
    assert info.value.seq is None
    # identify is answered even across major versions
    assert C.decode_request(bytes([7]) + C.encode_request("identify", 3)[1:]).version == 7
    err = C.encode_error(0x7E, 77, 5, P.Status.UNKNOWN_COMMAND, "command id 0x7e")
    assert err == hdr(2, 77, 0x7E, 1, 5) + b"command id 0x7e"


# ------------------------------------------------------------------ the table

def _sample(f: P.Field, rng: np.random.Generator) -> object:
    if f.type.startswith("s"):
        return "x" * rng.integers(0, int(f.type[1:]) + 1)
    if f.type == "bool":
        return bool(rng.integers(0, 2))
    if f.choices is not None:
        return int(rng.choice(f.choices))
    if f.type == "c16":
        return complex(rng.normal(), rng.normal())
    if f.is_float:
        lo, hi = (f.lo, f.hi) if f.lo is not None else (-1e3, 1e3)
        return float(rng.uniform(lo, hi)) if f.lo is None else float(lo + (hi - lo) / 3)
    info = np.iinfo(np.dtype(f.dtype))
    lo, hi = (f.lo, f.hi) if f.lo is not None else (info.min, info.max)
    return int(rng.integers(int(lo), min(int(hi), 2**62) + 1 if hi > 0 else int(hi) + 1))


VALID = {
    "set_drive": {"ramp_s": 0.1, "channels": [(1.0, 0.0), (0.8, 2.1), (0.6, 4.2)]},
    "load_path": {"u_min": -1.0, "u_max": 1.0, "n_points": 3, "n_channels": 2,
                  "points": [(0.5, 0.1 * i) for i in range(6)]},
    "modulate": {"u0": 0.1, "amp_u": 0.2, "freq_hz": 3.7, "closed_loop": True,
                 "duration_s": 5.0, "log_every": 1},
    "configure_loop": {"rate_hz": 1000.0, "kp": 2.0, "ki": 0.5, "kd": 0.01,
                       "d_filter_hz": 100.0, "antiwindup": 2, "kaw": 10.0, "u_min": -1.0,
                       "u_max": 1.0, "deadzone": 0.05, "dz_band": 0.01, "kff_v": 0.0,
                       "u_bias": 0.0},
    "run_loop": {"duration_s": 3.0, "log_every": 2, "relative": False,
                 "reference": [(0.0, 0), (1.0, 1000), (1.0, 2000)]},
    "capture_encoder": {"rate_hz": 1000.0, "duration_s": 2.0},
    "configure_tracking": {"enable": True, "ref_hz": 28035.0, "range_hz": 50.0,
                           "slew_hz_per_s": 5.0, "kp": 4.0, "ki": 4.0, "n_periods": 128,
                           "min_ratio": 0.5, "hbw1_hz": 20.0, "hbw2_hz": 20.1,
                           "detune1": 0.5, "detune2": -0.5,
                           "coefs": [(1.0, 2.0, 3e-6, -1e-6), (0.0, 0.5, 1e-6, 0.0),
                                     (-1.0, 0.0, 0.0, 2e-6), (0.1, 0.0, 1e-7, 0.0),
                                     (0.2, -1.0, -1e-6, 0.0), (0.0, 0.0, 0.0, 0.0)]},
}


@pytest.mark.parametrize("cmd", [c for c in P.COMMANDS.values() if c.kind != P.E],
                         ids=lambda c: c.name)
def test_every_command_round_trips(cmd: P.Command) -> None:
    rng = np.random.default_rng(cmd.id)
    fields = VALID.get(cmd.name) or {f.name: _sample(f, rng) for f in cmd.request.fields}
    req = C.decode_request(C.encode_request(cmd.name, 321, **fields))
    assert req.command is cmd and req.seq == 321
    for k, v in fields.items():
        got = req[k]
        if isinstance(got, np.ndarray):
            want = np.array([tuple(r) for r in v], dtype=got.dtype)
            assert np.array_equal(got, want)
        else:
            assert got == v
    out = {f.name: _sample(f, rng) for f in cmd.reply.fields}
    if cmd.reply.block:
        n = 5
        blk = np.zeros(n, cmd.reply.dtype)
        for f in cmd.reply.block:
            blk[f.name] = [_sample(f, rng) for _ in range(n)]
        out[cmd.reply.block_name] = blk
    rep = C.decode_reply(C.encode_reply(cmd.name, 321, 2**63 + 5, **out))
    assert rep.clock_ns == 2**63 + 5
    for k, v in out.items():
        if isinstance(v, np.ndarray):
            got = rep[k]
            if len(cmd.reply.block) == 1:
                assert np.array_equal(got, v[cmd.reply.block[0].name])
            else:
                assert np.array_equal(got, v)
        else:
            assert rep[k] == v
    assert P.describe(rep).startswith(f"reply {cmd.name} seq=321")


def test_table_invariants() -> None:
    assert P.HEADER_SIZE == 16
    for c in P.COMMANDS.values():
        assert 0 < c.id < 0x80
        if c.long:
            assert c.reply.names == ("op_id", "duration_s", "records")
            assert not c.idempotent
        for f in c.request.fields + c.request.block:
            # every float request field has a range, so a garbage value can never pass
            assert not f.is_float or f.lo is not None, (c.name, f.name)
    # identify's layout is frozen: any host can identify any device
    assert P.COMMANDS["identify"].id == 0x01
    assert P.COMMANDS["identify"].reply.names[:5] == (
        "model", "serial", "firmware", "proto_major", "proto_minor")


def test_docs_cover_every_command_field_and_status() -> None:
    text = DOC.read_text()
    for c in P.COMMANDS.values():
        assert re.search(rf"`{c.name}`.*0x{c.id:02x}|0x{c.id:02x}.*`{c.name}`", text), c.name
        for f in c.request.fields + c.request.block + c.reply.fields + c.reply.block:
            assert f"`{f.name}`" in text, (c.name, f.name)
    for s in P.Status:
        assert re.search(rf"\| *{int(s)} *\| *`{s.name}`", text), s.name


# ------------------------------------------------------------------ fuzz

@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=200))
def test_fuzz_decoders_raise_only_protocol_errors(raw: bytes) -> None:
    for fn in (C.decode_reply, C.decode_request):
        try:
            fn(raw)
        except P.ProtocolError:
            pass


@settings(max_examples=300, deadline=None)
@given(st.sampled_from([c for c in P.COMMANDS.values() if c.kind != P.E]), st.data())
def test_fuzz_header_of_valid_bodies(cmd: P.Command, data: st.DataObject) -> None:
    # a real body behind a random header: still only ProtocolError
    body = C.encode_request(cmd.name, 1, **VALID.get(cmd.name, {}))[16:] \
        if cmd.name in VALID or not cmd.request.fields else b""
    head = data.draw(st.binary(min_size=16, max_size=16))
    for fn in (C.decode_reply, C.decode_request):
        try:
            fn(head + body)
        except P.ProtocolError:
            pass


@settings(max_examples=200, deadline=None)
@given(st.floats(1000, 100000), st.integers(0, 0xFFFF))
def test_property_set_frequency(freq: float, seq: int) -> None:
    req = C.decode_request(C.encode_request("set_frequency", seq, freq_hz=freq))
    assert req["freq_hz"] == freq and req.seq == seq
