"""COBS framing: the ``cobs`` package (C) against our pure-Python specification, side by side.

Run: .venv/bin/python benchmarks/framing_bench.py   (writes its section of docs/benchmarks.md)

The payload is a loop-log chunk as the device sends it (1500 records of t_ns u64,
ref_counts i32, counts i32, u f8: 36 kB), plus a 4 kB control message. Best of 5 repeats.
"""

from __future__ import annotations

import sys
import timeit
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).parent))
from _report import write_section  # noqa: E402

from drivers.framing import (  # noqa: E402
    cobs_decode,
    cobs_decode_reference,
    cobs_encode,
    cobs_encode_reference,
)


def payloads() -> dict[str, bytes]:
    rng = np.random.default_rng(0)
    n = 1500
    rec = np.zeros(n, dtype=[("t", "<u8"), ("r", "<i4"), ("c", "<i4"), ("u", "<f8")])
    rec["t"] = np.arange(n) * 1_000_000
    rec["r"] = 1000
    rec["c"] = 1000 + rng.integers(-3, 3, n)
    rec["u"] = rng.normal(0, 0.05, n)
    return {"loop log, 36 kB": rec.tobytes(), "4 kB message": rng.bytes(4096)}


def best(fn, number: int = 100) -> float:
    return min(timeit.repeat(fn, number=number, repeat=5)) / number


def main() -> None:
    rows = []
    for name, data in payloads().items():
        enc = cobs_encode(data)
        t = {"C enc": best(lambda d=data: cobs_encode(d)),
             "ref enc": best(lambda d=data: cobs_encode_reference(d)),
             "C dec": best(lambda e=enc: cobs_decode(e)),
             "ref dec": best(lambda e=enc: cobs_decode_reference(e))}
        rows.append(f"| {name} | {t['C enc'] * 1e6:.0f} / {t['ref enc'] * 1e6:.0f} us "
                    f"({t['ref enc'] / t['C enc']:.0f}x) | {t['C dec'] * 1e6:.0f} / "
                    f"{t['ref dec'] * 1e6:.0f} us ({t['ref dec'] / t['C dec']:.0f}x) |")
    body = ("## COBS framing\n\nCommand: `.venv/bin/python benchmarks/framing_bench.py` "
            "(best of 5).\n\n| payload | encode: C / reference | decode: C / reference |\n"
            "|---|---|---|\n" + "\n".join(rows) + "\n\nThe wire uses the C codec (the `cobs` "
            "package); the reference is the specification its tests compare it with.\n")
    write_section("framing", body)
    print(body)


if __name__ == "__main__":
    main()
