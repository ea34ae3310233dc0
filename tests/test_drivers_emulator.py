"""Every driver command against the emulator, over a real pty and over socket://, with the
emulator's truth API as the judge (outputs, amplifiers, drive, waves); injected faults;
the watchdog with and without the Bench's keep-alive; a second process refused.
"""

from __future__ import annotations

import math
import subprocess
import sys
import time

import numpy as np
import pytest

from drivers import protocol as P
from drivers.amplifiers import AmplifierFault
from drivers.bench import SerialBench
from drivers.encoder import Encoder
from drivers.fpga import LoopSettings
from labctl.cli.benchctx import current_calibration
from labctl.core.benchstate import BenchState
from labctl.core.config import BUILTIN_BENCH, load_bench_file
from labctl.core.errors import HardwareError

from .conftest import ROOT

emulator = pytest.importorskip("sim.emulator")

LINE = {"s2": 0.4, "c2": 1.0, "s3": 0.4, "c3": 1.0}


@pytest.fixture(scope="module")
def loaded():
    return load_bench_file(BUILTIN_BENCH)


@pytest.fixture(params=["pty", "tcp"])
def emu(request, loaded):
    h = emulator.start_emulator(loaded.emulator, loaded.config.stator, port=request.param)
    yield h
    h.stop()


def open_on(h, loaded, tmp_path, **kw) -> SerialBench:
    kw.setdefault("lock_dir", tmp_path)
    kw.setdefault("timeout", 0.5)
    return SerialBench(loaded.config, fpga_url=h.url, **kw)


def test_every_driver_command_against_the_emulator(emu, loaded, tmp_path) -> None:
    h = emu
    BenchState(tmp_path / "runs", h.serial_number).set(
        "calibration", {"line": LINE, "amplitudes": [0.5, 0.5, 0.5]}, source=tmp_path / "c.h5")
    with open_on(h, loaded, tmp_path) as bench:
        bench.load_calibration(current_calibration(bench, tmp_path / "runs"))
        f = bench.fpga
        assert bench.bench_id == h.serial_number == loaded.emulator.bench_id
        assert f.identity.proto_major == P.PROTOCOL_MAJOR and f.n_channels == 3
        assert bench.calibration is not None and f.status().path_crc == f.path_crc != 0
        f.watchdog_s = 1.5
        assert f.watchdog_s == 1.5
        f.frequency_hz = 28000.0
        assert f.frequency_hz == 28000.0
        amps = bench.amplifiers
        amps.enable()
        assert amps.enabled and h.truth()["amplifiers_enabled"]
        assert [c.channel for c in amps.status().channels] == [1, 2, 3]
        assert amps.clear_faults() is False
        amps.enable()
        f.output_enable(True)
        assert h.truth()["outputs_enabled"] and f.outputs_enabled
        f.set_drive([0.5, 0.4, 0.3], [0.0, 2.0, 4.0])
        cap = f.capture_sensors(n_periods=280, repeats=4)
        assert cap.x.shape == (4, 3) and np.all(np.abs(cap.x) > 0)
        # sensors -> physical modal coordinates (Eq. 26, normalisation of docs/waves.md) vs truth
        from labctl.core.waves import physical_modal_from_sensors, wave_amplitudes

        C, S = physical_modal_from_sensors(cap.mean, 11)[:2]
        af, ab = wave_amplitudes(C, S)
        tr = h.truth()
        scale = max(abs(tr["A_f"]), abs(tr["A_b"]))
        assert abs(af - tr["A_f"]) < 0.05 * scale and abs(ab - tr["A_b"]) < 0.05 * scale
        f.ramp_to_u(0.0)
        f.set_u(0.0)
        assert f.status().drive_mode == P.DriveMode.PATH
        enc = bench.encoder
        pos = enc.read()
        assert pos.encoder_ok and pos.theta_rad == pytest.approx(pos.counts * 2 * math.pi
                                                                 / f.encoder_cpr)
        log = enc.capture(1000.0, 0.2)
        assert len(log.t_s) == 200 and np.all(np.diff(log.t_s) > 0)
        assert np.abs(log.theta_rad - h.truth()["angle_rad"]).min() < 0.05
        ml = f.modulate(0.0, 0.1, 2.0, 0.5, log_every=10)
        assert len(ml.t_s) == 50
        tt = ml.t_s - ml.t_s[0]
        np.testing.assert_allclose(ml.u, 0.1 * np.sin(2 * math.pi * 2.0 * tt), atol=0.02)
        f.configure_loop(LoopSettings.from_controller(loaded.config.controller))
        rl = f.run_loop([(0.0, 0.0), (0.05, 0.0), (0.05, 0.2)], duration_s=0.5, log_every=10)
        assert len(rl.t_s) == 50 and rl.ref_rad[-1] == pytest.approx(rl.ref_rad[0] + 0.2,
                                                                     abs=1e-3)
        cl = f.modulate(0.0, 0.05, 2.0, 0.2, closed_loop=True, log_every=10)
        assert len(cl.t_s) == 20
        # abort a long operation started by hand
        ack = f.transport.start("capture_encoder", rate_hz=100.0, duration_s=3600.0)
        ab = f.abort()
        assert ab["op_id"] == ack["op_id"]
        done = f.transport.wait_done(ack, check=False)
        assert done.status in (P.Status.ABORTED, P.Status.OK)
        f.ramp_to_zero()
        f.output_enable(False)
        assert not h.truth()["outputs_enabled"]
        f.output_enable(True)
        f.set_drive([0.2, 0.2, 0.2], [0, 2, 4])
    tr = h.truth()
    assert not tr["outputs_enabled"] and not tr["amplifiers_enabled"]


