"""The emulator over a real pty and over socket://: every command, the state machine, faults,
the watchdog, pacing, and `labctl emulate` in a subprocess. Raw Transport requests only."""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from drivers import codec as C
from drivers import protocol as P
from drivers.framing import encode_frame
from drivers.transport import LinkError, Transport
from labctl.core.config import parse_bench, resolve_bench
from sim.emulator import start_emulator
from tests.helpers.children import default_signals, ignore_sigint

ROOT = Path(__file__).resolve().parents[1]
FAST = 1.0   # reply timeout; generous: a loaded machine delays the pty
ST = P.Status
FORWARD = [0.0, 1.462 * np.pi, 0.629 * np.pi]      # k = 11, gains 1, 0.8, 0.6: forward


def bench():
    b = resolve_bench(None)
    return b.emulator, b.config.stator


@pytest.fixture(params=["pty", "tcp"])
def emu(request):
    spec, stator = bench()
    with start_emulator(spec, stator, port=request.param) as h:
        yield h


@pytest.fixture
def tcp_emu():
    spec, stator = bench()
    with start_emulator(spec, stator, port="tcp") as h:
        yield h


def connect(h, tmp_path, **kw) -> Transport:
    return Transport(h.url, timeout=kw.pop("timeout", FAST), lock_dir=tmp_path, **kw)


def drive_on(t: Transport, amp: float = 0.5, phases=FORWARD) -> None:
    t.request("set_frequency", freq_hz=28035.0)
    t.request("amp_enable", enable=1)
    t.request("set_drive", ramp_s=0.0, channels=[(amp, p) for p in phases])
    t.request("output_enable", enable=1)


def path_points(n_points: int = 21):
    """The Eq. 27 line (phi2 = pi/3 u + pi, phi3 = -pi/3 u + pi), amplitude 0.5."""
    us = np.linspace(-1, 1, n_points)
    return [(0.5, ph) for u in us for ph in (0.0, np.pi / 3 * u + np.pi, -np.pi / 3 * u + np.pi)]


def read_all(t: Transport, cmd: str, op_id: int, total: int, key: str):
    got: list = []
    while len(got) < total:
        r = t.request(cmd, op_id=op_id, offset=len(got), count=65536)
        got.extend(list(r[key]))
    return got


# ------------------------------------------------------------------ every command

