"""The Bench on the emulator from the outside: a subprocess running a long capture receives
SIGINT / SIGTERM and the emulator (started here, in the test process) then shows outputs off
and amplifiers disabled; `labctl bench info --json` and `bench off` on the built-in
emulated bench.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from labctl.core.config import BUILTIN_BENCH, load_bench_file
from tests.helpers.children import default_signals

from .conftest import ROOT, run_labctl

emulator = pytest.importorskip("sim.emulator")

CHILD = r"""
import sys
from pathlib import Path
from labctl.cli.benchctx import open_bench
from labctl.core.config import resolve_bench

loaded = resolve_bench(Path(sys.argv[1]))
try:
    with open_bench(loaded, out=Path(sys.argv[2]), wire_log=None) as (bench, info):
        bench.amplifiers.enable()
        bench.fpga.frequency_hz = 28000.0
        bench.fpga.output_enable(True)
        bench.fpga.set_drive([0.5, 0.4, 0.3], [0.0, 2.0, 4.0])
        print("capturing", flush=True)
        bench.fpga.capture_sensors(n_periods=28000 * 60)      # 60 s of device time
    print("finished", flush=True)
except KeyboardInterrupt:
    print("interrupted", flush=True)
    sys.exit(130)
"""


@pytest.mark.parametrize(("port", "sig", "code"), [("tcp", signal.SIGINT, 130),
                                                   ("pty", signal.SIGTERM, 143)])
def test_signal_during_a_long_capture_leaves_the_emulator_safe(tmp_path, port, sig, code
                                                               ) -> None:
    loaded = load_bench_file(BUILTIN_BENCH)
    h = emulator.start_emulator(loaded.emulator, loaded.config.stator, port=port,
                                realtime=True)
    try:
        toml = tmp_path / "bench.toml"
        toml.write_text(f'name = "via the emulator"\n[ports]\nfpga = "{h.url}"\n')
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        p = subprocess.Popen([sys.executable, "-c", CHILD, str(toml), str(tmp_path / "runs")],
                             cwd=ROOT, env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, preexec_fn=default_signals)
        try:
            line = p.stdout.readline()
            assert line.strip() == "capturing", line + p.stderr.read()
            tr = h.truth()
            assert tr["outputs_enabled"] and tr["amplifiers_enabled"]
            time.sleep(0.3)                      # inside the capture's wait
            p.send_signal(sig)
            out, errs = p.communicate(timeout=20)
        finally:
            if p.poll() is None:
                p.kill()
        assert p.returncode == code, out + errs
        tr = h.truth()
        assert not tr["outputs_enabled"] and not tr["amplifiers_enabled"]
        assert max(d["amplitude"] if isinstance(d, dict) else d for d in _amps(tr)) == 0.0
    finally:
        h.stop()


def _amps(truth: dict) -> list:
    """Per-channel drive amplitudes from the truth's ``drive`` entry (any reasonable form)."""
    d = truth.get("drive")
    if isinstance(d, dict):
        a = d.get("amplitude", d.get("amplitudes", [0.0]))
        return list(a)
    if isinstance(d, (list, tuple)):
        return [x.get("amplitude", 0.0) if isinstance(x, dict) else x for x in d]
    return [0.0]


