"""kill -9 of the host during each long operation: seconds until the outputs are off.

Run: .venv/bin/python benchmarks/kill_bench.py [N]   (N kills per case, default 20; writes
its section of docs/benchmarks.md; about 8 min for N = 20)

Each kill: a fresh built-in emulated bench served on TCP in real time in this process (what
`labctl emulate --realtime --port tcp` runs), a host in another process reaching it through
a bench file's [ports] (tests/helpers/killcase.py: a driver script for capture, run_loop
and modulate with the CLI's 2 s watchdog, `labctl move --by-deg 0 --hold` for the hold),
SIGKILL at a random time 0.05-1.5 s into the operation, then the emulator's truth polled
every 5 ms until its outputs and amplifiers are both off.
"""

from __future__ import annotations

import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).parent))
from _report import write_section  # noqa: E402

from tests.helpers.killcase import CLI_WATCHDOG_S, OPS, one_kill  # noqa: E402

MARGIN_S = 0.25
#: firmware without capability op_watchdog: the host cuts these into 1 s operations
UNGUARDED = {"capture": 1.0, "run_loop": 1.0}


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 20
    rng = np.random.default_rng(14)
    cases = [(op, True) for op in OPS] + [(op, False) for op in UNGUARDED]
    rows = []
    for op, flag in cases:
        times = []
        for i in range(n):
            with tempfile.TemporaryDirectory() as work:
                dt, w = one_kill(op, Path(work), op_watchdog=flag, watchdog_s=CLI_WATCHDOG_S,
                                 into_op_s=float(rng.uniform(0.05, 1.5)), limit_s=15.0)
            times.append(dt)
            print(f"{op:9s} op_watchdog={flag!s:5s} {i + 1:2d}/{n}: {dt:.3f} s", flush=True)
        bound = w + MARGIN_S + (0.0 if flag else UNGUARDED[op])
        ok = sum(t <= bound for t in times)
        rows.append(f"| {op if op != 'move' else 'move --hold (CLI)'} | "
                    f"{'yes' if flag else 'no'} | {bound:.2f} | {ok}/{n} | "
                    f"{statistics.median(times):.3f} | {max(times):.3f} |")
    body = (
        "## Watchdog: kill -9 of the host during a long operation\n\n"
        f"Command: `.venv/bin/python benchmarks/kill_bench.py {n}`. A fresh emulator per "
        "kill, served on TCP in real time apart from the host (the host reaches it through "
        "a bench file's `[ports]`), SIGKILL at a random time 0.05-1.5 s into a 60 s "
        "operation, the time until the emulator's truth shows outputs and amplifiers off. "
        f"Watchdog {CLI_WATCHDOG_S:g} s (the CLI's). Bound: watchdog + {MARGIN_S} s, plus "
        "the 1 s operations labctl cuts on a firmware without capability `op_watchdog`.\n\n"
        "| operation | op_watchdog | bound (s) | within | median (s) | max (s) |\n"
        "|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n\n"
        "Before the capability (watchdog held during operations) the outputs stayed on "
        "until the operation ended: 8.3-8.7 s for a step test, 59.4 s for `move --hold` "
        "(issue 14). On a firmware without it `modulate` still runs whole (docs/protocol.md, "
        "*Watchdog*).\n")
    write_section("kill-watchdog", body)
    print(body)


if __name__ == "__main__":
    main()