def test_injected_faults_are_detected(emu, loaded, tmp_path) -> None:
    h = emu
    with open_on(h, loaded, tmp_path, keepalive=False) as bench:
        f = bench.fpga
        f.frequency_hz = 28e3
        h.faults.drop_replies(1)
        assert f.status().freq_hz == 28e3               # idempotent: recovered by a retry
        assert f.transport.stats["retries"] >= 1
        bench.amplifiers.enable()
        h.faults.amp_fault(2, "overcurrent")
        with pytest.raises(AmplifierFault, match="channel 2: over-current"):
            bench.amplifiers.check()
        with pytest.raises(AmplifierFault, match="channel 2"):
            bench.amplifiers.enable()
        h.faults.encoder_loss(True)
        with pytest.raises(HardwareError, match="encoder"):
            Encoder(f).capture(100.0, 0.5)
        h.faults.encoder_loss(False)


def test_watchdog_trips_without_keepalive_and_not_with_it(loaded, tmp_path) -> None:
    h = emulator.start_emulator(loaded.emulator, loaded.config.stator, port="tcp")
    try:
        for keep in (True, False):
            with open_on(h, loaded, tmp_path, keepalive=keep, watchdog_s=0.2) as bench:
                bench.amplifiers.enable()
                bench.fpga.frequency_hz = 28e3
                bench.fpga.output_enable(True)
                time.sleep(0.6)
                assert h.truth()["outputs_enabled"] is keep
                st = bench.fpga.status()
                assert st.watchdog_tripped is (not keep)
    finally:
        h.stop()


CHILD = """
import sys
from drivers.transport import Transport
from labctl.core.errors import HardwareError
try:
    Transport(sys.argv[1])
except HardwareError as exc:
    print(type(exc).__name__, exc)
    sys.exit(exc.exit_code)
print("opened")
"""


def test_second_process_cannot_open_the_emulators_pty(loaded, tmp_path) -> None:
    h = emulator.start_emulator(loaded.emulator, loaded.config.stator, port="pty")
    try:
        with open_on(h, loaded, tmp_path, keepalive=False, lock_dir="/tmp"):
            r = subprocess.run([sys.executable, "-c", CHILD, h.url], cwd=ROOT,
                               capture_output=True, text=True, timeout=30)
        assert r.returncode == 3, r.stdout + r.stderr
        assert "PortBusyError" in r.stdout and h.url in r.stdout
    finally:
        h.stop()
