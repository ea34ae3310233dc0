"""Drivers (Fpga, Amplifiers, Encoder) at the protocol level: exact bytes each method sends
(independently packed with struct), recorded replies parsed, safety limits refused before
anything is sent, units (counts -> radians), unwrapping and velocity against analytic values.

The device here is :class:`FakeBoard`, a small deterministic protocol state machine reached
through ``loop://`` (its replies are written into the loop when the host writes a request),
or through a TCP server for tests that need a second thread or process. The emulator tests
are in tests/test_drivers_emulator.py.
"""

from __future__ import annotations

import math
import queue
import socket
import struct
import threading
import time
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import codec as C
from drivers import protocol as P
from drivers.amplifiers import AmplifierFault, Amplifiers
from drivers.encoder import (
    Encoder,
    counts_to_rad,
    rad_to_counts,
    unwrap_counts,
    velocity,
)
from drivers.fpga import ControlPath, Fpga, LoopSettings
from drivers.framing import FrameDecoder, encode_frame
from drivers.limits import STEP_WINDOW_S, Limits
from drivers.transport import Transport
from labctl.core.errors import HardwareError, InputError

FAST = 0.2
CPR = 16384
TWO_PI = 2 * math.pi


def hdr(seq: int, cid: int) -> bytes:
    """A request header packed by hand (docs/protocol.md section 3)."""
    return struct.pack("<BBHBBHQ", 1, 1, seq, cid, 0, 0, 0)


