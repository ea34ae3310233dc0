"""Emulated seconds per wall second of the bench emulator, through the real wire path, with
the plant stepped in Python and by the C kernel side by side.

Run: .venv/bin/python benchmarks/emulator_bench.py   (writes its section of docs/benchmarks.md)

Built-in emulated benches are started on ptys in this process: one whose plant steps in
Python (``sim.plant.USE_KERNEL = False``: the specification, the emulator before the kernel),
one with the C kernel ``sim._plant``, and for the closed-loop cases a third with the C plant
but the position loop ticked in Python (``Plant.loop_kernel = False``: the emulator before
the loop kernel). Each is driven through drivers.transport.Transport exactly as a procedure
would; each case times one long operation (request to op_done, plus the bulk read of its
log), the emulators alternating repeat by repeat so that a change of the machine's load hits
all of them.
"""

from __future__ import annotations

import contextlib
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).parent))
from _report import write_section  # noqa: E402

import sim.plant  # noqa: E402
from drivers.transport import Transport  # noqa: E402
from labctl.core.config import resolve_bench  # noqa: E402
from sim.emulator import start_emulator  # noqa: E402

REPEATS = 5
LOOP = dict(rate_hz=1000.0, kp=2.0, ki=0.5, kd=0.2, d_filter_hz=50.0, antiwindup=1, kaw=0.0,
            u_min=-1.0, u_max=1.0, deadzone=0.0, dz_band=0.05, kff_v=0.0, u_bias=0.0)
#: the emulators: (plant kernel, loop kernel): plant stepped in Python (kernel off), the C
#: plant with the loop ticked in Python, the C kernel with the loop's stretches in C
KERNELS = {"Python": (False, False), "C plant, Python loop": (True, False),
           "C kernel": (True, True)}
#: the emulator run only for the loop cases (elsewhere it is the C kernel itself)
LOOP_ONLY = "C plant, Python loop"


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


def operation(cmd: str, fields: dict, reader: str | None) -> Callable[[Transport], float]:
    """A case: run ``cmd``, read its log; returns the emulated seconds it covered."""
    def case(t: Transport) -> float:
        ack, _done = t.run(cmd, **fields)
        if reader:
            read(t, reader, ack)
        return float(ack["duration_s"])
    return case


#: per link: the amplitude the last ramp went to (the next one goes back)
_RAMP_TO: dict[int, float] = {}


def ramp(t: Transport) -> float:
    """A 1 s set_drive ramp waited for as drivers.fpga does it: an encoder capture at 200 Hz
    as long as the ramp (the device steps the ramp's drive every step), its log, a status."""
    amp = _RAMP_TO[id(t)] = 0.6 if _RAMP_TO.get(id(t)) == 0.2 else 0.2
    t.request("set_drive", ramp_s=1.0, channels=[(amp, 0.0), (amp, 2.0), (amp, -2.0)])
    ack, _done = t.run("capture_encoder", rate_hz=200.0, duration_s=1.0)
    read(t, "read_encoder_log", ack)
    assert not t.request("status")["ramping"]
    return 1.0


#: the frequency tracker as the procedures run it (drivers.fpga.TrackingSettings' 128-period
#: detector window, a window every 4.6 ms), arbitrary detector weights and no loss of lock
TRACK = dict(enable=1, ref_hz=28035.0, range_hz=50.0, slew_hz_per_s=5.0, kp=4.0, ki=4.0,
             n_periods=128, min_ratio=0.0, hbw1_hz=20.0, hbw2_hz=20.5, detune1=0.5,
             detune2=-0.5,
             coefs=[(1.0, 2.0, 3e-6, -1e-6), (0.0, 0.5, 1e-6, 0.0), (-1.0, 0.0, 0.0, 2e-6),
                    (0.1, 0.0, 1e-7, 0.0), (0.2, -1.0, -1e-6, 0.0), (0.0, 0.0, 0.0, 0.0)])


def tracked_loop(t: Transport) -> float:
    """A 2 s run_loop with the frequency tracker on (its windows end the loop kernel's
    stretches and run in Python); the tracker off and the frequency back afterwards."""
    t.request("configure_tracking", **TRACK)
    case = operation("run_loop", dict(duration_s=2.0, log_every=1, relative=1,
                                      reference=[(0.0, 0), (0.5, 0), (0.5, 500)]),
                     "read_loop_log")
    emulated = case(t)
    t.request("configure_tracking", **dict(TRACK, enable=0))
    t.request("set_frequency", freq_hz=28035.0)
    return emulated


#: issue 16's targets (emulated s per wall s): 200x for the closed loop, 300x for the rest
TARGETS = {"run_loop 1 kHz, 20 s (PID, log every tick)": 200.0,
           "modulate closed loop 1 kHz, 20 s": 200.0,
           "run_loop 1 kHz, 2 s, frequency tracker on (128 periods)": 200.0}

