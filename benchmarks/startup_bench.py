"""How long `labctl --help` takes, against a bare Python start, measured side by side.

Run: .venv/bin/python benchmarks/startup_bench.py   (writes its section of docs/benchmarks.md)
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _report import write_section  # noqa: E402

REPEATS = 15


def timed(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True)
    return time.perf_counter() - t0


def main() -> None:
    exe = Path(sys.executable).parent / "labctl"
    cases = {
        "python -c pass": [sys.executable, "-c", "pass"],
        "python -c 'import numpy'": [sys.executable, "-c", "import numpy"],
        "labctl --help": [str(exe), "--help"],
        "labctl map --help": [str(exe), "map", "--help"],
    }
    results: dict[str, list[float]] = {k: [] for k in cases}
    for _ in range(REPEATS):  # interleaved so drifts in machine load hit every case alike
        for name, cmd in cases.items():
            results[name].append(timed(cmd))
    base = statistics.median(results["python -c pass"])
    lines = ["## CLI start-up", "", "Command: `.venv/bin/python benchmarks/startup_bench.py` "
             f"(median of {REPEATS} interleaved runs).", "",
             "| command | median (ms) | min (ms) | vs bare python |", "|---|---|---|---|"]
    for name, ts in results.items():
        med = statistics.median(ts)
        lines.append(f"| `{name}` | {med * 1e3:.0f} | {min(ts) * 1e3:.0f} | {med / base:.1f}x |")
    lines += ["", "Target: `labctl --help` well under 500 ms. The CLI modules import only typer, "
              "rich and the standard library at start-up; numpy, scipy, h5py and matplotlib "
              "load inside the commands that use them (checked by "
              "`tests/test_cli.py::test_startup_imports_no_heavy_modules`)."]
    text = "\n".join(lines)
    print(text)
    write_section("startup", text)


if __name__ == "__main__":
    main()