class FakeBoard:
    """A deterministic FPGA board with the amplifier rack on it (capabilities 31, and 64:
    its watchdog runs during operations, so the driver sends each one whole).

    Device clock: +1 us per request, + the duration of every long operation (which
    completes at once: ACK then ``op_done``). Sensor capture: ``X_s = 1e-6 sum_r a_r
    e^{-i phi_r} G[s, r]`` with G = diag(1, 2, 3). Encoder: ``counts0 + speed * t``.
    """

    G = np.diag([1.0, 2.0, 3.0])

    def __init__(self) -> None:
        self.requests: list[P.Message] = []
        self.clock = 0
        self.freq = 0.0
        self.outputs = False
        self.amps = np.zeros(3)
        self.phases = np.zeros(3)
        self.mode = 0
        self.u = 0.0
        self.path: dict | None = None
        self.path_crc = 0
        self.watchdog_s = 2.0
        self.counts0 = -5
        self.speed_counts_s = 0.0
        self.encoder_ok = True
        self.amp_on = False
        self.amp_faults = {}            # channel (1-based) -> "over_current" | "dead" | "tripped"
        self.gain_v = 200.0
        self.ramp_polls = 0             # status replies that still say ramping
        self.op: dict | None = None
        self.op_id = 0
        self.end_status = P.Status.OK   # how the next long operation ends
        self.realtime = False           # clock follows the wall clock (threaded tests)
        self.track = False              # capability 128: the frequency tracker
        self.tracking: dict | None = None
        self._t0 = time.monotonic_ns()
        self.lock = threading.Lock()

    def count(self, name: str) -> int:
        return sum(r.name == name for r in self.requests)

    def position(self) -> int:
        return int(round(self.counts0 + self.speed_counts_s * self.clock * 1e-9))

    def handle(self, payload: bytes) -> list[bytes]:
        with self.lock:
            return self._handle(payload)

    def _err(self, req: P.Message, status: P.Status, text: str) -> list[bytes]:
        return [C.encode_reply(req.name, req.seq, self.clock, status, text)]

    def _handle(self, payload: bytes) -> list[bytes]:
        try:
            req = C.decode_request(payload)
        except P.RequestError as exc:
            return [C.encode_error(exc.command_id, exc.seq, self.clock, exc.status, exc.detail)]
        self.requests.append(req)
        self.clock += 1000
        if self.realtime:
            self.clock = max(self.clock, time.monotonic_ns() - self._t0)
        name, f = req.name, req.fields
        out: dict = {}
        if name == "identify":
            out = dict(model="fake-fpga", serial="FAKE-0001", firmware="t1", proto_major=1,
                       proto_minor=0, capabilities=31 | P.CAP_OP_WATCHDOG
                       | (P.CAP_TRACK if self.track else 0), n_channels=3,
                       n_sensors=3, encoder_cpr=CPR)
        elif name == "status":
            op = self.op or {}
            ramping = self.ramp_polls > 0
            self.ramp_polls = max(0, self.ramp_polls - 1)
            out = dict(outputs_enabled=self.outputs, drive_mode=self.mode, ramping=ramping,
                       freq_hz=self.freq, u=self.u,
                       path_points=self.path["n_points"] if self.path else 0,
                       path_crc=self.path_crc, encoder_ok=self.encoder_ok,
                       watchdog_s=self.watchdog_s, watchdog_tripped=False,
                       op_state=op.get("state", 0), op_cmd=op.get("cmd", 0),
                       op_id=op.get("id", 0), op_seq=op.get("seq", 0),
                       op_status=op.get("status", 0), op_records=op.get("records", 0),
                       op_t_start_ns=op.get("t0", 0))
        elif name == "set_watchdog":
            self.watchdog_s = f["timeout_s"]
        elif name == "abort":
            out = dict(op_id=self.op["id"] if self.op else 0, was_running=False)
        elif name == "set_frequency":
            self.freq = f["freq_hz"]
        elif name == "set_drive":
            ch = f["channels"]
            if len(ch) != 3:
                return self._err(req, P.Status.BAD_VALUE, "3 channels")
            self.amps, self.phases = ch["amplitude"].copy(), ch["phase_rad"].copy()
            self.mode = 0
            if f["ramp_s"] > 0 and self.outputs:
                self.ramp_polls = 2
        elif name == "output_enable":
            if f["enable"] and self.freq == 0:
                return self._err(req, P.Status.NOT_READY, "no drive frequency")
            self.outputs = bool(f["enable"])
        elif name == "load_path":
            self.path = dict(f)
            self.path_crc = C.path_crc(payload)
            out = dict(path_crc=self.path_crc)
        elif name == "set_u":
            if self.path is None:
                return self._err(req, P.Status.NOT_READY, "no control path")
            self.u, self.mode = f["u"], 1
        elif name == "configure_loop":
            self.loop = dict(f)
        elif name == "get_position":
            out = dict(counts=self.position(), encoder_ok=self.encoder_ok)
        elif name in ("configure_tracking", "track_status"):
            if not self.track:
                return self._err(req, P.Status.UNKNOWN_COMMAND, "no tracker")
            if name == "configure_tracking":
                self.tracking = dict(f) if f["enable"] else None
            else:
                on = self.tracking is not None
                out = dict(state=1 if on else 0, reason=0, freq_hz=self.freq + 0.25,
                           error_hz=-0.01, rate_hz_per_s=0.5, ratio=0.99, updates=7,
                           ref_hz=self.tracking["ref_hz"] if on else 0.0)
        elif name in ("capture_sensors", "capture_encoder", "modulate", "run_loop"):
            return self._long(req)
        elif name in ("read_sensors", "read_encoder_log", "read_loop_log"):
            return self._read(req)
        elif name == "amp_enable":
            if f["enable"] and self.amp_faults:
                return self._err(req, P.Status.AMP_FAULT, "fault latched")
            self.amp_on = bool(f["enable"])
        elif name == "amp_status":
            recs = []
            for ch in (1, 2, 3):
                kind = self.amp_faults.get(ch)
                v = self.amps[ch - 1] * self.gain_v if (self.amp_on and self.outputs) else 0.0
                recs.append((self.amp_on, kind == "over_current", kind == "dead",
                             kind == "tripped", v, v / 1000))
            out = dict(enabled=self.amp_on, gain_v=self.gain_v, v_max=250.0, channels=recs)
        elif name == "amp_clear_faults":
            self.amp_faults = {c: k for c, k in self.amp_faults.items() if k == "dead"}
            out = dict(faults_left=bool(self.amp_faults))
        return [C.encode_reply(name, req.seq, self.clock, **out)]

    def _long(self, req: P.Message) -> list[bytes]:
        f, name = req.fields, req.name
        if name == "capture_sensors":
            if self.freq == 0:
                return self._err(req, P.Status.NOT_READY, "no drive frequency")
            dur = f["n_periods"] / self.freq
            one = 1e-6 * (self.G @ (self.amps * np.exp(-1j * self.phases)))
            data = np.tile(one, f["repeats"])
        elif name == "capture_encoder":
            dur = f["duration_s"]
            n = int(round(f["rate_hz"] * dur))
            t = self.clock + (np.arange(n) * 1e9 / f["rate_hz"]).astype(np.int64)
            c = np.rint(self.counts0 + self.speed_counts_s * t * 1e-9).astype(np.int32)
            data = np.zeros(n, P.COMMANDS["read_encoder_log"].reply.dtype)
            data["t_ns"], data["counts"] = t, c
        else:
            if self.path is None:
                return self._err(req, P.Status.NOT_READY, "no control path")
            dur = f["duration_s"]
            n = int(round(dur * 1000 / f["log_every"]))
            t = self.clock + (np.arange(n) * 1e6 * f["log_every"]).astype(np.int64)
            data = np.zeros(n, P.COMMANDS["read_loop_log"].reply.dtype)
            data["t_ns"] = t
            data["counts"] = self.position()
            if name == "modulate":
                tt = (t - t[0]) * 1e-9
                data["u"] = f["u0"] + f["amp_u"] * np.sin(TWO_PI * f["freq_hz"] * tt)
            else:
                data["ref_counts"] = f["reference"]["ref_counts"][-1]
                data["u"] = 0.25
        self.op_id += 1
        t0 = self.clock
        self.clock += int(dur * 1e9)
        status = self.end_status
        self.op = dict(id=self.op_id, cmd=req.command.id, seq=req.seq, t0=t0,
                       state=P.OpState.DONE if status == P.Status.OK else P.OpState.FAILED,
                       status=int(status), records=len(data), data=data, kind=name,
                       n_periods=f.get("n_periods", 0))
        if status != P.Status.OK:
            self.outputs = False
        ack = C.encode_reply(name, req.seq, t0, op_id=self.op_id, duration_s=dur,
                             records=len(data))
        ev = C.encode_event("op_done", req.seq, self.clock, status, op_id=self.op_id,
                            op_cmd=req.command.id, records=len(data), t_start_ns=t0)
        return [ack, ev]

    def _read(self, req: P.Message) -> list[bytes]:
        kinds = {"read_sensors": "capture_sensors", "read_encoder_log": "capture_encoder",
                 "read_loop_log": ("modulate", "run_loop")}
        op, f = self.op, req.fields
        if op is None or f["op_id"] != op["id"] or op["kind"] not in kinds[req.name]:
            return self._err(req, P.Status.NO_DATA, "no such op")
        lo = f["offset"]
        hi = min(lo + f["count"], len(op["data"]), lo + P.max_records(req.name))
        chunk = op["data"][lo:hi]
        if req.name == "read_sensors":
            out = dict(op_id=op["id"], offset=lo, total=len(op["data"]), n_sensors=3,
                       n_periods=op["n_periods"], freq_hz=self.freq, x=chunk)
        else:
            out = dict(op_id=op["id"], offset=lo, total=len(op["data"]), records=chunk)
        return [C.encode_reply(req.name, req.seq, self.clock, **out)]