def test_every_command_over_pty_and_tcp(emu, tmp_path) -> None:
    used: set[str] = set()
    with connect(emu, tmp_path) as t:
        orig = t.request

        def request(cmd, /, **kw):
            used.add(cmd)
            return orig(cmd, **kw)

        t.request = request  # type: ignore[method-assign]
        ident = t.request("identify")
        assert ident["serial"] == emu.serial_number == resolve_bench(None).emulator.bench_id
        assert ident["model"] == "labctl-emu" and ident["encoder_cpr"] == 16384
        # 1.1: loop_rest, op_watchdog, track
        assert ident["capabilities"] == 255 and ident["n_channels"] == 3
        st0 = t.request("status")
        assert not st0["outputs_enabled"] and st0["op_state"] == 0 and st0["freq_hz"] == 0
        t.request("set_watchdog", timeout_s=30.0)
        assert t.request("abort")["was_running"] == 0
        drive_on(t)
        amps = t.request("amp_status")
        assert amps["enabled"] and amps["gain_v"] == 200.0
        assert list(amps["channels"]["voltage_v"]) == pytest.approx([100.0] * 3)
        crc = t.request("load_path", u_min=-1.0, u_max=1.0, n_points=21, n_channels=3,
                        points=path_points())["path_crc"]
        t.request("set_u", u=0.8)
        st = t.request("status")
        assert st["path_crc"] == crc and st["path_points"] == 21 and st["drive_mode"] == 1
        assert st["u"] == 0.8 and st["watchdog_s"] == 30.0 and st["outputs_enabled"]
        t.request("configure_loop", rate_hz=1000.0, kp=2.0, ki=0.5, kd=0.2, d_filter_hz=50.0,
                  antiwindup=1, kaw=0.0, u_min=-1.0, u_max=1.0, deadzone=0.0, dz_band=0.05,
                  kff_v=0.0, u_bias=0.0)
        t.request("configure_rest", rest_band=0.0, rest_exit=0.0, rest_still=0, nudge_rate=0.0,
                  brake_decel=0.0, brake_u=0.0, brake_hyst=1.0, end_mode=0,
                  settle_s=0.0)                 # protocol 1.0's law and loop end
        pos0 = t.request("get_position")
        assert pos0["encoder_ok"]
        # the tracker (capability 128): on, one capture tracked, off
        coefs = [(1.0, 0.0, 1e-6, 0.0)] * 3 + [(0.0, 1.0, 0.0, 1e-6)] * 3
        trk = dict(ref_hz=28035.0, range_hz=50.0, slew_hz_per_s=5.0, kp=4.0, ki=4.0,
                   n_periods=128, min_ratio=0.0, hbw1_hz=20.0, hbw2_hz=20.0, detune1=0.5,
                   detune2=-0.5)
        t.request("configure_tracking", enable=1, coefs=coefs, **trk)
        t.run("capture_sensors", n_periods=2800, repeats=1)
        ts = t.request("track_status")
        assert ts["state"] == 1 and ts["updates"] >= 20 and ts["ref_hz"] == 28035.0
        t.request("configure_tracking", enable=0, coefs=[], **trk)
        assert t.request("track_status")["state"] == 0
        t.request("set_frequency", freq_hz=28035.0)
        # long operations: capture_sensors, capture_encoder, modulate, run_loop
        used.update(["capture_sensors", "capture_encoder", "modulate", "run_loop"])
        ack, done = t.run("capture_sensors", n_periods=280, repeats=4)
        assert ack["records"] == 12 and ack["duration_s"] == pytest.approx(4 * 280 / 28035.0)
        assert done.ok and done["records"] == 12 and done.clock_ns >= done["t_start_ns"]
        x = read_all(t, "read_sensors", ack["op_id"], 12, "x")
        assert all(1e-8 < abs(v) < 1e-5 for v in x)
        ack, done = t.run("capture_encoder", rate_hz=5000.0, duration_s=0.5)
        log = read_all(t, "read_encoder_log", ack["op_id"], 2500, "records")
        assert len(log) == ack["records"] == 2500
        dt = np.diff([r[0] for r in log])
        assert np.all(dt == pytest.approx(2e5, abs=1))             # 5 kHz, ns
        ack, done = t.run("modulate", u0=0.0, amp_u=0.5, freq_hz=2.0, closed_loop=0,
                          duration_s=1.0, log_every=10)
        rec = read_all(t, "read_loop_log", ack["op_id"], ack["records"], "records")
        assert len(rec) == 100
        u = np.array([r[3] for r in rec])
        tt = (np.array([r[0] for r in rec]) - rec[0][0]) * 1e-9
        assert u == pytest.approx(0.5 * np.sin(2 * np.pi * 2.0 * tt), abs=1e-9)
        ack, done = t.run("run_loop", duration_s=2.0, log_every=5, relative=1,
                          reference=[(0.0, 0), (0.2, 0), (0.2, 500)])
        rec = read_all(t, "read_loop_log", ack["op_id"], ack["records"], "records")
        assert len(rec) == 400 and rec[-1][1] - rec[0][1] == 500
        t.request("amp_enable", enable=0)
        assert t.request("amp_clear_faults")["faults_left"] == 0
        t.request("output_enable", enable=0)
    assert used >= {c for c, cmd in P.COMMANDS.items() if cmd.kind != P.E}


# ------------------------------------------------------------------ state machine

