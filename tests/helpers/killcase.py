"""kill -9 of a host during a long device operation, timed on the emulator's truth.

Shared by ``tests/test_watchdog_kill.py`` (one fast case per operation) and
``benchmarks/kill_bench.py`` (the 20-per-operation campaign). The emulator is served in
this process, on TCP and paced to the wall clock, exactly what ``labctl emulate --realtime
--port tcp`` runs (:func:`sim.emulator.start_emulator`), so the host is another process
that reaches it only through a bench file's ``[ports]``; the truth is read here.

Operations: ``capture`` (``capture_sensors``), ``run_loop``, ``modulate`` (each 60 s of
device time, started by :data:`CHILD`, a host with the watchdog it is given) and ``move``
(``labctl move --by-deg 0 --hold``, the CLI with its 2 s watchdog, in 60 s loop chunks).
"""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from tests.helpers.children import default_signals

ROOT = Path(__file__).resolve().parents[2]
OPS = ("capture", "run_loop", "modulate", "move")
#: the CLI's watchdog (drivers.bench.DEFAULT_WATCHDOG_S), s
CLI_WATCHDOG_S = 2.0

CHILD = r"""
import sys
from drivers import LoopSettings, RestSettings, SerialBench
from drivers.protocol import EndMode
from labctl.core.config import parse_bench
from labctl.core.wavemap import EQ27

op, url, watchdog = sys.argv[1], sys.argv[2], float(sys.argv[3])
config = parse_bench(f'name = "kill"\n[ports]\nfpga = "{url}"\n', "kill").config
with SerialBench(config, watchdog_s=watchdog) as b:
    b.amplifiers.enable()
    b.fpga.frequency_hz = 28000.0
    b.fpga.output_enable(True)
    if op == "capture":
        b.fpga.set_drive([0.3, 0.3, 0.3], [0.0, 2.0, 4.0])
        print("running", flush=True)
        b.fpga.capture_sensors(n_periods=28000 * 60)
    else:
        b.fpga.load_calibration({"line": {"s2": EQ27.s2, "c2": EQ27.c2, "s3": EQ27.s3,
                                          "c3": EQ27.c3}, "amplitudes": 0.3})
        b.fpga.ramp_to_u(0.0)
        b.fpga.configure_loop(LoopSettings(kp=0.5))
        if b.fpga.has_loop_rest:
            b.fpga.configure_rest(RestSettings(end_mode=int(EndMode.HOLD)))
        print("running", flush=True)
        if op == "run_loop":
            b.fpga.run_loop([(0.0, 0.0)], 60.0, log_every=10)
        else:
            b.fpga.modulate(0.0, 0.05, 2.0, 60.0, log_every=10)
print("finished", flush=True)
"""


def child_env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


def serve(op_watchdog: bool = True) -> Any:
    """The built-in bench's emulator on TCP in real time; ``op_watchdog=False`` emulates a
    firmware that holds its watchdog while an operation runs."""
    from labctl.core.config import BUILTIN_BENCH, load_bench_file
    from sim.emulator import start_emulator

    loaded = load_bench_file(BUILTIN_BENCH)
    spec = loaded.emulator
    firmware = {**spec.params.get("firmware", {}), "op_watchdog": op_watchdog}
    spec = dataclasses.replace(spec, params={**spec.params, "firmware": firmware})
    return start_emulator(spec, loaded.config.stator, port="tcp", realtime=True)


def bench_dir(h: Any, work: Path) -> tuple[Path, Path]:
    """A bench file naming the emulator's port, and a run directory whose bench state holds
    the nominal calibration (what ``labctl move`` needs)."""
    from labctl.core.benchstate import BenchState
    from labctl.core.wavemap import EQ27

    toml = work / "bench.toml"
    toml.write_text(f'name = "kill"\n[ports]\nfpga = "{h.url}"\n')
    out = work / "runs"
    BenchState(out, h.serial_number).set(
        "calibration", {"line": {"s2": EQ27.s2, "c2": EQ27.c2, "s3": EQ27.s3, "c3": EQ27.c3},
                        "amplitudes": 0.3}, source=work / "nominal.h5")
    return toml, out


def launch(op: str, h: Any, work: Path, watchdog_s: float) -> subprocess.Popen:
    """Start the host of ``op`` against the emulator ``h`` (``move``: the CLI)."""
    if op == "move":
        toml, out = bench_dir(h, work)
        cmd = [sys.executable, "-m", "labctl", "move", "--by-deg", "0", "--hold", "--bench",
               str(toml), "--out", str(out)]
    else:
        cmd = [sys.executable, "-c", CHILD, op, h.url, str(watchdog_s)]
    return subprocess.Popen(cmd, cwd=work, env=child_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=default_signals)


def wait_running(h: Any, proc: subprocess.Popen, op: str, timeout: float = 60.0) -> None:
    """Until the emulator runs ``op``'s long operation with the outputs on."""
    want = {"capture": "capture_sensors", "modulate": "modulate"}.get(op, "run_loop")
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        tr = h.truth()
        o = tr["op"]
        if o and o["cmd"] == want and o["state"] == "running" and tr["outputs_enabled"]:
            return
        if proc.poll() is not None:
            raise AssertionError(f"the host of {op} ended first: {proc.stderr.read()}")
        time.sleep(0.02)
    raise AssertionError(f"{op} never started on the emulator")


def kill_and_time(h: Any, proc: subprocess.Popen, limit_s: float) -> float:
    """kill -9 the host; wall seconds until the emulator's outputs and amplifiers are both
    off (``inf`` if not within ``limit_s``)."""
    t_kill = time.monotonic()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(10)
    while (dt := time.monotonic() - t_kill) < limit_s:
        tr = h.truth()
        if not tr["outputs_enabled"] and not tr["amplifiers_enabled"]:
            return dt
        time.sleep(0.005)
    return float("inf")


def one_kill(op: str, work: Path, *, op_watchdog: bool = True, watchdog_s: float = 0.5,
             into_op_s: float = 0.3, limit_s: float = 10.0) -> tuple[float, float]:
    """One case: ``(seconds from the kill to outputs off, the watchdog time in force)``."""
    h = serve(op_watchdog)
    try:
        proc = launch(op, h, work, watchdog_s)
        try:
            wait_running(h, proc, op)
            time.sleep(into_op_s)
            w = CLI_WATCHDOG_S if op == "move" else watchdog_s
            return kill_and_time(h, proc, limit_s), w
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.communicate(timeout=10)
    finally:
        h.stop()
