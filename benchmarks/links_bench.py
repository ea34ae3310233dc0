"""sweep and step-test through a noisy link: byte errors in both directions.

Run: .venv/bin/python benchmarks/links_bench.py [N]   (N runs per rate, default 3; writes its
section of docs/benchmarks.md; about 10 min for N = 3)

Each run is the CLI on an emulated bench file whose [emulator.faults] flip each byte with
probability p, host to device (`corrupt_request_rate`) and device to host (`corrupt_rate`):
`labctl sweep --nominal --points 5` and `labctl step-test --hold 1 --kp 3` (a line
calibration planted in the bench state). "No wrong value": every stored sweep speed and
step-test log is compared with a clean run of the same bench (same seed): a byte error that
got through would show as a value far off; the spread of clean runs is the yardstick.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).parent))
from _report import write_section  # noqa: E402

from labctl.core.benchstate import BenchState  # noqa: E402
from labctl.core.config import BUILTIN_BENCH, load_bench_file  # noqa: E402
from labctl.core.store.reader import open_run  # noqa: E402
from labctl.core.wavemap import EQ27  # noqa: E402

RATES = (0.0, 1e-3, 1e-2)
SWEEP = ["sweep", "--nominal", "--points", "5", "--json"]
STEP = ["step-test", "--hold", "1", "--kp", "3", "--max-error-counts", "100000",
        "--max-overshoot-pct", "1000", "--json"]


def bench_file(work: Path, rate: float) -> Path:
    text = BUILTIN_BENCH.read_text()
    f = work / "bench.toml"
    f.write_text(text + f"\n[emulator.faults]\ncorrupt_rate = {rate!r}\n"
                 f"corrupt_request_rate = {rate!r}\n")
    return f


def run(args: list[str], toml: Path, out: Path) -> tuple[int, float, dict | None]:
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "labctl", *args, "--bench", str(toml), "--out",
                        str(out)], capture_output=True, text=True, timeout=900,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    dt = time.monotonic() - t0
    try:
        return r.returncode, dt, json.loads(r.stdout) if r.stdout.strip() else None
    except ValueError:
        return r.returncode, dt, None


def values(kind: str, summary: dict | None) -> np.ndarray | None:
    if not summary or "run_file" not in summary:
        return None
    rec = open_run(summary["run_file"])
    if kind == "sweep":
        return np.asarray(rec.data("points")["speed"], float)
    return np.asarray(rec.data("loop_log")["position"], float)


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 3
    rows = []
    clean: dict[str, np.ndarray] = {}
    for rate in RATES:
        for kind, args in (("sweep", SWEEP), ("step-test", STEP)):
            codes, times, devs = [], [], []
            for _ in range(n):
                with tempfile.TemporaryDirectory() as d:
                    work = Path(d)
                    toml, out = bench_file(work, rate), work / "runs"
                    bench_id = load_bench_file(toml).emulator.bench_id   # with its faults
                    BenchState(out, bench_id).set(
                        "calibration", {"line": {"s2": EQ27.s2, "c2": EQ27.c2,
                                                 "s3": EQ27.s3, "c3": EQ27.c3}},
                        source=work / "nominal.h5")
                    code, dt, summary = run(args, toml, out)
                    v = values(kind, summary)
                codes.append(code)
                times.append(dt)
                if v is not None:
                    if rate == 0.0 and kind not in clean:
                        clean[kind] = v
                    ref = clean.get(kind)
                    if ref is not None and len(ref) == len(v):
                        scale = float(np.max(np.abs(ref))) or 1.0
                        devs.append(float(np.max(np.abs(v - ref))) / scale)
                print(f"p={rate:g} {kind}: exit {code} in {dt:.1f} s", flush=True)
            dev = f"{max(devs):.2g}" if devs else "-"
            rows.append(f"| {rate:g} | {kind} | {', '.join(map(str, codes))} | "
                        f"{np.median(times):.1f} | {dev} |")
    body = (
        "## Links: sweep and step-test with byte errors in both directions\n\n"
        f"Command: `.venv/bin/python benchmarks/links_bench.py {n}`. The built-in emulated "
        "bench with `[emulator.faults] corrupt_rate = corrupt_request_rate = p` (each byte "
        "flipped with probability p, both ways); `labctl sweep --nominal --points 5` and "
        "`labctl step-test --hold 1 --kp 3` (a line calibration planted). Deviation: the "
        "largest difference of a stored value (sweep speeds, step-test positions) from the "
        "first clean run, relative to its largest value; clean runs differ by the idle time "
        "that passes at the wall-clock rate, so that spread is the yardstick, and a byte "
        "error that got through would be far beyond it.\n\n"
        "| p | command | exit codes | median time (s) | max deviation |\n"
        "|---|---|---|---|---|\n" + "\n".join(rows) + "\n\n"
        "Time on a noisy line goes mostly to lost requests: the device drops a request "
        "with a byte error and the host waits its 1 s timeout before sending it again.\n")
    write_section("links", body)
    print(body)


if __name__ == "__main__":
    main()
