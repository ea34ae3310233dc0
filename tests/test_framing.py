"""Framing: COBS vectors, CRC-32, exact frames, the streaming decoder, fuzzing."""

from __future__ import annotations

import os

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.framing import (
    FrameDecoder,
    FrameError,
    cobs_decode,
    cobs_decode_reference,
    cobs_encode,
    cobs_encode_reference,
    crc32,
    decode_frame,
    encode_frame,
)
from labctl.core.errors import HardwareError

R1 = bytes(range(1, 255))      # 01..FE, 254 bytes
R2 = bytes(range(1, 256))      # 01..FF, 255 bytes

# Published COBS examples (Cheshire & Baker; the Wikipedia table), without delimiter.
COBS_VECTORS = [
    (b"\x00", b"\x01\x01"),
    (b"\x00\x00", b"\x01\x01\x01"),
    (b"\x00\x11\x00", b"\x01\x02\x11\x01"),
    (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
    (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
    (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
    (R1, b"\xff" + R1),
    (b"\x00" + R1, b"\x01\xff" + R1),
    (R2, b"\xff" + R1 + b"\x02\xff"),
    (R2[1:] + b"\x00", b"\xff" + R2[1:] + b"\x01\x01"),
    (R2[2:] + b"\x00\x01", b"\xfe" + R2[2:] + b"\x02\x01"),
    (b"", b"\x01"),
]


@pytest.mark.parametrize("raw, stuffed", COBS_VECTORS)
def test_reference_codec_vectors(raw: bytes, stuffed: bytes) -> None:
    assert cobs_encode_reference(raw) == stuffed
    assert cobs_decode_reference(stuffed) == raw


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(st.just(b"\x00"), st.binary(min_size=1, max_size=600)), max_size=6))
def test_the_c_codec_is_the_reference_byte_for_byte(parts: list[bytes]) -> None:
    """The ``cobs`` package (C) against our specification: same canonical stuffing (long
    runs and zeros included), same decoding."""
    raw = b"".join(parts)
    stuffed = cobs_encode_reference(raw)
    assert cobs_encode(raw) == stuffed
    assert cobs_decode(stuffed) == raw == cobs_decode_reference(stuffed)


@pytest.mark.parametrize("junk", [b"\x05\x01", b"\x03\x00\x01", b"\xff", b"\x02"])
def test_the_c_decoder_refuses_what_the_reference_refuses(junk: bytes) -> None:
    with pytest.raises(FrameError, match="COBS"):
        cobs_decode_reference(junk)
    with pytest.raises(FrameError, match="COBS"):
        cobs_decode(junk)


def test_crc32_check_value() -> None:
    # CRC-32/ISO-HDLC catalogue check value
    assert crc32(b"123456789") == 0xCBF43926
    assert crc32(b"") == 0


@pytest.mark.parametrize(("raw", "stuffed"), COBS_VECTORS)
def test_cobs_vectors(raw: bytes, stuffed: bytes) -> None:
    assert cobs_encode(raw) == stuffed
    assert cobs_decode(stuffed) == raw


def test_cobs_accepts_non_canonical_trailing_block() -> None:
    # "FF <254 bytes> 01" is what a naive encoder emits for 254 bytes: same data
    assert cobs_decode(b"\xff" + R1 + b"\x01") == R1


def test_exact_frames() -> None:
    # payload 31..39, CRC 0xCBF43926 little-endian, 13 non-zero bytes -> code 0x0E
    assert encode_frame(b"123456789") == bytes.fromhex("0e 313233343536373839 2639f4cb 00")
    # empty payload: CRC 0 -> four zero bytes -> five 0x01 codes
    assert encode_frame(b"") == bytes.fromhex("01 01 01 01 01 00")
    # a zero in the payload moves into a code byte
    frame = encode_frame(b"\x00\x01")
    body = b"\x00\x01" + crc32(b"\x00\x01").to_bytes(4, "little")
    assert frame == cobs_encode(body) + b"\x00"
    assert 0 not in frame[:-1]


def test_decode_frame_errors_are_frame_errors() -> None:
    good = encode_frame(b"hello")
    assert decode_frame(good) == b"hello"
    bad = bytearray(good)
    bad[3] ^= 0x01
    with pytest.raises(FrameError, match="CRC mismatch"):
        decode_frame(bytes(bad))
    with pytest.raises(FrameError, match="announces"):
        decode_frame(b"\x09\x01\x02")
    with pytest.raises(FrameError, match="too short"):
        decode_frame(b"\x03\x01\x02")
    assert issubclass(FrameError, HardwareError)


def test_decoder_streams_byte_by_byte_and_in_bulk() -> None:
    payloads = [b"a", b"\x00" * 10, os.urandom(300), b""]
    wire = b"".join(encode_frame(p) for p in payloads)
    dec = FrameDecoder()
    out = []
    for i in range(len(wire)):
        out += dec.feed(wire[i:i + 1])
    assert out == payloads
    assert FrameDecoder().feed(wire) == payloads


def test_decoder_resynchronises_and_counts() -> None:
    a, b = encode_frame(b"first"), encode_frame(b"second")
    bad = bytearray(a)
    bad[2] ^= 0x40
    dec = FrameDecoder()
    # garbage, a lone delimiter, a corrupt frame, then good ones
    out = dec.feed(b"\x13\x37garbage" + b"\x00" + bytes(bad) + b"\x00\x00" + a + b)
    assert out == [b"first", b"second"]
    assert dec.bad_frames == 2            # the garbage and the corrupted copy
    assert dec.good_frames == 2
    assert "CRC" in dec.last_error or "COBS" in dec.last_error


def test_decoder_raise_mode_keeps_good_payloads() -> None:
    dec = FrameDecoder(raise_errors=True)
    with pytest.raises(FrameError) as info:
        dec.feed(encode_frame(b"x") + b"\x05\x01\x00" + encode_frame(b"y"))
    assert info.value.payloads == [b"x", b"y"]
    assert dec.feed(encode_frame(b"z")) == [b"z"]


def test_decoder_bounds_memory_on_a_stream_without_delimiters() -> None:
    dec = FrameDecoder(max_payload=100)
    for _ in range(50):
        dec.feed(b"\x01" * 97)          # ~4.8 kB, never a delimiter
        assert dec.pending <= 110
    assert dec.bad_frames == 1
    # the tail of the runaway stream up to the next delimiter is dropped, then we recover
    assert dec.feed(b"\x01\x02\x00" + encode_frame(b"ok")) == [b"ok"]
    big = encode_frame(b"\x01" * 101)
    assert dec.feed(big) == []
    assert dec.bad_frames == 2


def test_64k_blocks_round_trip_and_are_fast() -> None:
    blocks = [bytes(65536), os.urandom(65536), b"\xff" * 65536,
              bytes(range(256)) * 256]
    wire = b"".join(encode_frame(b) for b in blocks)
    # worst-case COBS overhead: 1 byte per 254 plus one, plus CRC and delimiter
    assert len(encode_frame(b"\xff" * 65536)) <= 65536 + 65536 // 254 + 1 + 4 + 1
    # (how fast: benchmarks/framing_bench.py, not a timed unit test)
    dec = FrameDecoder()
    out = []
    for i in range(0, len(wire), 4096):   # serial reads arrive in chunks
        out += dec.feed(wire[i:i + 4096])
    assert out == blocks


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=2000))
def test_round_trip_any_payload(payload: bytes) -> None:
    frame = encode_frame(payload)
    assert frame.endswith(b"\x00") and 0 not in frame[:-1]
    assert decode_frame(frame) == payload
    assert FrameDecoder().feed(frame) == [payload]


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 255), st.integers(60000, 66000))
def test_round_trip_large_blocks_with_zero_runs(fill: int, size: int) -> None:
    payload = bytearray([fill]) * size
    payload[:: 97] = bytes(len(payload[:: 97]))   # sprinkle zeros
    frame = encode_frame(bytes(payload))
    assert FrameDecoder().feed(frame) == [bytes(payload)]


