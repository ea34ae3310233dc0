"""The closed loop judged by the emulator's truth, many runs per case (docs/control.md table).

Each bench is served in-process on TCP; the real CLI runs against it through a bench file
with ``[ports]``: calibrate, sweep, tf, tune once, then ``step-test`` for every step and
repetition. The ground truth is sampled at every loop record (the emulator's truth trace)
and read again after the command has ended and the rotor has stopped. Not part of
``make test`` (``tests/test_truth_closed_loop.py`` is its one-run-per-case form).

Usage::

    .venv/bin/python benchmarks/closed_loop_truth.py [--reps 3] [--benches builtin,A,B]
        [--steps "10;90;180;90,-45"] [--hold 15] [--jsonl FILE]
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from labctl.core.config import BUILTIN_BENCH, parse_bench  # noqa: E402
from sim.emulator import start_emulator  # noqa: E402

BENCHES = {
    "builtin": "",
    "A": "\n[emulator.torsion]\npole_freq_Hz = 2.5\nzero_freq_Hz = 5.0\n",
    "B": "\n[emulator.torsion]\npole_freq_Hz = 3.7\nzero_freq_Hz = 3.2\n",
}
COUNT = 2 * math.pi / 16384
LABCTL = str(Path(sys.executable).with_name("labctl"))
PRE = 0.5


def still(handle, still_s: float = 0.5, timeout_s: float = 30.0) -> None:
    t0 = time.monotonic()
    since = None
    while time.monotonic() - t0 < timeout_s:
        moving = abs(handle.truth()["speed_rad_s"]) > 1e-6
        now = time.monotonic()
        since = None if moving else (since or now)
        if since is not None and now - since >= still_s:
            return
        time.sleep(0.05)


def one_bench(name: str, steps: list[str], reps: int, hold: float, tmp: Path) -> list[dict]:
    text = BUILTIN_BENCH.read_text() + BENCHES[name]
    loaded = parse_bench(text, f"{name}.toml")
    handle = start_emulator(loaded.emulator, loaded.config.stator, port="tcp")
    prm = handle.truth()["params"]
    stator = text.split("[stator]", 1)[1].split("\n[", 1)[0]
    bench = tmp / f"{name}.toml"
    bench.write_text(f'name = "served"\n[stator]{stator}\n[ports]\nfpga = "{handle.url}"\n')
    out = tmp / f"runs-{name}"

    def labctl(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([LABCTL, *args, "--bench", str(bench), "--out", str(out),
                               "--json"], capture_output=True, text=True, timeout=900)

    rows = []
    try:
        for args in (("calibrate", "--freq", "28035", "--verify-points", "5"),
                     ("sweep", "--points", "21"), ("tf",), ("tune",)):
            res = labctl(*args)
            if res.returncode != 0:
                raise SystemExit(f"{name}: {args[0]} failed: {res.stderr[-1500:]}")
        still(handle)
        for _ in range(reps):
            for s in steps:
                handle.call(lambda d: setattr(d, "truth_trace", []))
                t0 = time.monotonic()
                res = labctl("step-test", "--step-deg", s, "--hold", str(hold), "--pre",
                             str(PRE), "--max-error-counts", "1e6",
                             "--max-overshoot-pct", "1e6")
                wall = time.monotonic() - t0
                trace = np.asarray(handle.call(lambda d: d.truth_trace), float).reshape(-1, 4)
                handle.call(lambda d: setattr(d, "truth_trace", None))
                time.sleep(1.0)
                still(handle)
                after = handle.truth()
                data = json.loads(res.stdout)
                tgt = data["target_counts"]
                t = trace[:, 0] - trace[0, 0]
                tail = t >= t[-1] - 5.0
                u = trace[tail, 3]
                row = dict(
                    bench=name, step=s,
                    true_error=round(tgt - after["angle_rad"] / COUNT, 3),
                    disk_error=round(tgt - after["disk_angle_rad"] / COUNT, 3),
                    reported=data["final_error_counts"], loop=data["loop_error_counts"],
                    landing=round((after["angle_rad"] - trace[-1, 1]) / COUNT, 3),
                    tail_ptp=round(float(np.ptp(trace[tail, 1])) / COUNT, 3),
                    u_sign_change=bool(np.any(u > 1e-12) and np.any(u < -1e-12)),
                    pre_ptp=round(float(np.ptp(trace[t < PRE, 1])) / COUNT, 3),
                    overshoot=max(st["overshoot_pct"] for st in data["steps"]),
                    settling=[st["settling_time_s"] for st in data["steps"]],
                    twist=prm["stiction"] / prm["k_t"] / COUNT, wall_s=round(wall, 1))
                row["ok"] = bool(abs(row["true_error"]) <= 2.0
                                 and abs(row["reported"] - row["true_error"]) <= 1.5
                                 and abs(row["disk_error"]) <= 2.0 + row["twist"]
                                 and row["tail_ptp"] <= 1.0 and not row["u_sign_change"]
                                 and row["pre_ptp"] <= 1.0 and row["overshoot"] <= 10.0
                                 and all(x is not None for x in row["settling"]))
                print(json.dumps(row), flush=True)
                rows.append(row)
    finally:
        handle.stop()
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--benches", default="builtin,A,B")
    ap.add_argument("--steps", default="10;90;180;90,-45")
    ap.add_argument("--hold", type=float, default=15.0)
    ap.add_argument("--jsonl", type=Path)
    a = ap.parse_args()
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as d:
        for name in a.benches.split(","):
            rows += one_bench(name, a.steps.split(";"), a.reps, a.hold, Path(d))
    if a.jsonl:
        a.jsonl.write_text("".join(json.dumps(r) + "\n" for r in rows))
    print("\n| bench | runs within every target | largest true error | largest landing shift "
          "| largest tail p-p | u sign changes | largest overshoot | longest settling |")
    print("|---|---|---|---|---|---|---|---|")
    for name in a.benches.split(","):
        rs = [r for r in rows if r["bench"] == name]
        settle = [x for r in rs for x in r["settling"] if x is not None]
        print(f"| {name} | {sum(r['ok'] for r in rs)}/{len(rs)} "
              f"| {max(abs(r['true_error']) for r in rs):.2f} counts "
              f"| {max(abs(r['landing']) for r in rs):.3f} counts "
              f"| {max(r['tail_ptp'] for r in rs):.2f} counts "
              f"| {sum(r['u_sign_change'] for r in rs)} "
              f"| {max(r['overshoot'] for r in rs):.2f} % "
              f"| {max(settle) if settle else math.nan:.2f} s |")


if __name__ == "__main__":
    main()