def attach(board: FakeBoard, t: Transport) -> list[bytes]:
    """Make ``board`` answer on a loop:// transport; returns the list of sent frames."""
    sent: list[bytes] = []
    t.port.queue = queue.Queue()     # loop:// holds 4096 bytes; bulk replies are ~64 kB
    write = t.port.write
    dec = FrameDecoder(P.MAX_MESSAGE)

    def device(data: bytes) -> int:
        sent.append(bytes(data))
        reply = b"".join(encode_frame(p) for payload in dec.feed(bytes(data))
                         for p in board.handle(payload))
        write(reply)
        return len(data)

    t.port.write = device
    return sent


class TcpBoard:
    """Serves a FakeBoard on 127.0.0.1 (one client at a time), for threaded tests."""

    def __init__(self, board: FakeBoard | None = None) -> None:
        self.board = board or FakeBoard()
        self.server = socket.create_server(("127.0.0.1", 0))
        self.server.settimeout(0.05)
        self.url = f"socket://127.0.0.1:{self.server.getsockname()[1]}"
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.server.accept()
            except TimeoutError:
                continue
            conn.settimeout(0.02)
            dec = FrameDecoder(P.MAX_MESSAGE)
            with conn:
                while not self._stop.is_set():
                    try:
                        data = conn.recv(1 << 16)
                    except TimeoutError:
                        continue
                    except OSError:
                        break
                    if not data:
                        break
                    for payload in dec.feed(data):
                        for p in self.board.handle(payload):
                            conn.sendall(encode_frame(p))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.server.close()


@pytest.fixture
def board_link(tmp_path):
    board = FakeBoard()
    t = Transport("loop://", timeout=FAST, lock_dir=tmp_path)
    sent = attach(board, t)
    yield board, t, sent
    t.close()


def payloads(frames: list[bytes]) -> list[bytes]:
    dec = FrameDecoder(P.MAX_MESSAGE)
    return [p for fr in frames for p in dec.feed(fr)]


def make_fpga(board_link, **limits) -> tuple[FakeBoard, Fpga, list[bytes]]:
    board, t, sent = board_link
    fpga = Fpga(t, limits=Limits(**limits))
    return board, fpga, sent


# ------------------------------------------------------------------ exact bytes

def test_identify_and_settings_send_exact_bytes(board_link) -> None:
    board, fpga, sent = make_fpga(board_link)
    assert fpga.identity.serial == "FAKE-0001" and fpga.identity.protocol == "1.0"
    assert fpga.encoder_cpr == CPR and "amplifier" in fpga.identity.capability_names
    fpga.frequency_hz = 28000.0
    fpga.watchdog_s = 1.5
    fpga.outputs_off()
    fpga.abort()
    got = payloads(sent)
    assert got[0] == hdr(1, 0x01)
    # the worked example of docs/protocol.md, then the frame bytes of the doc
    assert got[1] == hdr(2, 0x10) + struct.pack("<d", 28000.0)
    assert got[2] == hdr(3, 0x03) + struct.pack("<d", 1.5)
    assert got[3] == hdr(4, 0x12) + b"\x00"
    assert got[4] == hdr(5, 0x04)
    assert fpga.frequency_hz == 28000.0 and fpga.watchdog_s == 1.5   # read back from status
    assert payloads(sent)[-1] == hdr(7, 0x02)