def test_long_operation_state_machine(tcp_emu, tmp_path) -> None:
    with connect(tcp_emu, tmp_path) as t:
        with pytest.raises(P.DeviceError, match="NOT_READY"):
            t.start("capture_sensors", n_periods=10, repeats=1)
        with pytest.raises(P.DeviceError, match="NOT_READY"):
            t.request("output_enable", enable=1)
        with pytest.raises(P.DeviceError, match="NOT_READY"):
            t.request("set_u", u=0.0)
        drive_on(t)
        with pytest.raises(P.DeviceError, match="NOT_READY.*path"):
            t.start("run_loop", duration_s=1.0, log_every=1, relative=1,
                    reference=[(0.0, 0)])
        with pytest.raises(P.DeviceError, match="TOO_LARGE"):
            t.start("capture_sensors", n_periods=10_000_000, repeats=100)
        # a long capture (600 s of device time), paced to the wall clock so that it is
        # still running whatever the machine's speed (the plant kernel computes it in
        # 0.2-0.4 s): answers status/abort while it runs
        tcp_emu.device.realtime = True
        ack = t.start("capture_encoder", rate_hz=10.0, duration_s=600.0)
        st = t.request("status")
        assert st["op_state"] == P.OpState.RUNNING and st["op_id"] == ack["op_id"]
        assert st["op_seq"] == ack.seq
        for cmd, kw in [("set_frequency", {"freq_hz": 28e3}), ("set_u", {"u": 0.1}),
                        ("configure_loop", dict(rate_hz=1000.0, kp=0, ki=0, kd=0,
                                                d_filter_hz=10.0, antiwindup=0, kaw=0,
                                                u_min=-1.0, u_max=1.0, deadzone=0,
                                                dz_band=0.1, kff_v=0, u_bias=0)),
                        ("capture_sensors", {"n_periods": 1, "repeats": 1})]:
            with pytest.raises(P.DeviceError, match="BUSY"):
                t.request(cmd, **kw)
        with pytest.raises(P.DeviceError, match="NO_DATA"):
            t.request("read_encoder_log", op_id=ack["op_id"], offset=0, count=10)
        assert t.request("get_position")["encoder_ok"]
        ab = t.request("abort")
        assert ab["was_running"] and ab["op_id"] == ack["op_id"]
        done = t.wait_done(ack, check=False)
        assert done.status == ST.ABORTED and 0 < done["records"] < 6000
        part = t.request("read_encoder_log", op_id=ack["op_id"], offset=0, count=10)
        assert part["total"] == done["records"]
        with pytest.raises(P.DeviceError, match="NO_DATA"):
            t.request("read_sensors", op_id=ack["op_id"], offset=0, count=1)
        # output_enable(0) ends an operation with ABORTED
        ack = t.start("capture_encoder", rate_hz=10.0, duration_s=600.0)
        t.request("output_enable", enable=0)
        assert t.wait_done(ack, check=False).status == ST.ABORTED
        tcp_emu.device.realtime = False
        # clocks are monotonic, and the device clock is emulated time
        c1 = t.request("status").clock_ns
        ack, done = t.run("capture_encoder", rate_hz=100.0, duration_s=30.0)
        assert done.clock_ns - done["t_start_ns"] == pytest.approx(30e9, rel=1e-6), (
            done.clock_ns, done["t_start_ns"])
        assert t.request("status").clock_ns >= done.clock_ns > c1


def test_versions_and_malformed_requests(tcp_emu, tmp_path) -> None:
    with connect(tcp_emu, tmp_path) as t:
        t.request("identify")
        raw = bytearray(C.encode_request("status", 77))
        raw[0] = 2                                      # protocol major 2
        t.port.write(encode_frame(bytes(raw)))
        ident = bytearray(C.encode_request("identify", 78))
        ident[0] = 9
        t.port.write(encode_frame(bytes(ident)))
        t.port.write(encode_frame(C.encode_request("status", 79) + b"\x01"))
        got = {}
        deadline = time.monotonic() + 2
        while len(got) < 3 and time.monotonic() < deadline:
            for payload in t._feed(t._read(0.2)):
                h = C.peek_header(payload)
                got[h.seq] = h.status
        assert got == {77: ST.BAD_VERSION, 78: ST.OK, 79: ST.BAD_LENGTH}


# ------------------------------------------------------------------ faults

