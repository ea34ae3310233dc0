"""The watchdog is armed while a long operation runs (capability ``op_watchdog``, 64).

Device side: the emulator's watchdog expires during an operation, which ends ``WATCHDOG``
with the outputs and amplifiers off; a firmware without the capability holds it (the
1.1 behaviour). Host side: the transport's wait for ``op_done`` feeds the watchdog (from
the Bench's keep-alive thread, which the wait no longer locks out, or itself), and on a
firmware without the capability captures and loop runs go as operations of at most 1 s.
The kill -9 cases are in tests/test_watchdog_kill.py.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest

import drivers.codec as C
import drivers.protocol as P
from drivers import LoopSettings, RestSettings, SerialBench
from drivers.fpga import UNGUARDED_CAPTURE_S, UNGUARDED_LOOP_S
from drivers.transport import Transport
from labctl.core.config import BUILTIN_BENCH, load_bench_file
from sim.emulator import start_emulator
from sim.fpga_device import Device

LOADED = load_bench_file(BUILTIN_BENCH)


def spec(op_watchdog: bool):
    s = LOADED.emulator
    firmware = {**s.params.get("firmware", {}), "op_watchdog": op_watchdog}
    return dataclasses.replace(s, params={**s.params, "firmware": firmware})


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _ask(dev: Device, cmd: str, seq: int, **fields) -> P.Message:
    out = [C.decode_reply(m) for m in dev.handle(C.encode_request(cmd, seq, **fields))]
    return out[0]


@pytest.mark.parametrize("op_watchdog", [True, False])
def test_device_watchdog_during_an_operation(op_watchdog: bool) -> None:
    clock = Clock()
    dev = Device(spec(op_watchdog).params, LOADED.config.stator, "WD", realtime=True,
                 clock=clock)
    assert bool(_ask(dev, "identify", 1)["capabilities"] & P.CAP_OP_WATCHDOG) == op_watchdog
    _ask(dev, "set_watchdog", 2, timeout_s=0.5)
    _ask(dev, "amp_enable", 3, enable=True)
    _ask(dev, "set_frequency", 4, freq_hz=28000.0)
    _ask(dev, "output_enable", 5, enable=True)
    ack = _ask(dev, "capture_sensors", 6, n_periods=28000 * 60, repeats=1)
    assert ack.status == P.Status.OK and dev.op_running
    clock.t += 0.4
    dev.poll()
    _ask(dev, "status", 7)                 # host traffic: the count restarts
    clock.t += 0.4
    assert dev.poll() == [] and dev.op_running and dev.outputs
    clock.t += 0.2                          # 0.6 s since the last request
    events = [C.decode_reply(m) for m in dev.poll()]
    if not op_watchdog:                     # held while the operation runs
        assert events == [] and dev.op_running and dev.outputs and dev.rack.enabled
        return
    assert [(e.name, e.status) for e in events] == [("op_done", P.Status.WATCHDOG)]
    assert not dev.op_running and not dev.outputs and not dev.rack.enabled
    assert dev.watchdog_tripped
    st = _ask(dev, "status", 8)
    assert st["op_status"] == P.Status.WATCHDOG and st["op_state"] == P.OpState.FAILED


def test_a_wait_alone_keeps_a_short_watchdog_fed(tmp_path) -> None:
    """No keep-alive thread: the transport's own wait sends ``status`` every quarter
    watchdog (it used to poll only after a whole transport timeout of silence)."""
    with start_emulator(LOADED.emulator, LOADED.config.stator, port="tcp",
                        realtime=True) as h, \
            Transport(h.url, timeout=1.0, lock_dir=tmp_path) as t:
        t.request("set_watchdog", timeout_s=0.2)
        assert t.keepalive_s == pytest.approx(0.05)
        t.request("amp_enable", enable=True)
        t.request("set_frequency", freq_hz=28000.0)
        t.request("output_enable", enable=True)
        ack, done = t.run("capture_sensors", n_periods=14000, repeats=1)   # 0.5 s, real time
        assert done.status == P.Status.OK
        assert t.request("status")["outputs_enabled"]


def _requests_during(wire_log, start: str) -> list[str]:
    """Requests sent between the request ``start`` and the next op_done (wire log)."""
    names, inside = [], False
    for ln in wire_log.read_text().splitlines():
        if f"| request {start} " in ln:
            inside = True
        elif inside and "op_done" in ln and " RX " in ln:
            return names
        elif inside and "| request " in ln:
            names.append(ln.split("| request ", 1)[1].split()[0])
    raise AssertionError(f"no op_done after {start}")


def test_the_keepalive_thread_runs_during_an_operation(tmp_path) -> None:
    wl = tmp_path / "wire.log"
    with start_emulator(LOADED.emulator, LOADED.config.stator, port="tcp",
                        realtime=True) as h, \
            SerialBench(LOADED.config, fpga_url=h.url, wire_log=wl, lock_dir=tmp_path,
                        watchdog_s=0.2, handle_signals=False) as b:
        b.amplifiers.enable()
        b.fpga.frequency_hz = 28000.0
        b.fpga.output_enable(True)
        b.fpga.capture_sensors(n_periods=14000)                         # 0.5 s, real time
        assert h.truth()["outputs_enabled"]
    during = _requests_during(wl, "capture_sensors")
    # the keep-alive's get_position/amp_status every 0.05 s, not a status per timeout
    assert during.count("get_position") >= 5 and during.count("amp_status") >= 5, during


def _durations(wire_log, cmd: str) -> list[float]:
    out = []
    for ln in wire_log.read_text().splitlines():
        if f"| request {cmd} " in ln:
            out.append(float(ln.split("duration_s=", 1)[1].split()[0]) if "duration_s=" in ln
                       else math.nan)
    return out


def test_without_the_capability_captures_go_in_pieces_of_one_second(tmp_path) -> None:
    caps = {}
    for flag in (True, False):
        wl = tmp_path / f"wire-{flag}.log"
        with start_emulator(spec(flag), LOADED.config.stator, port="tcp") as h, \
                SerialBench(LOADED.config, fpga_url=h.url, wire_log=wl, lock_dir=tmp_path,
                            handle_signals=False) as b:
            assert b.fpga.has_op_watchdog == flag
            assert any("holds its watchdog" in n for n in b.notes) != flag
            b.amplifiers.enable()
            b.fpga.frequency_hz = 28000.0
            b.fpga.output_enable(True)
            b.fpga.set_drive([0.5, 0.4, 0.3], [0.0, 2.0, 4.0])
            ops0 = h.device.stats["ops"]          # the ramp's wait is an encoder capture
            caps[flag] = b.fpga.capture_sensors(42000, repeats=2)       # 2 x 1.5 s
            short = b.fpga.capture_sensors(2800, repeats=15)            # 15 x 0.1 s
            t_ns, counts = b.fpga.capture_encoder(1000.0, 1.5)
            assert short.x.shape == (15, 3) and len(t_ns) == len(counts) == 1500
            ops = h.device.stats["ops"] - ops0
        text = wl.read_text()
        n_sensor_ops = text.count("| request capture_sensors ")
        if flag:
            assert ops == 3 and n_sensor_ops == 2
        else:   # 2 x 2 pieces; 15 x 0.1 s in 2 operations; 1.5 s of encoder in 2
            assert n_sensor_ops == 4 + 2 and ops == 8
            assert max(_durations(wl, "capture_encoder")) <= UNGUARDED_CAPTURE_S
            assert np.max(np.diff(t_ns.astype(float))) < 0.05e9     # pieces back to back
    assert caps[False].x.shape == caps[True].x.shape == (2, 3)
    # the period-weighted mean of the pieces is the whole capture (up to the drive's drift)
    assert np.max(np.abs(caps[False].x - caps[True].x)) < 1e-3 * np.max(np.abs(caps[True].x))


def test_without_the_capability_a_loop_run_is_chained_holds(tmp_path) -> None:
    ref = [(0.0, 0.0), (0.2, 0.0), (0.2, 1.0), (2.0, 1.0), (2.6, 0.5)]
    logs = {}
    for flag in (True, False):
        wl = tmp_path / f"loop-{flag}.log"
        with start_emulator(spec(flag), LOADED.config.stator, port="tcp") as h, \
                SerialBench(LOADED.config, fpga_url=h.url, wire_log=wl, lock_dir=tmp_path,
                            handle_signals=False) as b:
            b.amplifiers.enable()
            b.fpga.frequency_hz = 28000.0
            b.fpga.output_enable(True)
            b.fpga.load_calibration({"line": {"s2": 1 / 3, "c2": 1.0, "s3": 1 / 3, "c3": 1.0},
                                     "amplitudes": 0.5})
            b.fpga.ramp_to_u(0.0)
            b.fpga.configure_loop(LoopSettings(kp=2.0, ki=0.5, kd=0.2))
            zero = RestSettings(end_mode=int(P.EndMode.ZERO))
            b.fpga.configure_rest(zero)
            logs[flag] = b.fpga.run_loop(ref, 3.5, log_every=5)
            st = b.fpga.status()
            assert st.u == 0.0 and st.outputs_enabled        # the requested end: u to 0
            assert h.call(lambda d: (d.end_mode, d.holding)) == (P.EndMode.ZERO, None)
        runs = _durations(wl, "run_loop")
        if flag:
            assert runs == [3.5]
        else:
            assert len(runs) == 4 and max(runs) <= UNGUARDED_LOOP_S
            assert sum(runs) == pytest.approx(3.5)
    a, b_ = logs[True], logs[False]
    assert len(a.t_s) == len(b_.t_s) == 700
    assert np.max(np.diff(b_.t_s)) < 0.05                    # held between operations
    # the same reference, relative to the start (a relative run made absolute)
    np.testing.assert_array_equal(a.ref_counts - a.ref_counts[0], b_.ref_counts - b_.ref_counts[0])


def test_a_watchdog_trip_during_the_session_trips_the_bench(tmp_path) -> None:
    """The outputs went off behind the host's back: every later value would be of a bench
    switched off, so the bench refuses to go on (exit 3), it does not measure a stopped
    rotor."""
    from labctl.core.errors import HardwareError

    with start_emulator(LOADED.emulator, LOADED.config.stator, port="tcp") as h, \
            SerialBench(LOADED.config, fpga_url=h.url, lock_dir=tmp_path,
                        handle_signals=False) as b:
        b.amplifiers.enable()
        b.fpga.frequency_hz = 28000.0
        b.fpga.output_enable(True)
        h.call(lambda d: d._watchdog(d.last_rx + d.watchdog_s + 1.0))    # it fires
        deadline = time.monotonic() + 3.0
        while b._fault is None and time.monotonic() < deadline:
            time.sleep(0.05)
        with pytest.raises(HardwareError, match="watchdog switched its outputs off"):
            b.fpga.set_drive([0.1, 0.1, 0.1], [0.0, 2.0, 4.0])