def test_set_drive_is_one_atomic_frame_with_the_slew_ramp(board_link) -> None:
    board, fpga, sent = make_fpga(board_link, max_slew_per_s=5.0)
    fpga.frequency_hz = 28e3
    a, ph = [0.0, 0.0, 0.0], [0.0, 2.0, 4.0]
    fpga.set_drive(a, ph)                        # outputs off: no ramp needed
    fpga.output_enable(True)
    n0 = len(sent)
    ramp = fpga.set_drive([0.5, 0.4, 0.25], [0.0, 2.0, 4.0])
    assert ramp == pytest.approx(0.5 / 5.0)      # max |delta a| / slew
    body = struct.pack("<dI", 0.1, 3) + b"".join(struct.pack("<dd", x, p) for x, p in
                                                   zip([0.5, 0.4, 0.25], ph, strict=True))
    got = payloads(sent[n0:])
    assert got[0] == hdr(got[0][2] | got[0][3] << 8, 0x11) + body
    # then it waited for the device's ramp, timed by the device: an encoder capture as
    # long as the ramp (200 Hz, 0.1 s), its log read, then status until ramping == 0
    names = [C.decode_request(p).name for p in got[1:]]
    # 21 records 5 ms apart: the capture ends at or after the 0.1 s ramp
    assert got[1][4] == 0x22 and got[1][16:] == struct.pack("<dd", 200.0, 21 / 200.0)
    assert names[1:] and set(names[1:]) <= {"status", "read_encoder_log"}
    assert names[-1] == "status" and "read_encoder_log" in names
    np.testing.assert_allclose(board.amps, [0.5, 0.4, 0.25])
    assert board.mode == 0


def test_control_path_load_crc_set_u_and_calibration(board_link) -> None:
    board, fpga, sent = make_fpga(board_link)
    cal = {"line": {"s2": 0.4, "c2": 1.0, "s3": 0.4, "c3": 1.0}, "amplitudes": [0.5, 0.5, 0.5]}
    n0 = len(sent)
    path = fpga.load_calibration(cal, source="runs/x.h5")
    req = payloads(sent[n0:])[0]
    # a line at constant amplitude: 2 points reproduce the 201 of the grid exactly
    assert req[4] == 0x13 and len(req) == 16 + 23 + 2 * 3 * 16
    # fields: u_min, u_max, n_points, n_channels, count, then point-major channel-minor
    assert req[16:16 + 23] == struct.pack("<ddHBI", -1.0, 1.0, 2, 3, 6)
    rec = np.frombuffer(req[16 + 23:], dtype="<f8").reshape(2, 3, 2)
    u = np.array([-1.0, 1.0])
    np.testing.assert_allclose(rec[:, 1, 1], (0.4 * u + 1.0) * math.pi)
    np.testing.assert_allclose(rec[:, 2, 1], (-0.4 * u + 1.0) * math.pi)
    np.testing.assert_array_equal(rec[:, :, 0], 0.5)
    grid = np.linspace(-1, 1, 201)
    a201, p201 = path.at_grid(grid)
    np.testing.assert_allclose(p201[:, 1], (0.4 * grid + 1.0) * math.pi, rtol=0, atol=1e-12)
    np.testing.assert_allclose(p201[:, 2], (-0.4 * grid + 1.0) * math.pi, rtol=0, atol=1e-12)
    # a path that is not a line keeps its points
    bumpy = ControlPath(-1.0, 1.0, np.stack([0.3 + 0.1 * grid**2] * 3, axis=1),
                        np.zeros((201, 3)))
    assert bumpy.compact().n_points == 201
    assert fpga.path_crc == zlib.crc32(req[16:]) == board.path_crc == path.crc()
    a, p = path.at(0.5)
    np.testing.assert_allclose(p, [0, 1.2 * math.pi, 0.8 * math.pi])
    fpga.set_u(0.25)
    assert payloads(sent)[-1] == hdr(C.decode_request(payloads(sent)[-1]).seq, 0x14) + \
        struct.pack("<d", 0.25)
    assert board.mode == 1 and board.u == 0.25


def test_path_crc_mismatch_is_a_hardware_error(board_link) -> None:
    board, fpga, sent = make_fpga(board_link)
    orig = board.handle

    def wrong_crc(payload: bytes) -> list[bytes]:
        out = orig(payload)
        if payload[4] == 0x13:
            m = C.decode_request(payload)
            out = [C.encode_reply("load_path", m.seq, 0, path_crc=0xDEADBEEF)]
        return out

    board.handle = wrong_crc
    path = ControlPath.from_calibration({"line": {"s2": 0.5, "c2": 1, "s3": 0.5, "c3": 1}}, 3)
    with pytest.raises(HardwareError, match="path CRC deadbeef"):
        fpga.load_path(path)
    assert fpga.path is None