@pytest.mark.parametrize("port", ["pty", "tcp"])
def test_corrupt_replies_are_detected_and_retried(port, tmp_path) -> None:
    spec, stator = bench()
    with start_emulator(spec, stator, port=port) as h, connect(h, tmp_path, retries=8) as t:
        h.faults.corrupt_rate = 0.004     # ~30 % of 90-byte identify replies hit
        for _ in range(10):
            assert t.request("identify")["serial"] == h.serial_number
        assert t.stats["bad_frames"] >= 1 and t.stats["retries"] >= 1
        h.faults.corrupt_rate = 0.0


def test_dropped_and_delayed_replies(tcp_emu, tmp_path) -> None:
    with connect(tcp_emu, tmp_path) as t:
        tcp_emu.faults.drop_replies(1)
        assert t.request("get_position").ok and t.stats["retries"] == 1
        tcp_emu.faults.delay_s = 1.5 * FAST          # every reply now comes too late
        with pytest.raises(LinkError, match="after 3 attempts: no reply to status within"):
            t.request("status")
        tcp_emu.faults.delay_s = 0.0
        assert t.stats["retries"] == 3
        # the late replies arrive now and are recognised as stale
        assert t.request("status").ok and t.stats["stale_replies"] >= 1
        # a lost op_done is recovered from status
        t.request("set_frequency", freq_hz=28e3)
        tcp_emu.faults.drop_events(1)
        ack, done = t.run("capture_sensors", n_periods=100, repeats=1)
        assert done.ok and t.stats["events_recovered"] == 1
        # a long operation whose ACK is lost: not resent, recovered from status
        tcp_emu.faults.drop_replies(1)
        ops = tcp_emu.device.stats["ops"]
        ack = t.start("capture_sensors", n_periods=100, repeats=1)
        assert t.stats["acks_recovered"] == 1 and tcp_emu.device.stats["ops"] == ops + 1
        assert t.wait_done(ack).ok


@pytest.mark.parametrize("port", ["pty", "tcp"])
def test_disconnect_is_detected(port, tmp_path) -> None:
    spec, stator = bench()
    with start_emulator(spec, stator, port=port) as h:
        with connect(h, tmp_path) as t:
            assert t.request("identify").ok
            h.faults.disconnect_after(1)
            assert t.request("status").ok
            with pytest.raises(LinkError):
                t.request("status")
        if port == "tcp":                  # the device survives; the next client is served
            with connect(h, tmp_path) as t:
                assert t.request("identify").ok
        else:
            h._thread.join(2)
            assert not h.running


@pytest.mark.parametrize("kind,field", [("overcurrent", "over_current"), ("dead", "dead"),
                                        ("trip", "tripped")])
def test_amplifier_faults_reported(tcp_emu, tmp_path, kind, field) -> None:
    with connect(tcp_emu, tmp_path) as t:
        drive_on(t)
        t.request("load_path", u_min=-1.0, u_max=1.0, n_points=21, n_channels=3,
                  points=path_points())
        t.request("set_u", u=0.0)
        tcp_emu.device.realtime = True          # still running when the fault comes
        ack = t.start("modulate", u0=0.0, amp_u=0.2, freq_hz=1.0, closed_loop=0,
                      duration_s=600.0, log_every=100)
        tcp_emu.faults.amp_fault(2, kind)
        done = t.wait_done(ack, check=False)
        assert done.status == ST.AMP_FAULT
        ch = t.request("amp_status")["channels"]
        assert ch[field][1] == 1 and ch[field][0] == 0 and ch[field][2] == 0
        assert ch["current_a"][1] == 0.0 and ch["current_a"][0] > 0
        assert tcp_emu.truth()["channel_mask"] == [1.0, 0.0, 1.0]
        left = t.request("amp_clear_faults")["faults_left"]
        assert left == (kind == "dead")
        t.request("amp_enable", enable=1)          # a dead channel is no latched fault
        if kind != "dead":
            tcp_emu.faults.amp_fault(1, kind)
            with pytest.raises(P.DeviceError, match="AMP_FAULT"):
                t.request("amp_enable", enable=1)


