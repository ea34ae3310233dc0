"""The whole bench session of `make run`, procedure by procedure: wall time and bench time.

Run: .venv/bin/python benchmarks/session_bench.py [REPEATS]   (default 3; writes its section
of docs/benchmarks.md)

Each repeat runs `make run`'s commands in a fresh run directory on the built-in emulated
bench, as `make run` does (one labctl process per command, the emulator inside it), and reads
the wall time around each process and the bench time (device clock) its run file recorded.
The table gives the median over the repeats; the total includes `labctl report`.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).parent))
from _report import write_section  # noqa: E402

from labctl.core.store.reader import list_runs  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
#: `make run`'s commands (Makefile), in order
SESSION = [
    ["resonance"], ["calibrate"], ["sweep", "--points", "21"], ["tf"],
    ["tune", "--verify", "--choose", "measured"], ["step-test", "--hold", "15"],
    ["report", "runs"],
]


def one_session(workdir: Path) -> list[tuple[str, float, float | None]]:
    """[(command, wall s, bench s)] of one session in ``workdir``."""
    out: list[tuple[str, float, float | None]] = []
    labctl = [sys.executable, "-m", "labctl"]
    for cmd in SESSION:
        before = {r.path for r in list_runs(workdir / "runs")} if (workdir / "runs").exists() \
            else set()
        t0 = time.perf_counter()
        res = subprocess.run(labctl + cmd, cwd=workdir, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if res.returncode != 0:
            raise SystemExit(f"{' '.join(cmd)} exited {res.returncode}: {res.stderr[-800:]}")
        new = [r for r in list_runs(workdir / "runs") if r.path not in before]
        bench = new[0].bench_time_s if new else None
        out.append((" ".join(cmd), wall, bench))
    return out


def main() -> None:
    repeats = int(sys.argv[1]) if len(sys.argv) > 1 else 3
    sessions = []
    for i in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            sessions.append(one_session(Path(tmp)))
            print(f"session {i + 1}: {sum(w for _, w, _ in sessions[-1]):.1f} s", flush=True)
    rows = ["| command | wall s (median) | bench s | bench / wall |", "|---|---|---|---|"]
    for j, (cmd, _, _) in enumerate(sessions[0]):
        wall = statistics.median(s[j][1] for s in sessions)
        benches = [s[j][2] for s in sessions if s[j][2] is not None]
        bench = statistics.median(benches) if benches else None
        rows.append(f"| `labctl {cmd}` | {wall:.2f} | "
                    + (f"{bench:.2f} | {bench / wall:.1f}x |" if bench is not None else "- | - |"))
    totals = [sum(w for _, w, _ in s) for s in sessions]
    body = (
        "## The bench session of `make run`\n\n"
        f"Command: `.venv/bin/python benchmarks/session_bench.py {repeats}`. `make run`'s "
        "commands, each a labctl process with the built-in emulated bench inside it, in a fresh "
        "run directory; wall time around the process (imports, emulator start, figures and "
        "files included), bench time as its run file records it (the device clock from the "
        f"run's start to its close). Median of {repeats} sessions.\n\n"
        + "\n".join(rows)
        + f"\n\nWhole session (median): **{statistics.median(totals):.1f} s** wall "
        f"(sessions: {', '.join(f'{t:.1f}' for t in totals)} s).\n")
    write_section("session", body)
    print(body)


if __name__ == "__main__":
    main()