CASES: dict[str, Callable[[Transport], float]] = {
    "run_loop 1 kHz, 20 s (PID, log every tick)": operation(
        "run_loop", dict(duration_s=20.0, log_every=1, relative=1,
                         reference=[(0.0, 0), (1.0, 0), (1.0, 2000)]), "read_loop_log"),
    "modulate closed loop 1 kHz, 20 s": operation(
        "modulate", dict(u0=0.0, amp_u=0.2, freq_hz=3.7, closed_loop=1, duration_s=20.0,
                         log_every=1), "read_loop_log"),
    "run_loop 1 kHz, 2 s, frequency tracker on (128 periods)": tracked_loop,
    "capture_encoder 1 kHz, 20 s": operation(
        "capture_encoder", dict(rate_hz=1000.0, duration_s=20.0), "read_encoder_log"),
    "capture_encoder 20 kHz, 5 s": operation(
        "capture_encoder", dict(rate_hz=20000.0, duration_s=5.0), "read_encoder_log"),
    "capture_sensors 100 x 1000 periods (3.6 s)": operation(
        "capture_sensors", dict(n_periods=1000, repeats=100), None),
    "set_drive ramp 1 s, waited (capture_encoder 200 Hz)": ramp,
}


def main() -> None:
    loaded = resolve_bench(None)
    ratios: dict[tuple[str, str], list[float]] = {}
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as lock_dir, contextlib.ExitStack() as stack:
        links = {}
        for label, (kernel, loop) in KERNELS.items():
            sim.plant.USE_KERNEL = kernel       # the emulator's plant is built now
            try:
                h = stack.enter_context(start_emulator(loaded.emulator, loaded.config.stator,
                                                       port="pty"))
            finally:
                sim.plant.USE_KERNEL = True
            assert h.device.plant.kernel is kernel
            h.call(lambda d, on=loop: setattr(d.plant, "loop_kernel", on))
            links[label] = stack.enter_context(Transport(h.url, timeout=2.0,
                                                         lock_dir=lock_dir))
            setup(links[label])
        for name, case in CASES.items():
            for _ in range(REPEATS):
                for label, t in links.items():
                    if label == LOOP_ONLY and name not in TARGETS:
                        continue
                    w0 = time.perf_counter()
                    emulated = case(t)
                    ratios.setdefault((name, label), []).append(
                        emulated / (time.perf_counter() - w0))
            line = ", ".join(f"{label} {statistics.median(ratios[(name, label)]):.0f}x"
                             for label in KERNELS if (name, label) in ratios)
            print(f"{name}: {line}", flush=True)
    py, mid, c = KERNELS
    lines = ["## Emulator speed", "",
             "Command: `.venv/bin/python benchmarks/emulator_bench.py` (built-in emulated "
             "benches on ptys in one process, driven through `drivers.transport.Transport`: "
             "one whose plant steps in Python, `sim.plant.USE_KERNEL = False`, the emulator "
             "before the kernel; one with the C kernel `sim._plant`; and for the closed loop "
             "one with the C plant but the loop ticked in Python, `Plant.loop_kernel = False`, "
             "the emulator before the loop kernel; they alternate repeat by repeat; median and "
             f"min of {REPEATS}). Emulated seconds per wall second, from the request to "
             "`op_done` plus the bulk read of the log. Load average of the machine when the "
             f"run started: {load:.1f} (other jobs slow every column alike; compare the "
             "speed-ups).", "",
             f"| operation | {py} (median) | {mid} (median) | {c} (median) | {c} (min) "
             f"| speed-up over {py} | over the Python loop | target |",
             "|---|---|---|---|---|---|---|---|"]
    for name in CASES:
        mp, mc = (statistics.median(ratios[(name, k)]) for k in (py, c))
        target = TARGETS.get(name, 300.0)
        if (name, mid) in ratios:
            mm = statistics.median(ratios[(name, mid)])
            mid_cells = f"{mm:.0f}x | ", f" | {mc / mm:.1f}"
        else:
            mid_cells = "- | ", " | -"
        lines.append(f"| {name} | {mp:.0f}x | {mid_cells[0]}{mc:.0f}x "
                     f"| {min(ratios[(name, c)]):.0f}x | {mc / mp:.1f}{mid_cells[1]} "
                     f"| {target:.0f}x: {'met' if mc >= target else 'not met'} |")
    lines += ["", "Target: at least 300x for captures and ramps, 200x for the 1 kHz closed "
              "loop. The kernel steps the physics (ring envelopes, film lookup, two-inertia "
              "rotor with an exact discretisation and frictions) bit for bit as the Python "
              "specification (tests/test_plant_kernel.py), many steps per call where the "
              "drive is held (captures, idle); the position loop runs in it too, a stretch of "
              "ticks per call up to the next point where the device may answer a request "
              "(the loop law of drivers/looplaw.py, the reference, the path's modal forces, "
              "the log records into preallocated arrays, the plant steps; bit for bit the "
              "Python tick, tests/test_loop_kernel.py), and the loop log is read back column "
              "by column. What bounds each case now: for the closed loop, the device's set-up "
              "of each run (the path's modal forces and the amplifiers' current check on its "
              "fine grid, sim/control_path.py, 2-10 ms) and the read of the 20 000 records "
              "through the codec and the pty; with the frequency tracker on, its detector "
              "windows, every 4.6 ms of bench time, each ~1 ms of Python (sim/tracker.py's "
              "update, the device's window in sim/fpga_device.py, and the new frequency's "
              "film-table blend and kernel binding in sim/plant.py), which the loop kernel "
              "cannot batch over; the 20 kHz capture's 100 000 log records (their "
              "creation and the read through the codec, ~60 ms in process); a ramp's drive, "
              "evaluated by the device before every 1 ms step (sim/fpga_device.py, ~50-80 us "
              "a step); and, for every case, the host's and the emulator's threads sharing "
              "one interpreter lock in this process (the loop kernel releases it while it "
              "ticks)."]
    write_section("emulator", "\n".join(lines))


if __name__ == "__main__":
    main()