def test_configure_loop_and_run_loop_bytes_and_log(board_link) -> None:
    board, fpga, sent = make_fpga(board_link)
    s = LoopSettings.from_controller({"kp": 2.0, "ki": 0.5, "kd": 0.2,
                                      "derivative_filter_Hz": 50.0, "loop_rate_Hz": 1000.0,
                                      "u_limit": 0.8})
    fpga.configure_loop(s, deadzone=0.05)
    req = payloads(sent)[-1]
    assert req[16:] == struct.pack("<dddddBddddddd", 1000.0, 2.0, 0.5, 0.2, 50.0, 1, 0.0,
                                   -0.8, 0.8, 0.05, 0.05, 0.0, 0.0)
    fpga.load_calibration({"line": {"s2": 0.5, "c2": 1, "s3": 0.5, "c3": 1}})
    log = fpga.run_loop([(0.0, 0.0), (0.1, 0.0), (0.1, TWO_PI / 8)], duration_s=0.5,
                        log_every=2)
    req = next(p for p in payloads(sent) if p[4] == 0x21)
    ref = struct.pack("<di", 0.0, 0) + struct.pack("<di", 0.1, 0) + struct.pack("<di", 0.1, 2048)
    assert req[16:] == struct.pack("<dHBI", 0.5, 2, 1, 3) + ref
    assert len(log.t_s) == 250 and np.all(log.ref_counts == 2048)
    np.testing.assert_allclose(log.ref_rad, TWO_PI / 8)
    np.testing.assert_allclose(np.diff(log.t_s), 2e-3)


def test_modulate_bytes_and_log(board_link) -> None:
    board, fpga, sent = make_fpga(board_link)
    fpga.load_calibration({"line": {"s2": 0.5, "c2": 1, "s3": 0.5, "c3": 1}})
    log = fpga.modulate(0.1, 0.2, 5.0, 1.0, closed_loop=True, log_every=1)
    req = next(p for p in payloads(sent) if p[4] == 0x15)
    assert req[16:] == struct.pack("<dddBdH", 0.1, 0.2, 5.0, 1, 1.0, 1)
    tt = log.t_s - log.t_s[0]
    np.testing.assert_allclose(log.u, 0.1 + 0.2 * np.sin(TWO_PI * 5 * tt), atol=1e-12)


def test_sensor_capture_bulk_read_in_chunks(board_link) -> None:
    board, fpga, sent = make_fpga(board_link)
    # building a 64 kB reply takes this fake 0.1-0.3 s on a loaded 2-core machine: the
    # chunking is under test here, not the speed (a late reply would shrink the chunks)
    fpga.transport.timeout = 5.0
    fpga.frequency_hz = 28e3
    amps, ph = np.array([0.5, 0.4, 0.3]), np.array([0.0, 2.0, 4.0])
    fpga.set_drive(amps, ph)
    cap = fpga.capture_sensors(n_periods=280, repeats=2000)    # 6000 records: 2 chunks
    reads = [C.decode_request(p) for p in payloads(sent) if p[4] == 0x40]
    assert [r["offset"] for r in reads] == [0, P.max_records("read_sensors")]
    assert cap.x.shape == (2000, 3) and cap.freq_hz == 28e3 and cap.n_periods == 280
    want = 1e-6 * np.array([1, 2, 3]) * amps * np.exp(-1j * ph)
    np.testing.assert_allclose(cap.x[-1], want, rtol=1e-15)
    np.testing.assert_allclose(cap.mean, want, rtol=1e-12)
    assert cap.t_end_s - cap.t_start_s == pytest.approx(280 / 28e3)
    req = next(p for p in payloads(sent) if p[4] == 0x30)
    assert req[16:] == struct.pack("<II", 280, 2000)


def test_recorded_replies_are_parsed(board_link) -> None:
    """Replies recorded as hex (packed by hand), parsed into the driver's records."""
    board, t, sent = board_link
    fpga = Fpga(t, limits=Limits())
    head = struct.pack("<BBHBBHQ", 1, 2, 0, 0x51, 0, 0, 3_000_000_000)
    body = struct.pack("<?ddI", True, 180.0, 250.0, 3) + b"".join(
        struct.pack("<????dd", True, ch == 2, False, False, 90.0 + ch, 0.1 * ch)
        for ch in (1, 2, 3))
    recorded = head + body

    def replay(payload: bytes) -> list[bytes]:
        m = C.decode_request(payload)
        return [recorded[:2] + struct.pack("<H", m.seq) + recorded[4:]]

    board.handle = replay
    amps = Amplifiers(t, limits=Limits())
    st_ = amps.status()
    assert st_.enabled and st_.gain_v == 180.0 and st_.v_max == 250.0 and st_.clock_s == 3.0
    assert [c.channel for c in st_.channels] == [1, 2, 3]
    assert st_.channels[1].faults == ["over-current"] and st_.channels[2].voltage_v == 93.0
    assert st_.describe_faults() == "channel 2: over-current"
    with pytest.raises(AmplifierFault, match="channel 2: over-current") as info:
        amps.check()
    assert info.value.faults == [(2, "over-current")] and info.value.exit_code == 3
    assert fpga.identity.n_channels == 3


# ------------------------------------------------------------------ limits refused