@settings(max_examples=400, deadline=2000)
@given(st.lists(st.binary(max_size=600), max_size=8))
def test_fuzz_decoder_never_hangs_or_raises_foreign_errors(chunks: list[bytes]) -> None:
    for raise_errors in (False, True):
        dec = FrameDecoder(max_payload=256, raise_errors=raise_errors)
        for c in chunks:
            try:
                out = dec.feed(c)
            except FrameError as exc:
                out = exc.payloads
            assert all(isinstance(p, bytes) and len(p) <= 256 for p in out)
            assert dec.pending <= 300


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400), st.binary(min_size=1, max_size=400))
def test_good_frame_after_garbage_is_always_recovered(garbage: bytes, payload: bytes) -> None:
    out = FrameDecoder().feed(garbage + b"\x00" + encode_frame(payload))
    assert out[-1] == payload


@settings(max_examples=400, deadline=None)
@given(st.binary(min_size=1, max_size=300), st.data())
def test_corruption_never_yields_a_wrong_payload(payload: bytes, data: st.DataObject) -> None:
    frame = bytearray(encode_frame(payload))
    i = data.draw(st.integers(0, len(frame) - 1))
    mask = data.draw(st.integers(1, 255))
    frame[i] ^= mask
    dec = FrameDecoder()
    out = dec.feed(bytes(frame) + b"\x00")
    # the corrupted frame is dropped (or, if only the delimiter was hit, survives intact)
    assert all(p == payload for p in out)
    if i < len(frame) - 1:
        assert out == [] and dec.bad_frames >= 1