def test_encoder_loss_stops_the_loop(tcp_emu, tmp_path) -> None:
    with connect(tcp_emu, tmp_path) as t:
        drive_on(t)
        t.request("load_path", u_min=-1.0, u_max=1.0, n_points=21, n_channels=3,
                  points=path_points())
        tcp_emu.device.realtime = True          # still running when the encoder goes
        ack = t.start("run_loop", duration_s=600.0, log_every=10, relative=1,
                      reference=[(0.0, 0)])
        tcp_emu.faults.encoder_loss(True)
        done = t.wait_done(ack, check=False)
        assert done.status == ST.ENCODER_LOST
        st = t.request("status")
        assert not st["outputs_enabled"] and not st["encoder_ok"]
        assert t.request("get_position")["encoder_ok"] == 0
        assert not tcp_emu.truth()["outputs_enabled"]
        t.request("output_enable", enable=1)
        with pytest.raises(P.DeviceError, match="NOT_READY.*encoder"):
            t.start("run_loop", duration_s=1.0, log_every=1, relative=1,
                    reference=[(0.0, 0)])
        tcp_emu.faults.encoder_loss(False)
        assert t.request("get_position")["encoder_ok"]


def test_watchdog_turns_outputs_off_and_long_operations_hold_it(tmp_path) -> None:
    """A firmware without capability op_watchdog (the one with it: test_watchdog_ops.py)."""
    spec, stator = bench()
    firmware = {**spec.params.get("firmware", {}), "op_watchdog": False}
    spec = dataclasses.replace(spec, params={**spec.params, "firmware": firmware})
    with start_emulator(spec, stator, port="tcp", realtime=True) as h, \
            connect(h, tmp_path) as t:
        drive_on(t)
        t.request("set_watchdog", timeout_s=0.15)
        # a 0.4 s operation in real time: no traffic, but the watchdog is held
        t0 = time.monotonic()
        ack = t.start("capture_encoder", rate_hz=100.0, duration_s=0.4)
        time.sleep(0.25)
        assert h.truth()["outputs_enabled"]
        done = t.wait_done(ack)
        assert time.monotonic() - t0 >= 0.4 and done.ok        # paced to the wall clock
        assert t.request("status")["outputs_enabled"]
        time.sleep(0.4)                                          # now silence
        st = t.request("status")
        assert st["watchdog_tripped"] and not st["outputs_enabled"]
        truth = h.truth()
        assert not truth["amplifiers_enabled"] and truth["channel_mask"] == [0.0] * 3
        t.request("load_path", u_min=-1.0, u_max=1.0, n_points=21, n_channels=3,
                  points=path_points())
        with pytest.raises(P.DeviceError, match="WATCHDOG"):
            t.start("modulate", u0=0.0, amp_u=0.1, freq_hz=1.0, closed_loop=0,
                    duration_s=0.1, log_every=1)
        t.request("set_watchdog", timeout_s=30.0)
        t.request("output_enable", enable=1)
        assert not t.request("status")["watchdog_tripped"]


# ------------------------------------------------------------------ physics through the wire

def test_sensor_capture_over_the_wire_matches_truth(tcp_emu, tmp_path) -> None:
    """Eq. 26 on the captured X, rescaled to physical metres, vs the true A_f, A_b."""
    from labctl.core.waves import physical_modal_from_sensors, wave_amplitudes

    with connect(tcp_emu, tmp_path) as t:
        t.request("set_watchdog", timeout_s=30.0)
        drive_on(t)
        t.run("capture_encoder", rate_hz=10.0, duration_s=0.3)   # let the ring settle
        ack, _ = t.run("capture_sensors", n_periods=2000, repeats=1)
        x = t.request("read_sensors", op_id=ack["op_id"], offset=0, count=3)["x"]
        truth = tcp_emu.truth()
        C, S, _ = physical_modal_from_sensors(x, 11)
        af, ab = wave_amplitudes(C, S)
        scale = abs(truth["A_f"]) + abs(truth["A_b"])
        assert abs(af - truth["A_f"]) < 0.02 * scale and abs(ab - truth["A_b"]) < 0.02 * scale
        assert abs(truth["A_f"]) > abs(truth["A_b"])            # the FORWARD phases