def test_amplitude_above_max_drive_is_refused_not_clipped(board_link) -> None:
    board, fpga, sent = make_fpga(board_link, max_drive=0.6)
    n0 = len(sent)
    with pytest.raises(InputError, match=r"channel 2 amplitude 0.7 exceeds .*max_drive = 0.6"):
        fpga.set_drive([0.5, 0.7, 0.1], [0, 0, 0])
    bad = ControlPath(-1, 1, np.full((3, 3), 0.65), np.zeros((3, 3)))
    with pytest.raises(InputError, match="load_path: channel 1 .point 0. amplitude 0.65"):
        fpga.load_path(bad)
    with pytest.raises(InputError, match="expected 3 values"):
        fpga.set_drive([0.1, 0.1], [0, 0])
    assert len(sent) == n0                                # nothing was sent
    fpga.set_drive([0.6, 0.6, 0.6], [0, 0, 0])             # exactly at the limit passes


def test_voltage_limit_with_the_racks_real_gain() -> None:
    lim = Limits(max_drive=0.8, full_scale_V=200.0).with_amplifier(gain_v=250.0, v_max=300.0)
    assert lim.max_voltage_V == 160.0
    assert lim.max_amplitude == pytest.approx(160.0 / 250.0)
    with pytest.raises(InputError, match="voltage limit 160 V"):
        lim.check_amplitudes([0.65, 0, 0], "set_drive")
    lim.check_amplitudes([0.64, 0, 0], "set_drive")
    assert Limits(max_drive=1.0, full_scale_V=200).with_amplifier(200, 150).max_amplitude == 0.75


def test_slew_limit_ramps_refuses_fast_ramps_and_steps(board_link) -> None:
    board, fpga, sent = make_fpga(board_link, max_slew_per_s=2.0)
    fpga.frequency_hz = 28e3
    fpga.set_drive([0.3, 0.3, 0.3], [0, 0, 0])             # latched while off
    with pytest.raises(InputError, match=r"output_enable\(1\).*0.3 of full scale at once"):
        fpga.output_enable(True)
    fpga.set_drive([0, 0, 0], [0, 0, 0])
    fpga.output_enable(True)
    with pytest.raises(InputError, match=r"ramp_s = 0.05 s .* above limits.max_slew_per_s = 2"):
        fpga.set_drive([0.3, 0.3, 0.3], [0, 0, 0], ramp_s=0.05)
    assert fpga.set_drive([0.3, 0.2, 0.1], [0, 0, 0]) == pytest.approx(0.15)
    assert fpga.set_drive([0.3, 0.2, 0.1], [0, 1, 2]) == 0.0   # phases only: no ramp
    fpga.set_drive([0.3, 0.2, 0.1], [0, 0, 0], ramp_s=1.0)     # slower is fine
    # the path: set_u to a point with another amplitude is a step
    amps = np.tile(np.linspace(0.1, 0.5, 5)[:, None], (1, 3))
    fpga.load_path(ControlPath(-1, 1, amps, np.zeros((5, 3))))
    fpga.ramp_to_u(0.0)                                         # 0.3 everywhere at u = 0
    fpga.set_u(0.0 + 0.5 * STEP_WINDOW_S * 2.0 / 0.2)           # within one step
    with pytest.raises(InputError, match=r"set_u\(1\)"):
        fpga.set_u(1.0)
    # modulation faster than the slew allows: |da/du| = 0.2, 2 pi f U0 0.2 > 2
    with pytest.raises(InputError, match="modulate: .* above limits.max_slew_per_s"):
        fpga.modulate(0.0, 0.5, 5.0, 1.0)
    fpga.modulate(0.0, 0.1, 5.0, 0.1)                          # 0.63/s is fine


def test_speed_limit_on_the_reference_and_on_measured_motion(board_link) -> None:
    board, fpga, sent = make_fpga(board_link, max_speed_rad_s=10.0)
    fpga.load_calibration({"line": {"s2": 0.5, "c2": 1, "s3": 0.5, "c3": 1}})
    with pytest.raises(InputError, match="run_loop reference: commands 20 rad/s"):
        fpga.run_loop([(0.0, 0.0), (0.5, 10.0)], duration_s=1.0)
    fpga.run_loop([(0.0, 0.0), (0.0, 10.0)], duration_s=0.01)   # a step is allowed
    tripped: list[str] = []
    enc = Encoder(fpga, on_overspeed=tripped.append)
    board.speed_counts_s = 12.0 * CPR / TWO_PI                   # 12 rad/s
    with pytest.raises(HardwareError, match="over-speed: 12 rad/s in encoder capture"):
        enc.capture(1000.0, 0.2)
    assert tripped and "switched off" in tripped[0]


# ------------------------------------------------------------------ encoder

