"""Run the whole bench session of ``make run`` three times over and compare every number.

Each session runs ``make run``'s commands with ``--json`` in a fresh directory on the built-in
emulated bench, with the emulator's idle time frozen (``LABCTL_EMULATOR_IDLE=frozen``, the
test suite's default). Every number printed must be the same in all sessions; only the
names of the files (they carry the wall-clock start of each run) may differ.
(docs/testing.md, "Deterministic by default"). Not part of ``make test`` (~1.5 min)::

    .venv/bin/python tests/replay.py [SESSIONS] [--idle wall]

``--idle wall`` lets idle time pass at the wall clock instead: the sessions then differ (the
check can fail).

Exit 0 when all sessions agree, 1 (naming the first difference) when they do not.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
SESSION = (
    ("resonance",), ("calibrate",), ("sweep", "--points", "21"), ("tf",),
    ("tune", "--verify", "--choose", "measured"), ("step-test", "--hold", "15"),
)
#: what a command names its run's files with (a run's name holds its wall-clock start)
FILE_SUFFIXES = (".h5", ".png", ".csv", ".svg", ".pdf")


def numbers(x: Any) -> Any:
    """A command's printed JSON with every file name replaced by ``"<file>"``."""
    if isinstance(x, dict):
        return {k: numbers(v) for k, v in x.items()}
    if isinstance(x, list):
        return [numbers(v) for v in x]
    return "<file>" if isinstance(x, str) and x.endswith(FILE_SUFFIXES) else x


def first_difference(a: Any, b: Any, where: str = "") -> str | None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            d = first_difference(a.get(k), b.get(k), f"{where}/{k}")
            if d:
                return d
        return None
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (u, v) in enumerate(zip(a, b, strict=True)):
            d = first_difference(u, v, f"{where}[{i}]")
            if d:
                return d
        return None
    return None if a == b else f"{where}: {a!r} != {b!r}"


def session(workdir: Path, idle: str) -> dict[str, Any]:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "LABCTL_EMULATOR_IDLE": idle}
    out = {}
    for cmd in SESSION:
        res = subprocess.run([sys.executable, "-m", "labctl", *cmd, "--json"], cwd=workdir,
                             env=env, capture_output=True, text=True, timeout=600)
        if res.returncode not in (0, 4):
            raise SystemExit(f"labctl {' '.join(cmd)} exited {res.returncode}:\n"
                             f"{res.stderr[-2000:]}")
        out[" ".join(cmd)] = {"exit": res.returncode, **numbers(json.loads(res.stdout))}
    return out


def main(argv: list[str]) -> int:
    import argparse
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sessions", nargs="?", type=int, default=3)
    ap.add_argument("--idle", choices=("frozen", "wall"), default="frozen")
    args = ap.parse_args(argv)
    n = args.sessions
    with tempfile.TemporaryDirectory(prefix="labctl-replay-") as tmp:
        runs = []
        for i in range(n):
            work = Path(tmp) / f"s{i}"
            work.mkdir()
            runs.append(session(work, args.idle))
            print(f"session {i + 1}/{n} done", flush=True)
    for i, r in enumerate(runs[1:], start=2):
        d = first_difference(runs[0], r)
        if d:
            print(f"session {i} differs from session 1 at {d}", file=sys.stderr)
            return 1
    count = sum(1 for _ in json.dumps(runs[0]).split(","))
    print(f"{n} sessions of {len(SESSION)} commands: every printed number the same "
          f"(~{count} values each)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
