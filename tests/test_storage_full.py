"""A full disk (a file-size limit, ``ulimit -f``) never costs a run its completed points.

Before issue 14 the first flush past the limit left the run file truncated (unreadable, every
point lost) and the process died of a segfault on close (exit 139). Each test runs its writer
in a child process with RLIMIT_FSIZE set and SIGXFSZ ignored (as Python itself does), so the
limit hits only that child.
"""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from labctl.core.store.reader import open_run

from .conftest import ROOT

KIB = 1024


def _limited(limit_bytes: int):
    def preexec() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))
    return preexec


def _run(args: list[str], limit_bytes: int, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=120, env=env,
                          preexec_fn=_limited(limit_bytes))


def _labctl(limit_bytes: int, cwd: Path, *args: str) -> subprocess.CompletedProcess:
    return _run([sys.executable, "-m", "labctl", *args], limit_bytes, cwd)


def _one_storage_error(res: subprocess.CompletedProcess, path: Path) -> None:
    """Exit 3, one ``error:`` line naming ``path``, no traceback, no internal error."""
    assert res.returncode == 3, (res.returncode, res.stderr)
    errors = [line for line in res.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and str(path) in errors[0], res.stderr
    assert "Traceback" not in res.stderr and "internal error" not in res.stderr


def _only_run(out: Path, procedure: str) -> Path:
    runs = sorted(out.glob(f"*-{procedure}-*.h5"))
    assert len(runs) == 1, runs
    return runs[0]


WRITER = textwrap.dedent("""
    import sys
    import numpy as np
    import labctl.core.store.writer as writer
    from labctl.core.errors import StorageError
    if sys.argv[2] == "unchecked":  # a disk another process fills between check and write
        writer.check_room = lambda *a, **k: None
    run = writer.RunStore(sys.argv[1]).create("fill", params={}, bench={}, command_line=[])
    done = 0
    try:
        with run:
            s = run.stream("points", {"u": "1", "x": "m"})
            for i in range(100000):
                s.append(u=float(i), x=np.full(2000, float(i)))
                done += 1
    except StorageError as exc:
        print(done, run.path, sep="\\n")
        print(exc, file=sys.stderr)
        sys.exit(3)
""")


def test_store_refuses_the_write_that_would_not_fit(tmp_path: Path) -> None:
    res = _run([sys.executable, "-c", WRITER, str(tmp_path), "checked"], 400 * KIB, tmp_path)
    assert res.returncode == 3, res.stderr          # not 139: no crash in HDF5
    done, path = res.stdout.split()
    assert "file-size limit" in res.stderr and path in res.stderr
    rec = open_run(path)
    assert rec.status == "failed" and "no room" in rec.message
    pts = rec.data("points")
    # every point appended before the refusal, whole, and nothing else
    assert int(done) > 5 and len(pts["u"]) == int(done)
    assert np.array_equal(pts["u"], np.arange(int(done)))
    assert np.array_equal(pts["x"][:, 0], pts["u"]) and np.isfinite(pts["x"]).all()


def test_a_write_failing_anyway_does_not_crash_and_is_repaired(tmp_path: Path) -> None:
    res = _run([sys.executable, "-c", WRITER, str(tmp_path), "unchecked"], 400 * KIB,
               tmp_path)
    assert res.returncode == 3, res.stderr          # the failed write: no segfault on close
    done, path = res.stdout.split()
    assert "runs repair" in res.stderr
    fix = subprocess.run([sys.executable, "-m", "labctl", "runs", "repair", path],
                         capture_output=True, text=True, timeout=60,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert fix.returncode == 0 and "repaired" in fix.stderr, fix.stderr
    rec = open_run(path)
    assert rec.status == "incomplete"
    pts = rec.data("points")
    assert len(pts["u"]) == int(done)     # every completed point, and only those
    assert np.array_equal(pts["u"], np.arange(len(pts["u"])))
    assert np.array_equal(pts["x"][:, 0], pts["u"])
    again = subprocess.run([sys.executable, "-m", "labctl", "runs", "repair", path],
                           capture_output=True, text=True, timeout=60,
                           env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert again.returncode == 0 and "nothing to repair" in again.stderr


def test_sweep_on_a_full_disk_keeps_its_points_and_exits_3(tmp_path: Path) -> None:
    from .test_sweep import BENCH, SETS

    bench = tmp_path / "b.toml"
    bench.write_text(BENCH.format(**SETS["A"]))
    out = tmp_path / "r"
    # 450 KiB: the whole sweep needs 490 KB; before issue 14 this run died (exit 1 or 139)
    # with its file truncated and unreadable
    res = _labctl(450 * KIB, tmp_path, "sweep", "--bench", str(bench), "--out", str(out),
                  "--nominal", "--points", "9", "--window", "0.5")
    path = _only_run(out, "sweep")
    _one_storage_error(res, path)
    assert f"labctl sweep --resume {path}" in res.stderr
    rec = open_run(path)
    assert rec.status == "failed" and "no room" in rec.message
    pts = rec.data("points")
    n = len(pts["u"])
    assert 0 < n < 9 and np.array_equal(pts["index"], np.arange(n))
    assert np.isfinite(pts["speed"]).all()
    enc = rec.data("encoder")
    assert set(np.unique(enc["point"])) >= set(range(n))   # each kept point's raw log
    # space freed: the hint's command finishes the sweep from the kept points
    res = _labctl(resource.RLIM_INFINITY, tmp_path, "sweep", "--bench", str(bench), "--out",
                  str(out), "--resume", str(path), "--json")
    assert res.returncode == 0, res.stderr
    data = json.loads(res.stdout)
    assert data["points"] == 9 and data["resumed_points"] == n


# calibrate at 240 KiB: the whole run needs 250 KB, and before issue 14 it crashed; at
# 300 KiB every capture fits (their chunks come with the first), the verification's NXdata
# does not. map at 1350 KiB: the maps fit, their 1.4 MB CSV table does not (exit 1 before).
@pytest.mark.parametrize(("command", "limit_kib"),
                         [("calibrate", 240), ("calibrate", 300), ("map", 1350)])
def test_calibrate_and_map_on_a_full_disk_exit_3(tmp_path: Path, command: str,
                                                  limit_kib: int) -> None:
    out = tmp_path / "r"
    res = _labctl(limit_kib * KIB, tmp_path, command, "--out", str(out))
    path = _only_run(out, command)
    if command == "map":   # the run file holds the maps; a 1.4 MB figure table did not fit
        assert res.returncode == 3 and "cannot write" in res.stderr and ".csv" in res.stderr
        assert "Traceback" not in res.stderr and "internal error" not in res.stderr
    else:
        _one_storage_error(res, path)
    rec = open_run(path)
    assert rec.status == "failed"
    if command == "map":
        assert rec.data("twr_map")["twr"].shape == (181, 181)
    elif limit_kib == 300:   # the search's 9 captures and the verification's, all whole
        caps = rec.data("captures")
        assert len(caps["twr"]) > 9 and np.isfinite(caps["twr"]).all()
        assert np.isfinite(caps["x"]).all() and "no room" in rec.message
    assert not [f for f in out.glob("*.csv") if f.stat().st_size >= limit_kib * KIB]


def test_a_full_disk_leaves_the_outputs_off(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                            ) -> None:
    """In process, the limit planted in the store's view: the emulator's truth after."""
    from labctl.core.errors import StorageError
    from labctl.core.store import space
    from labctl.core.store.writer import RunStore
    from labctl.core.wavemap import EQ27
    from procedures.sweep import SweepParams, sweep

    from .test_calibrate import emulated
    from .test_sweep import BENCH, SETS

    params = SweepParams(points=7, freq_hz=28000.0, window_s=0.5)
    with pytest.raises(StorageError, match="no room"):
        with emulated(BENCH.format(**SETS["A"]), tmp_path) as (bench, handle):
            bench.fpga.load_calibration({"line": {"s2": EQ27.s2, "c2": EQ27.c2,
                                                  "s3": EQ27.s3, "c3": EQ27.c3}})
            run = RunStore(tmp_path).create("sweep", params={}, bench={},
                                            bench_id=bench.bench_id)
            monkeypatch.setattr(space, "_limit_bytes", lambda: 350.0 * KIB)
            with run:
                sweep(bench, run, params)
    truth = handle.truth()
    assert not truth["outputs_enabled"] and not truth["amplifiers_enabled"]
    assert open_run(run.path).status == "failed"
