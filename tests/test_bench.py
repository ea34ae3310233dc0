"""The Bench: opening (identify, limits from the rack, calibration from the bench state),
keep-alive, trips, shutdown on exit / exception / SIGINT / SIGTERM, `labctl bench info/off`,
--wire-log, and a second process refused. Device: the FakeBoard of test_drivers over TCP.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from drivers import Bench
from drivers import protocol as P
from drivers.amplifiers import AmplifierFault
from drivers.bench import BenchTerminated, SerialBench, emergency_off
from drivers.fpga import ControlPath
from labctl.cli.benchctx import current_calibration
from labctl.core.benchstate import BenchState
from labctl.core.config import parse_bench
from labctl.core.errors import HardwareError, InputError

from .conftest import run_labctl
from .test_drivers import CPR, TcpBoard

LINE = {"s2": 0.4, "c2": 1.0, "s3": 0.4, "c3": 1.0}


def bench_toml(tmp_path: Path, fpga: str, amplifiers: str | None = None, limits: str = ""
               ) -> Path:
    text = f'name = "test bench"\n[ports]\nfpga = "{fpga}"\n'
    if amplifiers:
        text += f'amplifiers = "{amplifiers}"\n'
    if limits:
        text += f"[limits]\n{limits}\n"
    p = tmp_path / "bench.toml"
    p.write_text(text)
    return p


def config_for(tmp_path: Path, url: str, **kw):
    return parse_bench(bench_toml(tmp_path, url, **kw).read_text(), "bench.toml").config


@pytest.fixture
def srv():
    s = TcpBoard()
    s.board.realtime = True
    yield s
    s.close()


def open_bench(tmp_path: Path, srv: TcpBoard, **kw) -> SerialBench:
    cfg = config_for(tmp_path, srv.url)
    kw.setdefault("lock_dir", tmp_path)
    kw.setdefault("timeout", 0.3)
    return SerialBench(cfg, **kw)


def drive_on(bench: SerialBench) -> None:
    bench.amplifiers.enable()
    bench.fpga.frequency_hz = 28e3
    bench.fpga.output_enable(True)
    bench.fpga.set_drive([0.5, 0.4, 0.3], [0.0, 2.0, 4.0])


def test_open_identifies_loads_calibration_and_leaves_safe(tmp_path, srv) -> None:
    state = BenchState(tmp_path / "runs", "FAKE-0001")
    state.set("calibration", {"line": LINE, "amplitudes": [0.5, 0.4, 0.3]},
              source=tmp_path / "runs" / "cal.h5")
    with open_bench(tmp_path, srv, keepalive=False) as bench:
        bench.load_calibration(current_calibration(bench, tmp_path / "runs"))
        assert isinstance(bench, Bench)
        assert bench.bench_id == "FAKE-0001"
        want = ControlPath.from_calibration({"line": LINE, "amplitudes": [0.5, 0.4, 0.3]}, 3)
        assert srv.board.path_crc == want.crc() == bench.fpga.path_crc
        assert bench.calibration["source"].endswith("cal.h5")
        assert bench.limits.gain_v == 200.0 and srv.board.watchdog_s == 2.0
        drive_on(bench)
        assert srv.board.outputs and srv.board.amp_on
        info = bench.info()
        assert info["fpga"]["serial"] == "FAKE-0001" and info["fpga"]["protocol"] == "1.0"
        assert info["amplifiers"]["shared_with_fpga"] and len(info["amplifiers"]["channels"]) == 3
        assert info["encoder"]["counts"] == -5
        assert info["encoder"]["angle_rad"] == pytest.approx(-5 * 2 * math.pi / CPR)
        assert info["calibration"]["path_crc"] == f"{want.crc():08x}"
        json.dumps(info)
        n = len(srv.board.requests)
    names = [r.name for r in srv.board.requests[n:]]
    # shutdown: abort, ramp (set_drive to zero, device-timed, status polls), off, amps off
    assert names[0] == "abort" and names[1] == "set_drive" and names[-2:] == [
        "output_enable", "amp_enable"]
    last_drive = [r for r in srv.board.requests[n:] if r.name == "set_drive"][-1]
    np.testing.assert_array_equal(last_drive["channels"]["amplitude"], 0.0)
    assert last_drive["ramp_s"] == pytest.approx(0.5 / 5.0)
    assert not srv.board.outputs and not srv.board.amp_on


def test_no_calibration_loads_nothing_and_says_so(tmp_path, srv) -> None:
    with open_bench(tmp_path, srv, keepalive=False) as bench:
        assert current_calibration(bench, tmp_path / "runs") is None
        assert bench.calibration is None and srv.board.path is None
        assert any("no calibration" in n for n in bench.notes)
        with pytest.raises(InputError, match="no control path loaded"):
            bench.fpga.set_u(0.1)


def test_read_only_bench_reads_and_refuses_the_rest(tmp_path, srv) -> None:
    b = srv.board
    b.freq, b.outputs, b.amps = 28e3, True, np.array([0.2, 0.2, 0.2])
    with open_bench(tmp_path, srv, read_only=True) as bench:
        info = bench.info()
        assert info["fpga"]["status"]["outputs_enabled"]
        assert any("left as they are" in n for n in bench.notes)
        with pytest.raises(InputError, match="read-only"):
            bench.fpga.set_drive([0.1, 0.1, 0.1], [0, 0, 0])
    assert b.outputs                        # nothing ramped or switched off on close
    assert {r.name for r in b.requests} <= {"identify", "status", "amp_status", "get_position"}


def test_exception_inside_the_block_still_switches_off(tmp_path, srv) -> None:
    with pytest.raises(RuntimeError, match="procedure bug"), \
            open_bench(tmp_path, srv, keepalive=False) as bench:
        drive_on(bench)
        raise RuntimeError("procedure bug")
    assert not srv.board.outputs and not srv.board.amp_on


@pytest.mark.parametrize(("sig", "exc"), [(signal.SIGINT, KeyboardInterrupt),
                                          (signal.SIGTERM, BenchTerminated)])
def test_signals_switch_off_and_handlers_are_restored(tmp_path, srv, sig, exc) -> None:
    before = signal.getsignal(sig)
    with pytest.raises(exc), open_bench(tmp_path, srv, keepalive=False) as bench:
        drive_on(bench)
        assert signal.getsignal(sig) != before
        os.kill(os.getpid(), sig)
        time.sleep(2)          # the handler raises here, in the main thread
        pytest.fail("no signal")
    assert not srv.board.outputs and not srv.board.amp_on
    assert signal.getsignal(sig) == before
    if exc is BenchTerminated:
        assert issubclass(exc, SystemExit) and BenchTerminated().code == 143


def test_keepalive_traffic_and_overspeed_trip(tmp_path, srv) -> None:
    with open_bench(tmp_path, srv, watchdog_s=0.2) as bench:
        drive_on(bench)
        n = srv.board.count("get_position")
        time.sleep(0.3)                        # period 0.05 s
        assert srv.board.count("get_position") - n >= 3
        assert srv.board.count("amp_status") >= 3
        srv.board.speed_counts_s = 50.0 * CPR / (2 * math.pi)     # 50 rad/s > 30
        t_end = time.monotonic() + 2
        # the trip sends outputs off, then amplifiers off: wait for both (a loaded machine)
        while (srv.board.outputs or srv.board.amp_on) and time.monotonic() < t_end:
            time.sleep(0.01)
        assert not srv.board.outputs and not srv.board.amp_on     # tripped, no ramp
        with pytest.raises(HardwareError, match="over-speed"):
            bench.fpga.set_drive([0.1, 0.1, 0.1], [0, 0, 0])
        with pytest.raises(HardwareError, match="over-speed"):
            bench.check()
        bench.fpga.status()                                        # reads still work
        srv.board.speed_counts_s = 0.0


def test_amplifier_fault_seen_by_the_keepalive_names_the_channel(tmp_path, srv) -> None:
    with open_bench(tmp_path, srv, watchdog_s=0.2) as bench:
        drive_on(bench)
        srv.board.amp_faults = {2: "over_current"}
        t_end = time.monotonic() + 2
        while srv.board.outputs and time.monotonic() < t_end:
            time.sleep(0.01)
        assert not srv.board.outputs
        with pytest.raises(AmplifierFault, match="channel 2: over-current"):
            bench.fpga.capture_sensors(100)


def test_drive_left_on_by_someone_else_is_ramped_down_at_opening(tmp_path, srv) -> None:
    b = srv.board
    b.freq, b.outputs, b.amps = 28e3, True, np.array([0.7, 0.7, 0.7])
    with open_bench(tmp_path, srv, keepalive=False) as bench:
        assert not b.outputs
        first = [r for r in b.requests if r.name == "set_drive"][0]
        assert first["ramp_s"] == pytest.approx(1.0 / 5.0)       # from full scale
        assert any("were on at opening" in n for n in bench.notes)


def test_the_second_bench_on_a_port_is_refused(tmp_path, srv) -> None:
    with open_bench(tmp_path, srv, keepalive=False):
        with pytest.raises(HardwareError, match=r"FPGA \(ports.fpga\): port .* in use .*pid"):
            open_bench(tmp_path, srv, keepalive=False).open()


class Mute:
    """A TCP server that accepts and never answers."""

    def __init__(self) -> None:
        self.server = socket.create_server(("127.0.0.1", 0))
        self.url = f"socket://127.0.0.1:{self.server.getsockname()[1]}"
        self.conns: list[socket.socket] = []
        self._t = threading.Thread(target=self._accept, daemon=True)
        self._t.start()

    def _accept(self) -> None:
        while True:
            try:
                c, _ = self.server.accept()
            except OSError:
                return
            self.conns.append(c)

    def close(self) -> None:
        self.server.close()
        for c in self.conns:
            c.close()


def test_a_device_that_does_not_answer_is_named_with_its_port(tmp_path, srv) -> None:
    mute = Mute()
    try:
        cfg = config_for(tmp_path, srv.url, amplifiers=mute.url)
        with pytest.raises(HardwareError, match=f"amplifier rack on {mute.url} does not answer"):
            SerialBench(cfg, lock_dir=tmp_path, timeout=0.1, retries=0, keepalive=False).open()
        assert not srv.board.outputs      # the FPGA that did answer was left safe
        cfg = config_for(tmp_path, mute.url)
        with pytest.raises(HardwareError, match=f"the FPGA on {mute.url} does not answer"):
            SerialBench(cfg, lock_dir=tmp_path, timeout=0.1, retries=0, keepalive=False).open()
    finally:
        mute.close()


def test_emergency_off(tmp_path, srv) -> None:
    b = srv.board
    b.freq, b.outputs, b.amp_on = 28e3, True, True
    out = emergency_off(srv.url, lock_dir=tmp_path)
    assert out == {"fpga": {"port": srv.url, "outputs_enabled": False},
                   "amplifiers": {"port": srv.url, "enabled": False}, "stopped": []}
    assert [r.name for r in b.requests[:3]] == ["output_enable", "amp_enable", "abort"]
    with pytest.raises(HardwareError, match="bench off incomplete: FPGA"):
        emergency_off("/nonexistent/tty", lock_dir=tmp_path)
    with open_bench(tmp_path, srv, keepalive=False):
        with pytest.raises(HardwareError, match="in use by another") as info:
            emergency_off(srv.url, lock_dir=tmp_path)
        with pytest.raises(HardwareError, match="held by this very process"):
            emergency_off(srv.url, lock_dir=tmp_path, take_over=True)   # never itself
    assert f"kill -TERM {os.getpid()}" in info.value.hint


# ------------------------------------------------------------------ the CLI

def test_cli_bench_info_json_off_and_wire_log(tmp_path, srv) -> None:
    BenchState(tmp_path / "runs", "FAKE-0001").set("calibration", {"line": LINE},
                                                  source=tmp_path / "c.h5")
    toml = bench_toml(tmp_path, srv.url)
    wl = tmp_path / "wire.log"
    r = run_labctl("--wire-log", str(wl), "bench", "info", "--bench", str(toml), "--out",
                   str(tmp_path / "runs"), "--json", timeout=60)
    assert r.returncode == 0, r.stderr
    data = json.loads(r.stdout)
    assert data["bench_id"] == "FAKE-0001" and data["fpga"]["model"] == "fake-fpga"
    assert data["calibration"]["line"] == LINE
    assert data["amplifiers"]["channels"][0]["faults"] == []
    assert data["ports"]["fpga"] == srv.url
    lines = wl.read_text().splitlines()
    assert any(" TX " in ln and "request identify" in ln for ln in lines)
    assert any(" RX " in ln and "serial='FAKE-0001'" in ln for ln in lines)
    r = run_labctl("bench", "info", "--bench", str(toml), "--out", str(tmp_path / "runs"))
    assert r.returncode == 0 and "FAKE-0001" in r.stderr and "c.h5" in r.stderr
    srv.board.outputs, srv.board.amp_on, srv.board.freq = True, True, 28e3
    r = run_labctl("bench", "off", "--bench", str(toml), timeout=60)
    assert r.returncode == 0, r.stderr
    assert not srv.board.outputs and not srv.board.amp_on
    assert "outputs off" in r.stderr and "amplifiers disabled" in r.stderr


def test_cli_bench_info_names_the_silent_device(tmp_path) -> None:
    mute = Mute()
    try:
        r = run_labctl("bench", "info", "--bench", str(bench_toml(tmp_path, mute.url)),
                       timeout=60)
        assert r.returncode == 3, r.stderr
        assert f"the FPGA on {mute.url} does not answer" in r.stderr
        assert "Traceback" not in r.stderr
    finally:
        mute.close()


def test_cli_second_process_is_refused(tmp_path, srv) -> None:
    toml = bench_toml(tmp_path, srv.url)
    with open_bench(tmp_path, srv, keepalive=False, lock_dir="/tmp"):
        r = run_labctl("bench", "info", "--bench", str(toml), timeout=60)
    assert r.returncode == 3
    assert "in use by another labctl process" in r.stderr and f"pid {os.getpid()}" in r.stderr


def test_limits_are_read_from_the_toml(tmp_path, srv) -> None:
    cfg = config_for(tmp_path, srv.url, limits="max_drive = 0.3\nmax_slew_per_s = 1.0")
    with SerialBench(cfg, lock_dir=tmp_path, keepalive=False) as bench:
        assert bench.limits.max_drive == 0.3 and bench.limits.max_slew_per_s == 1.0
        bench.fpga.frequency_hz = 28e3
        bench.fpga.output_enable(True)
        with pytest.raises(InputError, match="exceeds the bench's limit"):
            bench.fpga.set_drive([0.31, 0, 0], [0, 0, 0])
        assert bench.fpga.set_drive([0.2, 0, 0], [0, 0, 0]) == pytest.approx(0.2)
    assert P.Status.OK == 0