def test_encoder_counts_over_the_wire(tcp_emu, tmp_path) -> None:
    with connect(tcp_emu, tmp_path) as t:

        def put(d):
            d.plant.th1 = d.plant.th2 = 3 * 2 * math.pi + 100.5 * 2 * math.pi / 16384

        tcp_emu.call(put)
        tcp_emu.device.idle = "frozen"
        assert t.request("get_position")["counts"] == 3 * 16384 + 100


# ------------------------------------------------------------------ labctl emulate

@pytest.mark.parametrize(("inherited", "sig", "code"), [
    (default_signals, signal.SIGINT, 130),
    (ignore_sigint, signal.SIGINT, 130),      # a background job of a script: SIGINT ignored
    (default_signals, signal.SIGTERM, 143)])
def test_labctl_emulate_subprocess_serves_and_stops_on_sigint(tmp_path, inherited, sig,
                                                              code) -> None:
    """A server installs its own SIGINT handler: it stops however it was started."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "labctl", "emulate", "--port", "tcp"],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env, preexec_fn=inherited)
    try:
        url = proc.stdout.readline().strip()
        assert url.startswith("socket://127.0.0.1:"), proc.stderr.read()
        with Transport(url, timeout=2.0, lock_dir=tmp_path) as t:
            assert t.request("identify")["serial"] == resolve_bench(None).emulator.bench_id
        proc.send_signal(sig)
        rc = proc.wait(timeout=20)
        errs = proc.stderr.read()
        assert rc == code, errs
        assert "emulator stopped" in errs and "Traceback" not in errs
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_labctl_emulate_refuses_a_real_bench(tmp_path, labctl) -> None:
    f = tmp_path / "real.toml"
    f.write_text('[ports]\nfpga = "/dev/ttyUSB0"\n')
    r = labctl("emulate", "--bench", str(f), cwd=tmp_path)
    assert r.returncode == 2 and "real bench" in r.stderr


def test_planted_spec_reaches_the_device() -> None:
    text = ("[stator]\nk = 11\n[emulator]\nseed = 3\n[emulator.rotor]\nc1_Nms = 2e-5\n"
            "[emulator.faults]\ndead_channel = 3\n")
    b = parse_bench(text, "t")
    with start_emulator(b.emulator, b.config.stator, port="tcp") as h:
        tr = h.truth()
        assert tr["params"]["c1"] == 2e-5 and tr["amp_faults"]["dead"] == [False, False, True]
        assert h.serial_number == b.emulator.bench_id


def test_power_up_loop_settings_are_the_drivers_defaults(tcp_emu) -> None:
    """One source for the loop's defaults: the device powers up with looplaw.POWER_UP, the
    driver's LoopSettings() sends the same, and they are exactly the configure_loop fields."""
    from dataclasses import asdict

    from drivers.fpga import LoopSettings
    from drivers.looplaw import POWER_UP

    assert asdict(LoopSettings()) == dict(POWER_UP)
    assert tuple(POWER_UP) == P.command("configure_loop").request.names
    C.encode_request("configure_loop", 1, **POWER_UP)         # valid on the wire
    assert tcp_emu.call(lambda d: d.loop) == dict(POWER_UP)


def test_settle_until_still_waits_bench_time_and_gives_up_at_its_limit(tcp_emu) -> None:
    def spin(d) -> None:
        d.plant.w1 = d.plant.w2 = 3.0        # a rotor let go spinning: friction stops it
        d.plant.stuck1 = d.plant.stuck2 = False

    tcp_emu.call(spin)
    t0 = tcp_emu.truth()["time_s"]
    with pytest.raises(AssertionError, match="did not come to rest within 0.1 s"):
        tcp_emu.settle_until_still(still_s=0.5, timeout_s=0.1)
    waited = tcp_emu.settle_until_still(still_s=0.5)
    after = tcp_emu.truth()
    assert after["speed_rad_s"] == 0.0 and waited > 0.1
    # the waiting was bench time, to the step: the first call's 0.1 s and the second's
    # wait (the 0.5 s of stillness it required included)
    assert after["time_s"] - t0 == pytest.approx(0.1 + waited, abs=0.051)