def test_encoder_counts_to_radians_position_and_speed(board_link) -> None:
    board, fpga, sent = make_fpga(board_link)
    enc = Encoder(fpga)
    board.counts0 = 4096
    pos = enc.read()
    assert pos.counts == 4096 and pos.theta_rad == pytest.approx(math.pi / 2) and pos.encoder_ok
    assert counts_to_rad(-CPR, CPR) == pytest.approx(-TWO_PI)
    assert rad_to_counts(math.pi, CPR) == 8192
    board.speed_counts_s = 3.0 * CPR / TWO_PI                    # 3 rad/s
    log = enc.capture(2000.0, 0.5)
    assert len(log.t_s) == 1000
    np.testing.assert_allclose(np.diff(log.t_s), 5e-4)
    assert log.mean_speed() == pytest.approx(3.0, rel=1e-4)
    v = log.velocity(0.02)
    q = TWO_PI / CPR
    # quantisation bound of the 41-sample fit at 0.5 ms: q/sqrt(12)/sqrt(sum (k dt)^2)
    m = 20
    sigma = q / math.sqrt(12) / (5e-4 * math.sqrt(m * (m + 1) * (2 * m + 1) / 3))
    assert np.max(np.abs(v[m:-m] - 3.0)) < 6 * sigma
    assert np.max(np.abs(v - 3.0)) < 0.05                         # ends, one-sided fits
    req = next(p for p in payloads(sent) if p[4] == 0x22)
    assert req[16:] == struct.pack("<dd", 2000.0, 0.5)


def test_unwrap_single_turn_and_i32_readings() -> None:
    true = np.arange(0, 100_000, 997, dtype=np.int64) - 30_000     # crosses many turns
    np.testing.assert_array_equal(unwrap_counts(true % CPR, CPR, start=true[0]), true)
    big = np.array([2**31 - 10, 2**31 - 1, 2**31 + 50], dtype=np.int64)
    as_i32 = big.astype(np.uint32).view(np.int32)
    assert as_i32[-1] < 0
    np.testing.assert_array_equal(unwrap_counts(as_i32, 1 << 32), big)


@settings(max_examples=60, deadline=None)
@given(st.floats(-40, 40), st.floats(-3, 3), st.integers(50, 400))
def test_velocity_recovers_a_quadratic_trajectory(w0: float, acc: float, n: int) -> None:
    """A local line fit is exact for a line and has O(window^2) bias on a parabola: the
    derivative of a quadratic is recovered exactly at the centre of a symmetric window."""
    t = np.arange(n) * 1e-3
    theta = 0.3 + w0 * t + 0.5 * acc * t**2
    v = velocity(t, theta, window_s=0.01)
    np.testing.assert_allclose(v[5:-5], w0 + acc * t[5:-5], atol=1e-9 * (1 + abs(w0)))


# ------------------------------------------------------------------ amplifiers

def test_amplifier_enable_disable_faults_name_the_channel(board_link) -> None:
    board, t, sent = board_link
    amps = Amplifiers(t, limits=Limits())
    amps.enable()
    assert board.amp_on and amps.enabled
    n0 = len(sent)
    amps.disable()
    assert payloads(sent[n0:]) == [hdr(C.decode_request(payloads(sent[n0:])[0]).seq, 0x50)
                                   + b"\x00"]
    assert not board.amp_on
    board.amp_faults = {3: "dead", 1: "tripped"}
    with pytest.raises(AmplifierFault, match="channel 1: trip; channel 3: dead"):
        amps.enable()
    assert amps.clear_faults() is True and board.amp_faults == {3: "dead"}
    # a fault the host does not see in its status first is still named
    board.amp_faults = {}
    orig = board.handle

    def refuse(payload: bytes) -> list[bytes]:
        if payload[4] == 0x50 and payload[16] == 1:
            board.amp_faults = {2: "over_current"}
        return orig(payload)

    board.handle = refuse
    with pytest.raises(AmplifierFault, match="refused to enable: channel 2: over-current"):
        amps.enable()


def test_long_operation_ending_in_faults(board_link) -> None:
    board, fpga, sent = make_fpga(board_link)
    fpga.describe_amp_fault = lambda: "channel 2: over-current"
    fpga.frequency_hz = 28e3
    board.end_status = P.Status.AMP_FAULT
    with pytest.raises(HardwareError, match="amplifier fault: channel 2: over-current"):
        fpga.capture_sensors(100)
    board.end_status = P.Status.ENCODER_LOST
    with pytest.raises(HardwareError, match="encoder signal was lost"):
        Encoder(fpga).capture(100.0, 0.1)
    board.end_status = P.Status.ABORTED
    with pytest.raises(P.DeviceError, match="ABORTED"):
        fpga.capture_sensors(100)


def test_device_of_another_protocol_version_is_refused(board_link) -> None:
    board, t, sent = board_link
    orig = board.handle

    def v2(payload: bytes) -> list[bytes]:
        out = orig(payload)
        m = C.decode_reply(out[0])
        if m.name == "identify":
            f = dict(m.fields, proto_major=2)
            out = [C.encode_reply("identify", m.seq, 0, **f)]
        return out

    board.handle = v2
    with pytest.raises(HardwareError, match="speaks protocol 2.0; labctl speaks 1.1"):
        Fpga(t)


