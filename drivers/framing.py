"""Byte-level framing of the bench wire protocol: COBS, a CRC-32 and a 0x00 delimiter.

A frame on the wire is::

    COBS( payload || CRC32(payload) as 4 bytes little-endian ) || 0x00

* COBS (Consistent Overhead Byte Stuffing, Cheshire & Baker 1999) removes every 0x00 from
  the stuffed bytes, so 0x00 appears on the wire only as the frame delimiter. Binary bulk
  blocks (float64 captures, int32 encoder logs) need no escaping by the sender's
  application, the overhead is bounded (at most 1 byte per 254, plus 1), and a receiver
  that loses bytes or sees garbage resynchronises at the very next 0x00.
* The CRC is CRC-32/ISO-HDLC (the zlib / Ethernet polynomial 0x04C11DB7, reflected, init
  and xor-out 0xFFFFFFFF; check value ``crc32(b"123456789") = 0xCBF43926``). It detects
  every burst of up to 32 bits and every 3-bit error in messages up to ~512 MiB (Hamming
  distance 4 up to 91607 bits, i.e. ~11 kB), which CRC-16 cannot promise for the 64 kB
  bulk frames the protocol carries.

Everything here is pure (no I/O): :func:`encode_frame` for senders and the streaming
:class:`FrameDecoder` for receivers; the host transport and the emulator share them.

The COBS work is done by the ``cobs`` package's C implementation (47-162x faster than the
pure-Python one on a 36 kB loop-log frame: benchmarks/framing_bench.py);
:func:`cobs_encode_reference` / :func:`cobs_decode_reference` are the readable
specification, which the tests hold the C path to byte for byte, and which names the
faulty block when a frame does not decode.
"""

from __future__ import annotations

import zlib

from cobs import cobs as _cobs

from labctl.core.errors import HardwareError

DELIMITER = b"\x00"
CRC_SIZE = 4
#: Default largest payload (message bytes before the CRC) a decoder accepts. The protocol
#: layer uses a smaller limit; this one only bounds memory against a runaway stream.
DEFAULT_MAX_PAYLOAD = 1 << 18


class FrameError(HardwareError):
    """A frame failed its COBS decoding, its CRC or its length limit (a link fault).

    Raised by :meth:`FrameDecoder.feed`, it also carries that chunk's good ``payloads`` and
    its ``errors``.
    """

    payloads: list[bytes]
    errors: list[str]


def crc32(data: bytes) -> int:
    """CRC-32/ISO-HDLC of ``data`` (the zlib CRC), as an unsigned 32-bit integer."""
    return zlib.crc32(data) & 0xFFFFFFFF


def cobs_encode(data: bytes) -> bytes:
    """COBS-stuff ``data`` (no 0x00 in the result, no delimiter added): the canonical
    encoding of :func:`cobs_encode_reference`, computed in C."""
    return bytes(_cobs.encode(bytes(data)))


def cobs_decode(data: bytes) -> bytes:
    """Undo :func:`cobs_encode` (in C). Raises :class:`FrameError` on an invalid stuffed
    block, with the reference decoder's account of where."""
    try:
        return bytes(_cobs.decode(bytes(data)))
    except _cobs.DecodeError:
        cobs_decode_reference(data)      # raises FrameError naming the block
        raise FrameError("COBS: invalid stuffed block") from None


def cobs_encode_reference(data: bytes) -> bytes:
    """COBS-stuff ``data``; the result contains no 0x00 byte (no delimiter is added).

    The output is the canonical encoding: a trailing run of exactly 254 non-zero bytes is
    not followed by an empty ``0x01`` block.
    """
    out = bytearray()
    segments = bytes(data).split(b"\x00")
    last = len(segments) - 1
    for i, seg in enumerate(segments):
        # Runs longer than 254 bytes go out as 0xFF blocks (254 bytes, no implied zero).
        while len(seg) >= 254:
            out.append(0xFF)
            out += seg[:254]
            seg = seg[254:]
            if i == last and not seg:
                return bytes(out)
        out.append(len(seg) + 1)
        out += seg
    return bytes(out)


def cobs_decode_reference(data: bytes) -> bytes:
    """Undo :func:`cobs_encode_reference`. Raises :class:`FrameError` on an invalid stuffed
    block."""
    out = bytearray()
    n = len(data)
    i = 0
    while i < n:
        code = data[i]
        if code == 0:
            raise FrameError(f"COBS: 0x00 inside a frame at byte {i}")
        end = i + code
        if end > n:
            raise FrameError(
                f"COBS: block at byte {i} announces {code - 1} bytes, only {n - i - 1} remain")
        block = data[i + 1:end]
        if 0 in block:
            raise FrameError(f"COBS: 0x00 inside a frame near byte {i}")
        out += block
        i = end
        # A block shorter than 254 bytes stands for "data, then a zero" except at the end.
        if code < 0xFF and i < n:
            out.append(0)
    return bytes(out)