def test_bench_info_json_and_off_on_the_builtin_emulated_bench(tmp_path) -> None:
    r = run_labctl("bench", "info", "--json", "--out", str(tmp_path / "runs"), cwd=tmp_path,
                   timeout=60)
    assert r.returncode == 0, r.stderr
    data = json.loads(r.stdout)
    bench_id = load_bench_file(BUILTIN_BENCH).emulator.bench_id
    assert data["bench_id"] == bench_id == data["fpga"]["serial"]
    assert data["emulated"] and data["fpga"]["protocol"] == "1.1"
    assert len(data["amplifiers"]["channels"]) == 3 and data["encoder"]["encoder_ok"]
    assert data["calibration"] is None
    assert "emulated bench" in r.stderr
    r = run_labctl("bench", "off", cwd=tmp_path, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "outputs off" in r.stderr and "amplifiers disabled" in r.stderr
    assert "starts an emulator of its own" in r.stderr


#: Requests that only read a device: all `labctl bench info` may send.
READ_ONLY = {"identify", "status", "amp_status", "get_position", "read_sensors",
             "read_encoder_log", "read_loop_log"}


def requests_sent(wire_log) -> list[str]:
    """Names of the requests a ``--wire-log`` file shows sent (TX lines)."""
    return [ln.split("| request ", 1)[1].split()[0] for ln in wire_log.read_text().splitlines()
            if " TX " in ln and "| request " in ln]


def test_bench_info_is_read_only_and_compares_the_calibration(tmp_path) -> None:
    from labctl.cli.benchctx import open_bench
    from labctl.core.benchstate import BenchState

    loaded = load_bench_file(BUILTIN_BENCH)
    line = {"s2": 0.4, "c2": 1.0, "s3": 0.4, "c3": 1.0}
    BenchState(tmp_path / "runs", loaded.emulator.bench_id).set(
        "calibration", {"line": line}, source=tmp_path / "cal.h5")
    wl = tmp_path / "info.log"
    r = run_labctl("--wire-log", str(wl), "bench", "info", "--json", "--out",
                   str(tmp_path / "runs"), cwd=tmp_path, timeout=60)
    assert r.returncode == 0, r.stderr
    sent = requests_sent(wl)
    assert "identify" in sent and "status" in sent
    assert set(sent) <= READ_ONLY, sent
    cal = json.loads(r.stdout)["calibration"]
    assert cal["line"] == line and cal["source"].endswith("cal.h5")
    assert cal["fpga_path_crc"] == "00000000" and cal["loaded"] is False
    # the same bench opened to drive it loads the calibration and writes: the check sees it
    wl2 = tmp_path / "drive.log"
    with open_bench(loaded, out=tmp_path / "runs", wire_log=wl2) as (bench, info):
        held = bench.describe_calibration(info["calibration_entry"])
    assert held["loaded"] and held["path_crc"] == cal["path_crc"]
    assert {"set_watchdog", "load_path"} <= set(requests_sent(wl2)) - READ_ONLY


def test_bench_load_calibration_loads_the_current_or_the_named_one(tmp_path) -> None:
    from labctl.core.benchstate import BenchState

    r = run_labctl("bench", "load-calibration", "--out", str(tmp_path / "runs"), cwd=tmp_path,
                   timeout=60)
    assert r.returncode == 2, r.stderr
    assert "has no calibration" in r.stderr and "--calibration RUN" in r.stderr
    assert "Traceback" not in r.stderr
    r = run_labctl("bench", "load-calibration", "--calibration", str(tmp_path / "nope.h5"),
                   cwd=tmp_path, timeout=60)
    assert r.returncode == 2 and "nope.h5" in r.stderr, r.stderr
    loaded = load_bench_file(BUILTIN_BENCH)
    line = {"s2": 0.4, "c2": 1.0, "s3": 0.4, "c3": 1.0}
    BenchState(tmp_path / "runs", loaded.emulator.bench_id).set(
        "calibration", {"line": line}, source=tmp_path / "cal.h5")
    wl = tmp_path / "load.log"
    r = run_labctl("--wire-log", str(wl), "bench", "load-calibration", "--json", "--out",
                   str(tmp_path / "runs"), cwd=tmp_path, timeout=60)
    assert r.returncode == 0, r.stderr
    cal = json.loads(r.stdout)["calibration"]
    assert cal["loaded"] and cal["fpga_path_crc"] == cal["path_crc"] != "00000000"
    assert cal["source"].endswith("cal.h5")
    assert "load_path" in requests_sent(wl)
    from labctl.core.store.writer import RunStore

    with RunStore(tmp_path / "other").create("calibrate") as run:
        run.provide("calibration", {"line": {"s2": 0.3, "c2": 1.0, "s3": 0.5, "c3": 1.0}})
    r = run_labctl("bench", "load-calibration", "--json", "--calibration", str(run.path),
                   "--out", str(tmp_path / "runs"), cwd=tmp_path, timeout=60)
    assert r.returncode == 0, r.stderr
    named = json.loads(r.stdout)["calibration"]
    assert named["loaded"] and named["source"] == str(run.path)
    assert named["path_crc"] != cal["path_crc"]  # not the bench state's one