def test_calibration_formats() -> None:
    line = {"s2": 0.3, "c2": 1.1, "s3": 0.2, "c3": 0.9}
    p = ControlPath.from_calibration({"line": line}, 3, default_amplitude=0.4, n_points=11)
    np.testing.assert_array_equal(p.amplitudes, 0.4)
    p = ControlPath.from_calibration({"line": line, "amplitudes": 0.2}, 3)
    np.testing.assert_array_equal(p.amplitudes, 0.2)
    p = ControlPath.from_calibration({"line": line, "u": [-1, 1],
                                      "amplitudes": [[0.1, 0.2, 0.3], [0.3, 0.2, 0.1]]}, 3,
                                     n_points=5)
    np.testing.assert_allclose(p.amplitudes[:, 0], [0.1, 0.15, 0.2, 0.25, 0.3])
    assert p.max_slope() == pytest.approx(0.1)
    for bad, msg in [({}, "no 'line'"), ({"line": {"s2": 1}}, "needs numbers"),
                     ({"line": line, "amplitudes": [1, 2]}, "must be one number")]:
        with pytest.raises(InputError, match=msg):
            ControlPath.from_calibration(bad, 3)
    with pytest.raises(InputError, match="defined for 3 actuators"):
        ControlPath.from_calibration({"line": line}, 4)


def test_tcp_board_serves_threads() -> None:
    srv = TcpBoard()
    try:
        with Transport(srv.url, timeout=FAST, lock_dir="/tmp") as t:
            fpga = Fpga(t)
            t0 = time.monotonic()
            assert fpga.status().freq_hz == 0.0 and time.monotonic() - t0 < 1
    finally:
        srv.close()


# ------------------------------------------------------------------ frequency tracker

def _tracking_settings():
    from drivers.fpga import TrackingSettings

    w = np.array([[1 + 2j, 0.5j, -1.0], [0.1, 0.2 - 1j, 0.0]])
    b = np.array([[3e-6 - 1e-6j, 1e-6, 2e-6j], [1e-7, -1e-6, 0.0]])
    return TrackingSettings(ref_hz=28035.0, w=w, b=b, hbw_hz=(20.0, 20.5),
                            detune=(0.5, -0.5), range_hz=50.0)


def test_tracking_commands_send_exact_bytes(board_link) -> None:
    board, fpga, sent = make_fpga(board_link)
    board.track = True
    fpga.identity = fpga.identify()
    assert fpga.has_tracking and "track" in fpga.identity.capability_names
    fpga.frequency_hz = 28035.0
    fpga.configure_tracking(_tracking_settings())
    req = payloads(sent)[-1]
    assert req[:16] == hdr(req[2] | req[3] << 8, 0x16)
    head = struct.pack("<BdddddIdddddI", 1, 28035.0, 50.0, 5.0, 4.0, 4.0, 128, 0.5, 20.0,
                       20.5, 0.5, -0.5, 6)
    recs = b"".join(struct.pack("<dddd", w.real, w.imag, b.real, b.imag) for w, b in zip(
        [1 + 2j, 0.5j, -1.0, 0.1, 0.2 - 1j, 0.0],
        [3e-6 - 1e-6j, 1e-6, 2e-6j, 1e-7, -1e-6, 0.0], strict=True))
    assert req[16:] == head + recs
    assert len(req) - 16 == 89 + 6 * 32          # the offsets of docs/protocol.md
    st = fpga.track_status()
    assert payloads(sent)[-1][4] == 0x17 and len(payloads(sent)[-1]) == 16
    assert st is not None and st.state == "tracking" and st.freq_hz == 28035.25
    assert st.rate_hz_per_s == 0.5 and st.updates == 7 and not st.lost
    fpga.configure_tracking(None)
    req = payloads(sent)[-1]
    assert req[4] == 0x16 and req[16] == 0 and req[-4:] == struct.pack("<I", 0)
    assert board.tracking is None and fpga.track_status().state == "off"


def test_a_device_without_the_tracker(board_link) -> None:
    from procedures.tracking import track_choice

    board, fpga, sent = make_fpga(board_link)
    assert not fpga.has_tracking
    n = len(sent)
    with pytest.raises(HardwareError, match="no frequency tracker"):
        fpga.configure_tracking(_tracking_settings())
    assert fpga.track_status() is None
    assert len(sent) == n                       # nothing went to the device

    class _Bench:
        pass

    bench = _Bench()
    bench.fpga = fpga  # type: ignore[attr-defined]
    cal = {"tracking": {"ref_hz": 28035.0}}
    choice = track_choice(None, cal, bench)     # type: ignore[arg-type]
    assert not choice.on and "no frequency tracker" in choice.note
    old = track_choice(None, {"line": {}}, bench)  # type: ignore[arg-type]
    assert not old.on and "without a tracking reference" in old.note
    assert not track_choice(False, cal, bench).on  # type: ignore[arg-type]


def test_an_operation_ended_by_a_loss_of_lock(board_link) -> None:
    board, fpga, sent = make_fpga(board_link)
    fpga.frequency_hz = 28e3
    fpga.output_enable(True)
    board.end_status = P.Status.TRACK_LOST
    with pytest.raises(HardwareError, match="lost lock") as exc:
        fpga.capture_sensors(64)
    assert exc.value.exit_code == 3 and not fpga.outputs_on
