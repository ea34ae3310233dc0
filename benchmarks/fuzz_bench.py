"""Fuzzing the wire: a million frames through the frame decoder, both message parsers and the
emulated device's request handler (issue 14; not part of ``make test``, whose hypothesis
tests run a few hundred examples of the same properties).

Run: .venv/bin/python benchmarks/fuzz_bench.py [N]   (default 10**6; writes its section of
docs/benchmarks.md)

Frames are of three kinds, in equal shares: random bytes; valid request frames with random
bit flips, byte substitutions, insertions or deletions (before or after framing); valid
frames split into random chunks. Judged: nothing but :class:`FrameError` from the decoder,
nothing but ``ProtocolError`` from the parsers, the device answering every decoded payload
with well-formed replies (never an exception), and no line error that the parser takes as a
message (the CRC's job). A line error can pass the framing as an *empty* payload: an inserted
0x00 after a stuffed run of four zero bytes ends a frame whose CRC-32 (of nothing) is 0; the
parser refuses it (no header), and those are counted apart.
"""

from __future__ import annotations

import random
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).parent))
from _report import write_section  # noqa: E402

from drivers import codec as C  # noqa: E402
from drivers import protocol as P  # noqa: E402
from drivers.framing import FrameDecoder, FrameError, encode_frame  # noqa: E402
from labctl.core.config import BUILTIN_BENCH, parse_bench  # noqa: E402

VALID = {
    "identify": {}, "status": {}, "get_position": {}, "abort": {},
    "set_frequency": {"freq_hz": 28035.0},
    "output_enable": {"enable": False},
    "set_watchdog": {"timeout_s": 2.0},
    "set_drive": {"ramp_s": 0.1, "channels": [(0.1, 0.0), (0.1, 2.1), (0.1, 4.2)]},
    "capture_sensors": {"n_periods": 10, "repeats": 1},
}


def valid_requests() -> list[bytes]:
    out = []
    for name, fields in VALID.items():
        try:
            out.append(C.encode_request(name, 7, **fields))
        except P.ProtocolError:
            continue
    return out


def mutate(rng: random.Random, data: bytes) -> bytes:
    b = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        op = rng.random()
        if not b:
            b.append(rng.randrange(256))
        elif op < 0.4:
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
        elif op < 0.7:
            b[rng.randrange(len(b))] = rng.randrange(256)
        elif op < 0.85:
            b.insert(rng.randrange(len(b) + 1), rng.randrange(256))
        else:
            del b[rng.randrange(len(b))]
    return bytes(b)


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 10**6
    rng = random.Random(20261216)
    from sim.fpga_device import Device

    loaded = parse_bench(BUILTIN_BENCH.read_text(), "fuzz.toml")
    spec = loaded.emulator
    device = Device(spec.params, loaded.config.stator, "fuzz", idle="frozen")
    reqs = valid_requests()
    dec = FrameDecoder(P.MAX_MESSAGE)
    counts = {"frames": 0, "payloads": 0, "frame_errors": 0, "protocol_errors": 0,
              "device_replies": 0, "unknown_id_replies": 0, "foreign": 0, "wrong_payload": 0,
              "wrong_refused": 0}
    foreign: list[str] = []
    t0 = time.perf_counter()
    for i in range(n):
        kind = i % 3
        good = reqs[rng.randrange(len(reqs))]
        after = False
        if kind == 0:
            wire = rng.randbytes(rng.randint(1, 80)) + b"\x00"
        elif kind == 1:
            after = rng.random() < 0.5       # corrupted on the line (after framing)
            wire = mutate(rng, encode_frame(good)) if after else encode_frame(mutate(rng, good))
            if not wire.endswith(b"\x00"):
                wire += b"\x00"
        else:
            wire = encode_frame(good)
        counts["frames"] += 1
        try:
            pieces = []
            k = 0
            while k < len(wire):
                step = rng.randint(1, 40)
                pieces.append(wire[k:k + step])
                k += step
            payloads = []
            for p in pieces:
                try:
                    payloads += dec.feed(p)
                except FrameError as exc:
                    payloads += exc.payloads
                    counts["frame_errors"] += 1
        except Exception as exc:  # noqa: BLE001 - counting what must never happen
            counts["foreign"] += 1
            foreign.append(f"decoder: {type(exc).__name__}: {exc}")
            dec = FrameDecoder(P.MAX_MESSAGE)
            continue
        for payload in payloads:
            counts["payloads"] += 1
            wrong = (kind == 2 or after) and payload != good
            try:
                C.decode_request(payload)
                if wrong:
                    counts["wrong_payload"] += 1    # a line error that reads as a message
            except P.ProtocolError:
                counts["protocol_errors"] += 1
                if wrong:
                    # e.g. an inserted 0x00 after a stuffed run of four zero bytes: a frame
                    # of the empty payload, whose CRC-32 is 0; no parser takes it
                    counts["wrong_refused"] += 1
            except Exception as exc:  # noqa: BLE001
                counts["foreign"] += 1
                foreign.append(f"decode_request: {type(exc).__name__}: {exc}")
            try:
                replies = device.handle(payload, wall=0.0)
            except Exception as exc:  # noqa: BLE001
                counts["foreign"] += 1
                foreign.append(f"device: {type(exc).__name__}: {exc}")
                continue
            counts["device_replies"] += len(replies)
            for r in replies:
                try:
                    C.decode_reply(r)
                except P.ProtocolError:
                    # the device's UNKNOWN_COMMAND reply echoes an id the host never sends
                    counts["unknown_id_replies"] += 1
                except Exception as exc:  # noqa: BLE001
                    counts["foreign"] += 1
                    foreign.append(f"decode_reply: {type(exc).__name__}: {exc}")
            if device.op is not None:
                device.handle(C.encode_request("abort", 1), wall=0.0)
    dt = time.perf_counter() - t0
    counts["frame_errors"] += dec.bad_frames
    body = (f"## Fuzzing the wire\n\nCommand: `.venv/bin/python benchmarks/fuzz_bench.py {n}` "
            f"({dt:.0f} s).\n\n| frames | payloads decoded | frame errors | parser "
            "ProtocolErrors | device replies (to unknown ids) | foreign exceptions | line "
            "errors read as a message (refused by the parser) |\n|---|---|---|---|---|---|---|\n"
            f"| {counts['frames']} | {counts['payloads']} | {counts['frame_errors']} | "
            f"{counts['protocol_errors']} | {counts['device_replies']} "
            f"({counts['unknown_id_replies']}) | {counts['foreign']} | "
            f"{counts['wrong_payload']} ({counts['wrong_refused']}) |\n\n"
            "Random bytes, mutated valid frames (bit flips, "
            "substitutions, insertions, deletions before or after framing) and valid frames, "
            "one third each, fed in random chunks to one long-lived decoder; every payload "
            "through `decode_request` and the emulated device (frozen clock).\n")
    if foreign:
        body += "\nForeign exceptions (first 10):\n\n" + "\n".join(f"- {f}" for f in
                                                                    foreign[:10]) + "\n"
    write_section("fuzz", body)
    print(body)
    sys.exit(1 if counts["foreign"] or counts["wrong_payload"] else 0)


if __name__ == "__main__":
    main()
