"""Transport: exact bytes on loop://, a fake device behind socket://, faults, locking."""

from __future__ import annotations

import collections
import logging
import os
import pty
import select
import socket
import subprocess
import sys
import threading
import time
import tty
from pathlib import Path

import numpy as np
import pytest

from drivers import codec as C
from drivers import protocol as P
from drivers.framing import FrameDecoder, encode_frame
from drivers.transport import NOISY_RETRIES, LinkError, PortBusyError, Transport, lock_path
from labctl.core.errors import HardwareError, InputError

ROOT = Path(__file__).resolve().parents[1]
FAST = 0.15   # transport timeout in these tests, s


class _PtyConn:
    """The master side of a pty with the two socket methods the fake device uses."""

    def __init__(self, fd: int) -> None:
        self.fd = fd

    def recv(self, n: int) -> bytes:
        if not select.select([self.fd], [], [], 0.005)[0]:
            raise TimeoutError
        return os.read(self.fd, n)

    def sendall(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[os.write(self.fd, view):]

    def close(self) -> None:
        pass


class FakeDevice:
    """A minimal device behind a TCP server on 127.0.0.1, one client at a time.

    It answers identify/status/set_frequency/get_position/abort/capture_sensors/
    read_sensors with :mod:`drivers.protocol`, and obeys a queue of faults, one per reply:
    ``"corrupt"`` (flip a byte), ``"drop"`` (send nothing), ``("delay", s)``,
    ``"garbage"`` (noise and a stray delimiter before the reply), ``"close"``
    (hang up instead of replying). ``drop_event`` swallows the next ``op_done``.
    """

    def __init__(self, pty_mode: bool = False) -> None:
        self.faults: collections.deque = collections.deque()
        self.drop_event = False
        self.requests: list[P.Message] = []
        self.raw = bytearray()
        self.freq = 0.0
        self.op: dict | None = None
        self.op_id = 0
        self.op_duration = 0.05     # wall seconds a capture takes here
        self.t0 = time.monotonic_ns()
        self._stop = threading.Event()
        if pty_mode:
            self.server = None
            master, slave = pty.openpty()
            tty.setraw(master)
            tty.setraw(slave)
            self.url = os.ttyname(slave)
            self._fds = (master, slave)
            target = self._serve_pty
        else:
            self.server = socket.create_server(("127.0.0.1", 0))
            self.server.settimeout(0.05)
            self.url = f"socket://127.0.0.1:{self.server.getsockname()[1]}"
            target = self._serve
        self._thread = threading.Thread(target=target, daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        if self.server is not None:
            self.server.close()
        else:
            for fd in self._fds:
                os.close(fd)

    def clock(self) -> int:
        return time.monotonic_ns() - self.t0

    def count(self, name: str) -> int:
        return sum(r.name == name for r in self.requests)

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.server.accept()
            except TimeoutError:
                continue
            conn.settimeout(0.005)
            with conn:
                self._serve_conn(conn)

    def _serve_pty(self) -> None:
        self._serve_conn(_PtyConn(self._fds[0]))

    def _serve_conn(self, conn) -> None:
        dec = FrameDecoder(P.MAX_MESSAGE)
        while not self._stop.is_set():
            self._tick(conn)
            try:
                data = conn.recv(1 << 16)
            except TimeoutError:
                continue
            except OSError:
                break
            if not data:
                break
            self.raw += data
            try:
                for payload in dec.feed(data):
                    self._handle(conn, payload)
            except ConnectionAbortedError:
                break

    def _tick(self, conn: socket.socket) -> None:
        op = self.op
        if op and op["state"] == P.OpState.RUNNING and time.monotonic() >= op["t_end"]:
            self._finish(conn, P.OpState.DONE, P.Status.OK)

    def _finish(self, conn: socket.socket, state: P.OpState, status: P.Status) -> None:
        op = self.op
        op["state"], op["status"] = state, status
        ev = C.encode_event("op_done", op["seq"], self.clock(), status, op_id=op["id"],
                            op_cmd=op["cmd"], records=op["records"], t_start_ns=op["t0"])
        if self.drop_event:
            self.drop_event = False
        else:
            conn.sendall(encode_frame(ev))

    def _send(self, conn: socket.socket, msg: bytes) -> None:
        frame = encode_frame(msg)
        fault = self.faults.popleft() if self.faults else None
        if fault == "drop":
            return
        if fault == "close":
            conn.close()
            raise ConnectionAbortedError
        if fault == "corrupt":
            b = bytearray(frame)
            i = len(b) // 2
            b[i] ^= 0x55 if b[i] != 0x55 else 0xAA
            frame = bytes(b)
        if fault == "garbage":
            frame = b"\x17\x42\x99\x00" + frame
        if isinstance(fault, tuple) and fault[0] == "delay":
            time.sleep(fault[1])
        conn.sendall(frame)

    def _handle(self, conn: socket.socket, payload: bytes) -> None:
        try:
            req = C.decode_request(payload)
        except P.RequestError as exc:
            if exc.seq is not None:
                self._send(conn, C.encode_error(exc.command_id, exc.seq, self.clock(),
                                                exc.status, exc.detail))
            return
        self.requests.append(req)
        name, seq, now = req.name, req.seq, self.clock()
        fields: dict = {}
        op = self.op
        if name == "identify":
            fields = dict(model="fake", serial="FAKE-1", firmware="t", proto_major=1,
                          proto_minor=0, capabilities=P.CAP_SENSORS, n_channels=3,
                          n_sensors=3, encoder_cpr=16384)
        elif name == "status":
            fields = dict(outputs_enabled=False, drive_mode=0, ramping=False,
                          freq_hz=self.freq, u=0.0, path_points=0, path_crc=0,
                          encoder_ok=True, watchdog_s=1.0, watchdog_tripped=False,
                          op_state=op["state"] if op else 0, op_cmd=op["cmd"] if op else 0,
                          op_id=op["id"] if op else 0, op_seq=op["seq"] if op else 0,
                          op_status=op["status"] if op else 0,
                          op_records=op["records"] if op else 0,
                          op_t_start_ns=op["t0"] if op else 0)
        elif name == "set_frequency":
            self.freq = req["freq_hz"]
        elif name == "get_position":
            fields = dict(counts=-123, encoder_ok=True)
        elif name == "capture_sensors":
            if op and op["state"] == P.OpState.RUNNING:
                return self._send(conn, C.encode_reply(name, seq, now, P.Status.BUSY, "busy"))
            if self.freq == 0:
                return self._send(conn, C.encode_reply(name, seq, now, P.Status.NOT_READY,
                                                       "drive frequency not set"))
            self.op_id += 1
            n = 3 * req["repeats"]
            # X_s = (op_id + s) * 1e-6 * exp(i s): recognisable data
            s = np.arange(n) % 3
            data = (self.op_id + s) * 1e-6 * np.exp(1j * s)
            self.op = dict(id=self.op_id, cmd=req.command.id, seq=seq, t0=now,
                           state=P.OpState.RUNNING, status=0, records=n, data=data,
                           t_end=time.monotonic() + self.op_duration,
                           n_periods=req["n_periods"])
            fields = dict(op_id=self.op_id, duration_s=req["n_periods"] / self.freq,
                          records=n)
        elif name == "read_sensors":
            if not op or req["op_id"] != op["id"] or op["state"] != P.OpState.DONE:
                return self._send(conn, C.encode_reply(name, seq, now, P.Status.NO_DATA,
                                                       f"no data for op {req['op_id']}"))
            lo = req["offset"]
            hi = min(lo + req["count"], len(op["data"]), lo + P.max_records(name))
            fields = dict(op_id=op["id"], offset=lo, total=len(op["data"]), n_sensors=3,
                          n_periods=op["n_periods"], freq_hz=self.freq,
                          x=op["data"][lo:hi])
        elif name == "abort":
            running = bool(op and op["state"] == P.OpState.RUNNING)
            fields = dict(op_id=op["id"] if op else 0, was_running=running)
            self._send(conn, C.encode_reply(name, seq, now, **fields))
            if running:
                self._finish(conn, P.OpState.ABORTED, P.Status.ABORTED)
            return None
        else:
            return self._send(conn, C.encode_reply(name, seq, now, P.Status.UNKNOWN_COMMAND,
                                                   name))
        self._send(conn, C.encode_reply(name, seq, now, **fields))
        return None


@pytest.fixture
def dev():
    d = FakeDevice()
    yield d
    d.close()


@pytest.fixture
def pty_dev():
    d = FakeDevice(pty_mode=True)
    yield d
    d.close()


@pytest.fixture
def link(dev, tmp_path):
    t = Transport(dev.url, timeout=FAST, retries=2, lock_dir=tmp_path)
    yield t
    t.close()


# ------------------------------------------------------------------ exact bytes (loop://)

def test_exact_bytes_on_loop_and_recorded_reply(tmp_path) -> None:
    """The frame sent is byte-exact; a recorded reply frame is parsed."""
    t = Transport("loop://", timeout=FAST, lock_dir=tmp_path)
    sent: list[bytes] = []
    write = t.port.write
    # a recorded reply to seq 1 (clock 1.5 s), as a device would send it
    # (header 01 02 0100 10 00 0000, clock 0x59682f00; CRC-32 0x93130e27)
    recorded = bytes.fromhex("04 010201 02 10 01 01 01 04 2f6859 01 01 01 05 270e1393 00")

    def device(data: bytes) -> int:
        sent.append(bytes(data))
        return write(recorded)     # the loop "echo" becomes the device's reply

    t.port.write = device
    r = t.request("set_frequency", freq_hz=28000.0)
    assert r.name == "set_frequency" and r.ok and r.seq == 1 and r.clock_ns == 1_500_000_000
    # first request after opening starts with a lone delimiter (flushes the device's
    # receiver), then COBS(message + CRC-32) + 0x00
    assert sent[0] == bytes.fromhex("00 04 010101 02 10" + " 01" * 15 + " 08 58db40 7aa8c638 00")
    assert C.decode_reply(C.encode_reply("set_frequency", 1, 1_500_000_000)) == r
    assert encode_frame(C.encode_reply("set_frequency", 1, 1_500_000_000)) == recorded
    recorded = encode_frame(C.encode_reply("get_position", 2, 7, counts=-2, encoder_ok=True))
    assert t.request("get_position")["counts"] == -2
    assert sent[1][0] != 0          # no flush byte once the link is clean
    assert lock_path("loop://") is None
    t.close()


def test_event_in_the_same_chunk_as_a_reply_is_kept(tmp_path) -> None:
    t = Transport("loop://", timeout=FAST, lock_dir=tmp_path)
    write = t.port.write
    ack = C.decode_reply(C.encode_reply("capture_sensors", 9, 0, op_id=5, duration_s=0.1,
                                        records=3))
    canned = (encode_frame(C.encode_reply("abort", 1, 10, op_id=5, was_running=True))
              + encode_frame(C.encode_event("op_done", 9, 11, P.Status.ABORTED, op_id=5,
                                            op_cmd=0x30, records=1, t_start_ns=2)))
    t.port.write = lambda data: write(canned)
    assert t.request("abort")["was_running"]
    t.port.write = None            # nothing may be sent now: no status poll is needed
    done = t.wait_done(ack, check=False)
    assert done.status == P.Status.ABORTED and done.seq == 9 and done["records"] == 1
    t.port.write = write
    t.close()


# ------------------------------------------------------------------ normal exchanges

def test_exchanges_logging_and_wire_log(dev, tmp_path, caplog) -> None:
    wl = tmp_path / "wire.log"
    with caplog.at_level(logging.DEBUG, logger="labctl.wire"), \
            Transport(dev.url, timeout=FAST, wire_log=wl, lock_dir=tmp_path) as t:
        ident = t.request("identify")
        assert ident["serial"] == "FAKE-1" and ident["proto_major"] == P.PROTOCOL_MAJOR
        t.request("set_frequency", freq_hz=28123.5)
        assert dev.freq == 28123.5
        st = t.request("status")
        assert st["freq_hz"] == 28123.5 and st.clock_ns > ident.clock_ns
        assert t.stats["retries"] == 0 and t.stats["tx_frames"] == 3
    msgs = [r.getMessage() for r in caplog.records if r.name == "labctl.wire"]
    assert any("set_frequency seq=2 freq_hz=28123.5 -> reply set_frequency seq=2 status=OK"
               in m for m in msgs)
    lines = wl.read_text().splitlines()
    assert lines[0].startswith("# ") and dev.url in lines[0]
    tx = [ln for ln in lines if " TX " in ln]
    rx = [ln for ln in lines if " RX " in ln]
    assert len(tx) == len(rx) == 3
    assert "request set_frequency seq=2 freq_hz=28123.5" in tx[1]
    assert C.encode_request("set_frequency", 2, freq_hz=28123.5).hex(" ") in tx[1]
    assert "freq_hz=28123.5" in rx[2]


def test_real_serial_port_over_a_pty(pty_dev, tmp_path) -> None:
    """The posix serial path (select on the fd, non-blocking reads) used with the emulator."""
    with Transport(pty_dev.url, timeout=FAST, lock_dir=tmp_path) as t:
        assert t.request("identify")["serial"] == "FAKE-1"
        t.request("set_frequency", freq_hz=28e3)
        pty_dev.faults.append("corrupt")
        assert t.request("get_position")["counts"] == -123 and t.stats["retries"] == 1
        ack, done = t.run("capture_sensors", n_periods=100, repeats=1000)
        n, got = ack["records"], []
        while len(got) < n:        # 3000 complex values: a 48 kB bulk block in one read
            r = t.request("read_sensors", op_id=ack["op_id"], offset=len(got), count=n)
            got.extend(r["x"])
        assert len(got) == 3000 and got[-1] == pytest.approx((ack["op_id"] + 2) * 1e-6
                                                             * np.exp(2j))


def test_invalid_values_are_refused_before_sending(link, dev) -> None:
    with pytest.raises(InputError, match="freq_hz: 5 outside"):
        link.request("set_frequency", freq_hz=5.0)
    with pytest.raises(InputError, match="unknown protocol command"):
        link.request("teleport")
    assert dev.requests == [] and link.stats["tx_frames"] == 0


def test_device_error_is_not_retried(link, dev) -> None:
    with pytest.raises(P.DeviceError, match="NOT_READY.*frequency not set") as info:
        link.start("capture_sensors", n_periods=100, repeats=1)
    assert info.value.status == P.Status.NOT_READY and isinstance(info.value, HardwareError)
    with pytest.raises(P.DeviceError, match="UNKNOWN_COMMAND"):
        link.request("set_u", u=0.1)
    assert dev.count("set_u") == 1 and link.stats["retries"] == 0


# ------------------------------------------------------------------ faults

@pytest.mark.parametrize("fault", ["corrupt", "drop", ("delay", 1.5 * FAST), "garbage"])
def test_idempotent_command_recovers_from_a_fault(link, dev, fault) -> None:
    dev.faults.append(fault)
    t = time.monotonic()
    r = link.request("get_position")
    assert r["counts"] == -123
    # garbage before an intact reply costs nothing: the decoder resynchronises on it
    resent = 0 if fault == "garbage" else 1
    assert dev.count("get_position") == 1 + resent
    assert link.stats["retries"] == resent
    if fault in ("corrupt", "garbage"):
        assert link.stats["bad_frames"] >= 1
        assert time.monotonic() - t < FAST           # resent at once, not at the timeout
    # the link is clean afterwards: a stale late reply (delay) is recognised and dropped
    assert link.request("get_position")["counts"] == -123
    if isinstance(fault, tuple):
        assert link.stats["stale_replies"] >= 1


def test_retries_are_bounded(link, dev) -> None:
    # silences: 1 + retries (2) attempts; a corrupted reply (the link is alive) is not one
    dev.faults.extend(["drop", "corrupt", "drop", "drop"])
    with pytest.raises(LinkError, match="no valid reply to status .* after 4 attempts"):
        link.request("status")
    assert dev.count("status") == 4
    assert link.request("status").ok                  # and the link still works
    # corrupted replies: retries + NOISY_RETRIES more attempts, then it gives up too
    n = 1 + link.retries + NOISY_RETRIES
    dev.faults.extend(["corrupt"] * n)
    with pytest.raises(LinkError, match=f"after {n} attempts"):
        link.request("status")
    assert dev.count("status") == 5 + n


@pytest.mark.parametrize("fault", ["drop", "corrupt"])
def test_non_idempotent_command_raises_after_one_failed_exchange(link, dev, fault) -> None:
    link.request("set_frequency", freq_hz=28e3)
    dev.faults.append(fault)
    with pytest.raises(LinkError, match="not resent because capture_sensors is not "
                                        "idempotent") as info:
        link.request("capture_sensors", n_periods=100, repeats=1)
    assert isinstance(info.value, HardwareError) and "op_seq" in info.value.hint
    assert dev.count("capture_sensors") == 1
    # the device did start it: status tells, by the seq of the lost request
    st = link.request("status")
    assert st["op_seq"] == dev.requests[-2].seq


@pytest.mark.parametrize("fault", ["drop", "corrupt"])
def test_start_recovers_a_lost_ack_from_status(link, dev, fault) -> None:
    link.request("set_frequency", freq_hz=28e3)
    dev.faults.append(fault)
    ack = link.start("capture_sensors", n_periods=100, repeats=1)
    assert dev.count("capture_sensors") == 1 and link.stats["acks_recovered"] == 1
    st = link.request("status")
    assert ack["op_id"] == st["op_id"] and ack.seq == st["op_seq"]
    assert ack["duration_s"] == pytest.approx(100 / 28e3)


def test_link_closed_by_device(link, dev) -> None:
    assert link.request("identify").ok
    dev.faults.append("close")
    with pytest.raises(LinkError, match="lost"):
        link.request("status")


# ------------------------------------------------------------------ long operations

def test_long_operation_ack_event_and_bulk_read(link, dev) -> None:
    link.request("set_frequency", freq_hz=28e3)
    t = time.monotonic()
    ack, done = link.run("capture_sensors", n_periods=2800, repeats=4)
    assert time.monotonic() - t < 1.0
    assert ack["duration_s"] == pytest.approx(0.1) and ack["records"] == 12
    assert done.kind == P.Kind.EVENT and done.ok and done.seq == ack.seq
    assert done["op_id"] == ack["op_id"] and done["records"] == 12
    assert done.clock_ns >= done["t_start_ns"]
    r = link.request("read_sensors", op_id=ack["op_id"], offset=0, count=12)
    x = r["x"].reshape(4, 3)
    s = np.arange(3)
    np.testing.assert_allclose(x, np.tile((ack["op_id"] + s) * 1e-6 * np.exp(1j * s), (4, 1)))
    with pytest.raises(P.DeviceError, match="NO_DATA"):
        link.request("read_sensors", op_id=ack["op_id"] + 1, offset=0, count=1)


def test_lost_completion_event_is_recovered_by_status(link, dev) -> None:
    link.request("set_frequency", freq_hz=28e3)
    dev.drop_event = True
    ack, done = link.run("capture_sensors", n_periods=100, repeats=1)
    assert done.ok and done["op_id"] == ack["op_id"] and done["records"] == 3
    assert link.stats["events_recovered"] == 1 and dev.count("status") >= 1


def test_abort_ends_operation_with_status(link, dev) -> None:
    link.request("set_frequency", freq_hz=28e3)
    dev.op_duration = 30.0
    ack = link.start("capture_sensors", n_periods=1000, repeats=1)
    with pytest.raises(P.DeviceError, match="BUSY"):
        link.start("capture_sensors", n_periods=1000, repeats=1)
    ab = link.request("abort")
    assert ab["was_running"] and ab["op_id"] == ack["op_id"]
    done = link.wait_done(ack, check=False)
    assert done.status == P.Status.ABORTED
    ack2 = link.start("capture_sensors", n_periods=1000, repeats=1)
    link.request("abort")
    with pytest.raises(P.DeviceError, match="ABORTED"):
        link.wait_done(ack2)


def test_wait_done_gives_up_at_its_limit(link, dev) -> None:
    link.request("set_frequency", freq_hz=28e3)
    dev.op_duration = 30.0
    ack = link.start("capture_sensors", n_periods=100, repeats=1)
    t = time.monotonic()
    with pytest.raises(LinkError, match="did not finish within 0.5 s"):
        link.wait_done(ack, timeout=0.5)
    assert 0.5 <= time.monotonic() - t < 1.0
    assert dev.count("status") >= 2                   # it polled while waiting
    link.request("abort")


def test_events_arriving_during_other_requests_are_kept(link, dev) -> None:
    link.request("set_frequency", freq_hz=28e3)
    dev.op_duration = 0.0
    ack = link.start("capture_sensors", n_periods=10, repeats=1)
    time.sleep(0.05)                  # let the event arrive while nobody waits for it
    assert link.request("get_position").ok
    done = link.wait_done(ack)
    assert done["op_id"] == ack["op_id"] and dev.count("status") == 0


# ------------------------------------------------------------------ exclusive access

CHILD = """
import sys
from drivers.transport import Transport
from labctl.core.errors import HardwareError
try:
    Transport(sys.argv[1], lock_dir=sys.argv[2])
except HardwareError as exc:
    print(type(exc).__name__, exc)
    sys.exit(exc.exit_code)
print("opened")
"""


def test_second_process_is_refused(link, dev, tmp_path) -> None:
    r = subprocess.run([sys.executable, "-c", CHILD, dev.url, str(tmp_path)], cwd=ROOT,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 3, r.stdout + r.stderr
    assert "PortBusyError" in r.stdout and dev.url in r.stdout
    assert f"pid {os.getpid()}" in r.stdout
    # once released, another process may open it
    link.close()
    r = subprocess.run([sys.executable, "-c", CHILD, dev.url, str(tmp_path)], cwd=ROOT,
                       capture_output=True, text=True, timeout=30)
    assert r.stdout.strip() == "opened", r.stdout + r.stderr


def test_device_path_lock_and_pyserial_exclusive(tmp_path) -> None:
    master, slave = pty.openpty()
    tty.setraw(master)
    path = os.ttyname(slave)
    try:
        with Transport(path, timeout=FAST, lock_dir=tmp_path):
            with pytest.raises(PortBusyError, match=f"port {path} is in use .*pid {os.getpid()}"):
                Transport(path, lock_dir=tmp_path)
            # a lock file elsewhere does not help: pyserial's exclusive flock still refuses
            other = tmp_path / "other"
            other.mkdir()
            with pytest.raises(PortBusyError, match="exclusive"):
                Transport(path, lock_dir=other)
    finally:
        os.close(master)
        os.close(slave)


def test_open_errors(tmp_path) -> None:
    with pytest.raises(HardwareError, match="cannot open port /nonexistent/tty"):
        Transport("/nonexistent/tty", lock_dir=tmp_path)
    with pytest.raises(InputError, match="invalid port URL"):
        Transport("bogus://x", lock_dir=tmp_path)
    assert lock_path("spy:///dev/ttyUSB0?file=x", tmp_path) == lock_path("/dev/ttyUSB0",
                                                                         tmp_path)
    assert lock_path("socket://127.0.0.1:5000", "/tmp").name == \
        "labctl-socket_127.0.0.1_5000.lock"
