"""`labctl bench off` while another labctl process holds the port: it stops that process
(SIGTERM, then SIGKILL), switches the bench off and verifies it; it never signals a process
that is not labctl or does not hold the lock. Against an emulator served apart from both
processes (real time, TCP, a bench file with [ports]), as a user's `labctl emulate`.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from drivers.bench import stop_port_holder
from drivers.transport import PortBusyError, lock_holders
from labctl.core.errors import HardwareError
from labctl.core.store.reader import open_run

from .helpers.killcase import bench_dir, child_env, default_signals, serve

#: outputs off within this long of `labctl bench off` being started (issue 14)
OFF_WITHIN_S = 2.0


def _labctl(args: list[str], work: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "labctl", *args], cwd=work,
                            env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, preexec_fn=default_signals)


def _until(pred, timeout: float, what: str, proc: subprocess.Popen) -> None:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pred():
            return
        if proc.poll() is not None:
            raise AssertionError(f"{what}: the holder ended first: {proc.stderr.read()}")
        time.sleep(0.05)
    raise AssertionError(f"{what}: not within {timeout} s")


def _sweep_points(out: Path) -> int:
    runs = list(out.glob("*-sweep-*.h5"))
    if not runs:
        return 0
    try:
        return open_run(runs[0]).points("points")
    except Exception:      # the file is being created
        return 0


def _bench_off_timed(h, toml: Path, work: Path) -> tuple[subprocess.CompletedProcess, float]:
    """Run `labctl bench off`; seconds from its start until the emulator shows outputs and
    amplifiers off (inf if never while it ran)."""
    t0 = time.monotonic()
    p = _labctl(["bench", "off", "--bench", str(toml)], work)
    t_off = float("inf")
    while p.poll() is None or t_off == float("inf"):
        tr = h.truth()
        if t_off == float("inf") and not tr["outputs_enabled"] and not tr["amplifiers_enabled"]:
            t_off = time.monotonic() - t0
        if p.poll() is not None and t_off == float("inf"):
            break
        time.sleep(0.01)
    out, err = p.communicate(timeout=30)
    return subprocess.CompletedProcess(p.args, p.returncode, out, err), t_off


@pytest.mark.parametrize("command", ["sweep", "move"])
def test_bench_off_stops_the_labctl_process_that_holds_the_port(tmp_path, command) -> None:
    h = serve()
    try:
        toml, out = bench_dir(h, tmp_path)
        args = (["sweep", "--points", "9", "--window", "0.2", "--drift-tol", "10",
                 "--drift-rel", "1"] if command == "sweep"
                else ["move", "--by-deg", "0", "--hold"])
        holder = _labctl([*args, "--bench", str(toml), "--out", str(out)], tmp_path)
        try:
            if command == "sweep":       # a point or two on disk, the sweep going on
                _until(lambda: _sweep_points(out) >= 1, 90, "a sweep point", holder)
            else:
                _until(lambda: (h.truth()["op"] or {}).get("cmd") == "run_loop", 60,
                       "the hold", holder)
            assert h.truth()["outputs_enabled"]
            res, t_off = _bench_off_timed(h, toml, tmp_path)
            _, holder_err = holder.communicate(timeout=20)
        finally:
            if holder.poll() is None:
                holder.kill()
                holder.communicate()
        assert res.returncode == 0, res.stderr
        assert t_off <= OFF_WITHIN_S, f"outputs off {t_off:.2f} s after bench off started"
        assert f"stopped labctl process {holder.pid}" in res.stderr
        assert "bench off" in res.stderr and "Traceback" not in res.stderr
        assert holder.returncode == 143, holder_err
        assert "terminated" in holder_err and "Traceback" not in holder_err
        rec = open_run(next(out.glob(f"*-{command}-*.h5")))
        assert rec.status == "aborted"
        if command == "sweep":
            assert rec.points("points") >= 1
    finally:
        h.stop()


HOLD_LOCK = r"""
import sys, time
from drivers.transport import Transport
t = Transport(sys.argv[1], lock_dir="/tmp")
print("holding", flush=True)
time.sleep(60)
"""


def test_bench_off_never_signals_a_process_that_is_not_labctl(tmp_path) -> None:
    h = serve()
    try:
        toml, _ = bench_dir(h, tmp_path)
        other = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, h.url], env=child_env(),
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                 preexec_fn=default_signals)
        try:
            assert other.stdout.readline().strip() == "holding", other.stderr.read()
            p = _labctl(["bench", "off", "--bench", str(toml)], tmp_path)
            _, err = p.communicate(timeout=30)
            assert p.returncode == 3, err
            assert f"held by pid {other.pid}, which is not a labctl process" in err
            assert "hardware emergency stop" in err and "Traceback" not in err
            assert other.poll() is None              # not signalled
        finally:
            other.kill()
            other.communicate()
    finally:
        h.stop()


def test_a_lock_file_naming_a_pid_that_does_not_hold_it(tmp_path) -> None:
    lock = tmp_path / "labctl-x.lock"
    lock.write_text(str(os.getppid()))
    assert lock_holders(lock) == set()
    busy = PortBusyError("port x is in use", holder_pid=os.getppid(), lock_file=lock)
    with pytest.raises(HardwareError, match="does not hold the lock") as info:
        stop_port_holder(busy, "x")
    assert "emergency stop" in str(info.value)
    with pytest.raises(HardwareError, match="this very process"):
        stop_port_holder(PortBusyError("x", holder_pid=os.getpid(), lock_file=lock), "x")
    with pytest.raises(HardwareError, match="cannot name"):
        stop_port_holder(PortBusyError("x"), "x")
