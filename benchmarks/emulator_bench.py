"""Emulated seconds per wall second of the bench emulator, through the real wire path.

Run: .venv/bin/python benchmarks/emulator_bench.py   (writes its section of docs/benchmarks.md)

Each case starts the built-in emulated bench on a pty, drives it through
drivers.transport.Transport exactly as a procedure would, and times one long operation
(request to op_done, plus the bulk read of its log).
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).parent))
from _report import write_section  # noqa: E402

from drivers.transport import Transport  # noqa: E402
from labctl.core.config import resolve_bench  # noqa: E402
from sim.emulator import start_emulator  # noqa: E402

REPEATS = 3
LOOP = dict(rate_hz=1000.0, kp=2.0, ki=0.5, kd=0.2, d_filter_hz=50.0, antiwindup=1, kaw=0.0,
            u_min=-1.0, u_max=1.0, deadzone=0.0, dz_band=0.05, kff_v=0.0, u_bias=0.0)


def setup(t: Transport) -> None:
    t.request("set_watchdog", timeout_s=600.0)
    t.request("set_frequency", freq_hz=28035.0)
    t.request("amp_enable", enable=1)
    us = np.linspace(-1, 1, 21)
    pts = [(0.5, ph) for u in us for ph in (0.0, np.pi / 3 * u + np.pi, -np.pi / 3 * u + np.pi)]
    t.request("load_path", u_min=-1.0, u_max=1.0, n_points=21, n_channels=3, points=pts)
    t.request("set_u", u=0.5)
    t.request("output_enable", enable=1)
    t.request("configure_loop", **LOOP)


def read(t: Transport, cmd: str, ack) -> None:
    got = 0
    while got < ack["records"]:
        got += len(t.request(cmd, op_id=ack["op_id"], offset=got, count=65536)["records"])


CASES = {
    "run_loop 1 kHz, 20 s (PID, log every tick)": (
        "run_loop", dict(duration_s=20.0, log_every=1, relative=1,
                         reference=[(0.0, 0), (1.0, 0), (1.0, 2000)]), "read_loop_log"),
    "modulate closed loop 1 kHz, 20 s": (
        "modulate", dict(u0=0.0, amp_u=0.2, freq_hz=3.7, closed_loop=1, duration_s=20.0,
                         log_every=1), "read_loop_log"),
    "capture_encoder 1 kHz, 20 s": (
        "capture_encoder", dict(rate_hz=1000.0, duration_s=20.0), "read_encoder_log"),
    "capture_encoder 20 kHz, 5 s": (
        "capture_encoder", dict(rate_hz=20000.0, duration_s=5.0), "read_encoder_log"),
    "capture_sensors 100 x 1000 periods (3.6 s)": (
        "capture_sensors", dict(n_periods=1000, repeats=100), None),
}


def main() -> None:
    loaded = resolve_bench(None)
    rows = []
    with tempfile.TemporaryDirectory() as lock_dir, \
            start_emulator(loaded.emulator, loaded.config.stator, port="pty") as h, \
            Transport(h.url, timeout=2.0, lock_dir=lock_dir) as t:
        setup(t)
        for name, (cmd, fields, reader) in CASES.items():
            ratios = []
            for _ in range(REPEATS):
                w0 = time.perf_counter()
                ack, _done = t.run(cmd, **fields)
                if reader:
                    read(t, reader, ack)
                ratios.append(ack["duration_s"] / (time.perf_counter() - w0))
            rows.append((name, statistics.median(ratios), min(ratios)))
            print(f"{name}: {statistics.median(ratios):.0f}x")
    lines = ["## Emulator speed", "",
             "Command: `.venv/bin/python benchmarks/emulator_bench.py` (built-in emulated bench "
             f"on a pty, through `drivers.transport.Transport`; median of {REPEATS}). Emulated "
             "seconds per wall second, from the request to `op_done` plus the bulk read of the "
             "log.", "",
             "| operation | emulated s / wall s (median) | (min) |", "|---|---|---|"]
    lines += [f"| {n} | {m:.0f}x | {lo:.0f}x |" for n, m, lo in rows]
    lines += ["", "Target: at least 50x with the rotor loop at 1 kHz, aim 200x. The physics "
              "(ring envelopes, film lookup, two-inertia rotor with an exact discretisation, "
              "PID) steps once per loop tick (1 ms) in pure Python; the film's gap and torque "
              "come from a table built once per drive frequency."]
    text = "\n".join(lines)
    write_section("emulator", text)


if __name__ == "__main__":
    main()