def encode_frame(payload: bytes) -> bytes:
    """Frame ``payload`` for the wire: ``COBS(payload + CRC32 LE) + b"\\x00"``.

    Parameters
    ----------
    payload : bytes
        The message (any bytes, 0x00 included, any length).

    Returns
    -------
    bytes
        The frame, ending with its 0x00 delimiter.
    """
    payload = bytes(payload)
    return cobs_encode(payload + crc32(payload).to_bytes(CRC_SIZE, "little")) + DELIMITER


def decode_frame(frame: bytes) -> bytes:
    """Check and unwrap one frame (with or without its trailing 0x00) into its payload.

    Raises
    ------
    FrameError
        On an empty frame, invalid COBS, a frame shorter than its CRC or a CRC mismatch.
    """
    body = frame[:-1] if frame.endswith(DELIMITER) else frame
    if not body:
        raise FrameError("empty frame")
    raw = cobs_decode(body)
    if len(raw) < CRC_SIZE:
        raise FrameError(f"frame too short for its CRC ({len(raw)} bytes after COBS)")
    payload, tail = raw[:-CRC_SIZE], raw[-CRC_SIZE:]
    want = int.from_bytes(tail, "little")
    got = crc32(payload)
    if got != want:
        raise FrameError(
            f"CRC mismatch on a {len(payload)}-byte frame (sent {want:08x}, computed {got:08x})")
    return payload


class FrameDecoder:
    """Streaming frame decoder: feed it bytes as they arrive, get whole checked payloads.

    Bad frames (invalid COBS, CRC mismatch, too short, too long) are dropped and counted;
    decoding resumes after the next 0x00, so one corrupt frame never costs the next one.
    Empty frames (two delimiters in a row) are ignored silently: senders may emit a lone
    0x00 to terminate any partial frame left in the receiver.

    Parameters
    ----------
    max_payload : int
        Largest payload accepted. Longer frames are dropped as errors, and a stream that
        runs this far without a delimiter is discarded up to the next 0x00, so memory
        stays bounded whatever arrives.
    raise_errors : bool
        If true, :meth:`feed` raises :class:`FrameError` after processing the whole chunk
        when it contained a bad frame; the good payloads of that chunk are on the
        exception's ``payloads`` attribute, so none are lost.

    Attributes
    ----------
    good_frames, bad_frames : int
        Counters since creation (or :meth:`reset`).
    last_error : str or None
        Message of the most recent bad frame.
    """

    def __init__(self, max_payload: int = DEFAULT_MAX_PAYLOAD, *, raise_errors: bool = False
                 ) -> None:
        if max_payload < 0:
            raise ValueError("max_payload must be >= 0")
        self.max_payload = int(max_payload)
        # COBS adds 1 byte per 254 plus one; the CRC adds 4.
        raw = self.max_payload + CRC_SIZE
        self._max_encoded = raw + raw // 254 + 1
        self.raise_errors = raise_errors
        self.reset()

    def reset(self) -> None:
        """Forget any partial frame and zero the counters."""
        self._buf = bytearray()
        self._scanned = 0          # bytes of _buf already known to hold no delimiter
        self._discarding = False   # inside an over-long frame: drop until the next 0x00
        self.good_frames = 0
        self.bad_frames = 0
        self.last_error: str | None = None

    @property
    def pending(self) -> int:
        """Bytes held of an incomplete frame."""
        return len(self._buf)

    def _bad(self, message: str, errors: list[str]) -> None:
        self.bad_frames += 1
        self.last_error = message
        errors.append(message)

    def feed(self, data: bytes) -> list[bytes]:
        """Add received bytes; return the payloads of the frames they completed, in order.

        Raises
        ------
        FrameError
            Only with ``raise_errors=True``, after the whole chunk has been processed.
        """
        payloads: list[bytes] = []
        errors: list[str] = []
        buf = self._buf
        buf += data
        start = 0
        while True:
            end = buf.find(0, self._scanned)
            if end < 0:
                self._scanned = len(buf)
                break
            chunk = bytes(buf[start:end]) if not self._discarding else b""
            skipped = self._discarding
            self._discarding = False
            start = end + 1
            self._scanned = start
            if skipped or not chunk:
                continue
            if len(chunk) > self._max_encoded:
                self._bad(f"frame of {len(chunk)} bytes exceeds the limit", errors)
                continue
            try:
                payload = decode_frame(chunk)
            except FrameError as exc:
                self._bad(exc.message, errors)
                continue
            if len(payload) > self.max_payload:
                self._bad(f"payload of {len(payload)} bytes exceeds {self.max_payload}", errors)
                continue
            self.good_frames += 1
            payloads.append(payload)
        del buf[:start]
        self._scanned -= start
        if len(buf) > self._max_encoded:
            # No delimiter within the longest legal frame: this is not a frame. Drop it now
            # (bounded memory) and skip whatever follows until the next delimiter.
            if not self._discarding:
                self._bad(f"{len(buf)} bytes without a frame delimiter; discarding", errors)
            self._discarding = True
            buf.clear()
            self._scanned = 0
        if errors and self.raise_errors:
            failure = FrameError(f"{len(errors)} bad frame(s): {errors[-1]}")
            failure.payloads = payloads
            failure.errors = errors
            raise failure
        return payloads
