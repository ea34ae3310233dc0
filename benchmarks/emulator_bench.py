"""Emulated seconds per wall second of the bench emulator, through the real wire path: the
plant stepped in Python, by the C kernel as before issue 16 (step-by-step paths, the loop
ticked in Python), and by the C kernel with issue 16's bulk paths and loop kernel, side by
side.

Run: .venv/bin/python benchmarks/emulator_bench.py   (writes its section of docs/benchmarks.md)

Three built-in emulated benches are started on ptys in this process: one whose plant steps
in Python (``sim.plant.USE_KERNEL = False``: the specification, the emulator before the
kernel), one with the C kernel ``sim._plant`` on the step-by-step paths and the position
loop ticked in Python (``sim.operations.FAST = False``, ``Plant.loop_kernel = False``: the
emulator before issue 16) and one with the kernel, the bulk paths and the loop's stretches
in C (the default). Each is driven through
drivers.transport.Transport exactly as a procedure would; each case times one long operation
(request to op_done, plus the bulk read of its log), the emulators alternating repeat by
repeat so that a change of the machine's load hits all.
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
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).parent))
from _report import write_section  # noqa: E402

import sim.operations  # noqa: E402
import sim.plant  # noqa: E402
from drivers.transport import Transport  # noqa: E402
from labctl.core.config import resolve_bench  # noqa: E402
from sim.emulator import start_emulator  # noqa: E402

REPEATS = 5
LOOP = dict(rate_hz=1000.0, kp=2.0, ki=0.5, kd=0.2, d_filter_hz=50.0, antiwindup=1, kaw=0.0,
            u_min=-1.0, u_max=1.0, deadzone=0.0, dz_band=0.05, kff_v=0.0, u_bias=0.0)
#: the emulators: (plant stepped by the C kernel, bulk paths and loop kernel): Python and
#: step paths, C kernel as before issue 16, C kernel with issue 16's paths
KERNELS = {"Python": (False, False), "C kernel, before": (True, False),
           "C kernel, issue 16": (True, True)}
#: a frequency tracker for the tracking cases, with the procedures' 1024-period-class
#: window (procedures/tracking.py; its coefficients need not match the ring: no loss of
#: lock by amplitude, a wide range)
TRACK: dict[str, Any] = dict(
    enable=1, ref_hz=28035.0, range_hz=200.0, slew_hz_per_s=2.0, kp=0.3, ki=0.5,
    n_periods=1036, min_ratio=0.0, hbw1_hz=9.0, hbw2_hz=9.5, detune1=0.2, detune2=-0.3,
    coefs=[(0.8, 0.1, 0.5, -0.2), (-0.3, 0.4, 0.1, 0.3), (0.2, -0.6, -0.4, 0.1),
           (0.1, 0.7, 0.2, 0.2), (0.5, -0.2, -0.3, 0.4), (-0.6, 0.1, 0.3, -0.1)])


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


class Tracked:
    """``case`` with the frequency tracker on (a window every ~37 ms): configured before
    the timed part, switched off (and the frequency set back) after it."""

    def __init__(self, case: Callable[[Transport], float]) -> None:
        self.case = case

    def __call__(self, t: Transport) -> float:
        return self.case(t)

    def before(self, t: Transport) -> None:
        t.request("configure_tracking", **TRACK)

    def after(self, t: Transport) -> None:
        t.request("configure_tracking", **{**TRACK, "enable": 0})
        t.request("set_frequency", freq_hz=28035.0)


#: issue 16's targets (emulated s per wall s): 200x for the closed loop, 300x for the rest
TARGETS = {"run_loop 1 kHz, 20 s (PID, log every tick)": 200.0,
           "modulate closed loop 1 kHz, 20 s": 200.0,
           "run_loop 1 kHz, 5 s, tracker on": 200.0,
           "modulate closed loop 1 kHz, 5 s, tracker on": 200.0}

CASES: dict[str, Callable[[Transport], float]] = {
    "run_loop 1 kHz, 20 s (PID, log every tick)": operation(
        "run_loop", dict(duration_s=20.0, log_every=1, relative=1,
                         reference=[(0.0, 0), (1.0, 0), (1.0, 2000)]), "read_loop_log"),
    "modulate closed loop 1 kHz, 20 s": operation(
        "modulate", dict(u0=0.0, amp_u=0.2, freq_hz=3.7, closed_loop=1, duration_s=20.0,
                         log_every=1), "read_loop_log"),
    "run_loop 1 kHz, 5 s, tracker on": Tracked(operation(
        "run_loop", dict(duration_s=5.0, log_every=1, relative=1,
                         reference=[(0.0, 0), (1.0, 0), (1.0, 2000)]), "read_loop_log")),
    "modulate closed loop 1 kHz, 5 s, tracker on": Tracked(operation(
        "modulate", dict(u0=0.0, amp_u=0.2, freq_hz=3.7, closed_loop=1, duration_s=5.0,
                         log_every=1), "read_loop_log")),
    "capture_encoder 1 kHz, 20 s": operation(
        "capture_encoder", dict(rate_hz=1000.0, duration_s=20.0), "read_encoder_log"),
    "capture_encoder 20 kHz, 5 s": operation(
        "capture_encoder", dict(rate_hz=20000.0, duration_s=5.0), "read_encoder_log"),
    "capture_sensors 100 x 1000 periods (3.6 s)": operation(
        "capture_sensors", dict(n_periods=1000, repeats=100), None),
    "set_drive ramp 1 s, waited (capture_encoder 200 Hz)": ramp,
    "capture_encoder 1 kHz, 5 s, tracker on": Tracked(operation(
        "capture_encoder", dict(rate_hz=1000.0, duration_s=5.0), "read_encoder_log")),
    "capture_sensors 20 x 1000 periods, tracker on": Tracked(operation(
        "capture_sensors", dict(n_periods=1000, repeats=20), None)),
}


def main() -> None:
    # --only TEXT: the cases whose name contains TEXT, printed, docs/benchmarks.md untouched
    only = sys.argv[sys.argv.index("--only") + 1] if "--only" in sys.argv else None
    global REPEATS
    if "--repeats" in sys.argv:      # --repeats N: the median and min of N (default 5)
        REPEATS = int(sys.argv[sys.argv.index("--repeats") + 1])
    cases = {k: v for k, v in CASES.items() if only is None or only in k}
    loaded = resolve_bench(None)
    ratios: dict[tuple[str, str], list[float]] = {}
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as lock_dir, contextlib.ExitStack() as stack:
        links = {}
        for label, (kernel, fast) in KERNELS.items():
            # the emulator's plant and device are built now
            sim.plant.USE_KERNEL, sim.operations.FAST = kernel, fast
            try:
                h = stack.enter_context(start_emulator(loaded.emulator, loaded.config.stator,
                                                       port="pty"))
            finally:
                sim.plant.USE_KERNEL, sim.operations.FAST = True, True
            assert h.device.plant.kernel is kernel and h.device.fast is fast
            h.call(lambda d, on=fast: setattr(d.plant, "loop_kernel", on))
            links[label] = stack.enter_context(Transport(h.url, timeout=2.0,
                                                         lock_dir=lock_dir))
            setup(links[label])
        for name, case in cases.items():
            for _ in range(REPEATS):
                for label, t in links.items():
                    if hasattr(case, "before"):
                        case.before(t)
                    w0 = time.perf_counter()
                    emulated = case(t)
                    ratios.setdefault((name, label), []).append(
                        emulated / (time.perf_counter() - w0))
                    if hasattr(case, "after"):
                        case.after(t)
            line = ", ".join(f"{label} {statistics.median(ratios[(name, label)]):.0f}x"
                             for label in KERNELS)
            print(f"{name}: {line}")
    if only is not None:
        return
    py, cs, c = KERNELS
    lines = ["## Emulator speed", "",
             "Command: `.venv/bin/python benchmarks/emulator_bench.py` (three built-in "
             "emulated benches on ptys in one process, driven through "
             "`drivers.transport.Transport`: one whose plant steps in Python, "
             "`sim.plant.USE_KERNEL = False`, the emulator before the kernel; one with the C "
             "kernel `sim._plant` on the step-by-step paths with the loop ticked in Python, "
             "`sim.operations.FAST = False` and `Plant.loop_kernel = False`, the emulator "
             "before issue 16; one with the kernel, the bulk paths and the loop kernel, the "
             "default; they alternate repeat by repeat; median and min of "
             f"{REPEATS}). Emulated seconds per wall second, from the request to `op_done` "
             "plus the bulk read of the log. Load average of the machine when the run "
             f"started: {load:.1f} (other jobs slow every column alike; compare the "
             "speed-ups).", "",
             f"| operation | {py} (median) | {cs} (median) | {c} (median) | {c} (min) "
             "| issue 16 / before | target |",
             "|---|---|---|---|---|---|---|"]
    for name in CASES:
        mp, ms, mc = (statistics.median(ratios[(name, k)]) for k in KERNELS)
        target = TARGETS.get(name, 300.0)
        lines.append(f"| {name} | {mp:.0f}x | {ms:.0f}x | {mc:.0f}x "
                     f"| {min(ratios[(name, c)]):.0f}x | {mc / ms:.1f} "
                     f"| {target:.0f}x: {'met' if mc >= target else 'not met'} |")
    lines += ["", "Target: at least 300x for captures and ramps, 200x for the 1 kHz closed "
              "loop. The kernel steps the physics (ring envelopes, film lookup, two-inertia "
              "rotor with an exact discretisation and frictions) bit for bit as the Python "
              "specification (tests/test_plant_kernel.py), many steps per call where the "
              "drive is held (captures, idle). The position loop runs in it too: a stretch of "
              "ticks per call up to the next point where the device may answer a request or "
              "the tracker's window is due (the loop law of drivers/looplaw.py, the "
              "reference, the path's modal forces, the log records into preallocated "
              "arrays, the plant steps; bit for bit the Python tick, "
              "tests/test_loop_kernel.py), and its log is read back column by column. The "
              "bulk paths "
              "(tests/test_emulator_fast.py compares them with the step paths): encoder "
              "logs kept as NumPy columns (the 20 kHz capture's 100 000 records were Python "
              "tuples, built and read one by one); a ramp's drive evaluated for all the "
              "steps of a stretch in one NumPy pass (it was evaluated before every 1 ms "
              "step, ~50 us each) and those steps run in one kernel call "
              "(`sim._plant.ramp_run`, bit for bit one call per step); captures "
              "batched in the kernel up to each window of the frequency tracker (with the "
              "tracker on they stepped sample by sample in Python) and the window itself on "
              "Python scalars, its film table blended in three array operations; idle time "
              "jumped once the plant is settled (a request's cost no longer grows with the "
              "idle time before it); the host reads a pty with one system call per chunk. "
              "What bounds each case now: for the closed loop, the device's set-up of each "
              "run (the path's modal forces and the amplifiers' current check on its fine "
              "grid, sim/control_path.py, 2-10 ms) and the bulk read of its 20 000 records; "
              "the 20 kHz capture's 1.2 MB through the pty, ~4 kB per read, each a wake-up "
              "of both threads "
              "(~60-90 ms of its wall time at this load, against ~10 ms of emulation); a "
              "waited ramp's five request round trips (set_drive, capture_encoder and its "
              "op_done, the log read, status: ~1-2 ms each at this load, the emulation "
              "~1 ms); the tracker's 27 windows per second (~60 us each: noise, film blend, "
              "the kernel rebound to the new frequency); and, for every case, the host's and "
              "the emulator's threads sharing one interpreter lock in this process."]
    write_section("emulator", "\n".join(lines))


if __name__ == "__main__":
    main()
