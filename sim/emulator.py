"""Serve the emulated bench (:mod:`sim.fpga_device`) on a pseudo-terminal or a local TCP port.

>>> from sim.emulator import start_emulator
>>> with start_emulator(spec, stator, port="tcp") as h:     # doctest: +SKIP
...     Transport(h.url).request("identify")["serial"] == h.serial_number

One serving thread owns the device: it reads request frames, answers them in order, and
between reads resumes the running long operation for a few milliseconds of computing, so
``status`` and ``abort`` are answered while an operation computes. Test-side calls
(:meth:`Emulator.truth`, fault injection) are queued to that thread and run between two
requests, so they never see a half-updated plant.

* ``port="pty"``: a pseudo-terminal; the URL is the slave's path (``/dev/pts/N``). The
  emulator keeps the slave open too, so a client may close and reopen it.
* ``port="tcp"``: ``socket://127.0.0.1:PORT`` bound to 127.0.0.1 only (``tcp_port=0``
  picks a free port); one client at a time, the next one is accepted when it hangs up.
  The device state survives reconnections (the hardware is not reset by a cable).
"""

from __future__ import annotations

import collections
import os
import pty
import queue
import select
import socket
import threading
import time
import tty
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any

import numpy as np

from drivers import protocol as P
from drivers.framing import FrameDecoder, encode_frame
from labctl.core.errors import InputError
from sim.fpga_device import Device

#: computing slice between two looks at the port while an operation runs, s
SLICE_S = 0.004


class _Link:
    """A connected byte stream: a TCP connection or the pty master."""

    def __init__(self, fd: int, sock: socket.socket | None = None) -> None:
        self.fd = fd
        self.sock = sock

    def read(self) -> bytes | None:
        """Available bytes; None if there were none after all, b"" if the peer hung up."""
        try:
            if self.sock is not None:
                return self.sock.recv(1 << 16)
            return os.read(self.fd, 1 << 16)
        except BlockingIOError:
            return None
        except OSError:
            return b""

    def write(self, data: bytes) -> bool:
        view = memoryview(data)
        try:
            while view:
                if self.sock is not None:
                    sent = self.sock.send(view)
                else:
                    try:
                        sent = os.write(self.fd, view)
                    except BlockingIOError:
                        select.select([], [self.fd], [], 0.05)
                        continue
                view = view[sent:]
        except OSError:
            return False
        return True

    def close(self) -> None:
        if self.sock is not None:
            try:
                self.sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            self.sock.close()


class Faults:
    """Fault injection of a running emulator (for tests; procedures never touch it).

    Attributes
    ----------
    corrupt_rate : float
        Fraction of the bytes of every frame the device sends that are flipped (0..1).
    delay_s : float
        Wall-clock delay before every reply, s.
    """

    def __init__(self, emu: Emulator, corrupt_rate: float = 0.0) -> None:
        self._emu = emu
        self.corrupt_rate = float(corrupt_rate)
        self.delay_s = 0.0
        self._drop_replies = 0
        self._drop_events = 0
        self._disconnect_after: int | None = None

    def drop_replies(self, n: int = 1) -> None:
        """Send no reply to the next ``n`` requests (they are still executed)."""
        self._drop_replies += int(n)

    def drop_events(self, n: int = 1) -> None:
        """Lose the next ``n`` ``op_done`` events."""
        self._drop_events += int(n)

    def disconnect_after(self, n_frames: int = 0) -> None:
        """Hang up after sending ``n_frames`` more frames: the next request after them gets
        no reply, the link closes instead. On a pty the master side closes and the emulator
        stops serving (an unplugged USB adapter); on TCP the connection closes and the next
        client is accepted (the device keeps its state)."""
        self._disconnect_after = int(n_frames)

    def amp_fault(self, channel: int, kind: str) -> None:
        """Latch an amplifier fault on channel 1..n: ``overcurrent``, ``dead`` or ``trip``."""
        self._emu.call(lambda d: d.inject_amp_fault(channel, kind))

    def encoder_loss(self, lost: bool = True) -> None:
        """The encoder signal goes (True) or comes back (False)."""
        self._emu.call(lambda d: d.set_encoder_lost(lost))

    def clear(self) -> None:
        """Stop corrupting, delaying, dropping and disconnecting."""
        self.corrupt_rate = 0.0
        self.delay_s = 0.0
        self._drop_replies = self._drop_events = 0
        self._disconnect_after = None


class Emulator:
    """A running emulated bench: its URL, ground truth, fault injection and stop.

    Built by :func:`start_emulator`; a context manager (``stop`` on exit).

    Attributes
    ----------
    url : str
        ``/dev/pts/N`` or ``socket://127.0.0.1:PORT``.
    serial_number : str
        The FPGA's serial number, ``spec.bench_id``.
    faults : Faults
        Fault injection.
    device : Device
        The device model (touch it only through :meth:`call`).
    """

    def __init__(self, device: Device, serial_number: str, port: str = "pty",
                 tcp_port: int = 0, corrupt_rate: float = 0.0) -> None:
        if port not in ("pty", "tcp"):
            raise InputError(f"emulator port {port!r}: expected 'pty' or 'tcp'")
        self.device = device
        self.serial_number = serial_number
        self.faults = Faults(self, corrupt_rate)
        self.port_kind = port
        self._rng = np.random.default_rng([device.prm.seed, 3])
        self._stop = threading.Event()
        self._calls: queue.SimpleQueue = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._server: socket.socket | None = None
        self._fds: tuple[int, int] | None = None
        self.frames_in = 0
        self.frames_out = 0
        self.bad_frames = 0
        self.log: collections.deque[str] = collections.deque(maxlen=200)
        if port == "tcp":
            srv = socket.create_server(("127.0.0.1", int(tcp_port)))
            srv.setblocking(False)
            self._server = srv
            self.url = f"socket://127.0.0.1:{srv.getsockname()[1]}"
        else:
            master, slave = pty.openpty()
            tty.setraw(master)
            tty.setraw(slave)
            os.set_blocking(master, False)
            self._fds = (master, slave)
            self.url = os.ttyname(slave)

    # ------------------------------------------------------------------ lifetime

    def start(self) -> Emulator:
        self._thread = threading.Thread(target=self._serve, name=f"emulator {self.url}",
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving, close the port (idempotent)."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(5)
        self._close_port()

    def _close_port(self) -> None:
        if self._server is not None:
            self._server.close()
            self._server = None
        if self._fds is not None:
            for fd in self._fds:
                try:
                    os.close(fd)
                except OSError:
                    pass
            self._fds = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def __enter__(self) -> Emulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def __repr__(self) -> str:
        return f"<Emulator {self.url} serial={self.serial_number}>"

    # ------------------------------------------------------------------ test API

    def call(self, fn: Callable[[Device], Any], timeout: float = 10.0) -> Any:
        """Run ``fn(device)`` on the serving thread between two requests; return its result."""
        if not self.running:
            return fn(self.device)
        fut: Future = Future()
        self._calls.put((fn, fut))
        return fut.result(timeout)

    def truth(self) -> dict[str, Any]:
        """Planted parameters and the true state now (idle time brought up to date)."""

        def get(d: Device) -> dict[str, Any]:
            d.sync()
            return d.truth()

        out = self.call(get)
        out["serial_number"] = self.serial_number
        out["url"] = self.url
        return out

    # ------------------------------------------------------------------ serving

    def _run_calls(self) -> None:
        while True:
            try:
                fn, fut = self._calls.get_nowait()
            except queue.Empty:
                return
            try:
                fut.set_result(fn(self.device))
            except BaseException as exc:  # hand it to the caller
                fut.set_exception(exc)

    def _serve(self) -> None:
        try:
            while not self._stop.is_set():
                link = self._accept()
                if link is None:
                    continue
                if not self._serve_link(link):
                    break
        finally:
            if self._fds is not None and self._stop.is_set():
                self._close_port()

    def _accept(self) -> _Link | None:
        if self._fds is not None:
            return _Link(self._fds[0])
        srv = self._server
        if srv is None:
            self._stop.set()
            return None
        # no client: keep the device alive (watchdog, a running operation)
        ready, _, _ = select.select([srv], [], [], self._idle_wait())
        self._run_calls()
        for ev in self.device.poll(budget_s=SLICE_S):
            self.log.append("event dropped: no client")
            del ev
        if not ready:
            return None
        try:
            conn, _ = srv.accept()
        except OSError:
            return None
        conn.setblocking(False)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return _Link(conn.fileno(), conn)

    def _idle_wait(self) -> float:
        d = self.device
        if d.op_running:
            return 0.0 if not d.realtime else 0.001
        return min(0.02, d.next_deadline(d.clock()))

    def _serve_link(self, link: _Link) -> bool:
        """Serve one connection; False if the emulator must stop serving (pty hung up)."""
        dec = FrameDecoder(P.MAX_MESSAGE)
        dev = self.device
        try:
            while not self._stop.is_set():
                ready, _, _ = select.select([link.fd], [], [], self._idle_wait())
                self._run_calls()
                if ready:
                    data = link.read()
                    if data == b"":
                        if link.sock is not None:
                            return True          # TCP client hung up: accept the next one
                        time.sleep(0.01)         # pty: EIO while nobody has the slave open
                        continue
                    if data is None:
                        data = b""
                    if self.faults._disconnect_after == 0:
                        # the frames already sent have had time to arrive: hang up now,
                        # on the next request, which gets no reply
                        return self._hangup(link)
                    bad = dec.bad_frames
                    for payload in dec.feed(data):
                        self.frames_in += 1
                        for msg in dev.handle(payload):
                            if not self._send(link, msg):
                                return self._hangup(link)
                    self.bad_frames += dec.bad_frames - bad
                for msg in dev.poll(budget_s=SLICE_S):
                    if not self._send(link, msg):
                        return self._hangup(link)
        finally:
            if link.sock is not None:
                link.close()
        return False

    def _hangup(self, link: _Link) -> bool:
        self.faults._disconnect_after = None
        self.log.append("hang-up")
        if link.sock is not None:
            link.close()
            return True
        # a pty cannot be unplugged and replugged under the same name: stop serving
        self._stop.set()
        self._close_port()
        return False

    def _send(self, link: _Link, msg: bytes) -> bool:
        f = self.faults
        kind = msg[1]
        if kind == P.Kind.REPLY and f._drop_replies > 0:
            f._drop_replies -= 1
            self.log.append(f"reply dropped: seq {int.from_bytes(msg[2:4], 'little')}")
            return True
        if kind == P.Kind.EVENT and f._drop_events > 0:
            f._drop_events -= 1
            self.log.append("event dropped")
            return True
        frame = encode_frame(msg)
        if f.corrupt_rate > 0:
            b = np.frombuffer(frame, np.uint8).copy()
            hit = self._rng.random(len(b)) < f.corrupt_rate
            if hit.any():
                b[hit] ^= self._rng.integers(1, 256, int(hit.sum()), dtype=np.uint8)
                frame = b.tobytes()
        if kind == P.Kind.REPLY and f.delay_s > 0:
            time.sleep(f.delay_s)
        # count before writing: the peer may react (and the test set a new fault) at once
        self.frames_out += 1
        if f._disconnect_after is not None and f._disconnect_after > 0:
            f._disconnect_after -= 1
        return link.write(frame)


def start_emulator(spec: Any, stator: dict[str, Any], port: str = "pty", realtime: bool = False,
                   *, tcp_port: int = 0, idle: str = "wall") -> Emulator:
    """Start an emulated bench serving the wire protocol; return its running handle.

    Parameters
    ----------
    spec : labctl.core.config.EmulatorSpec
        The bench's ``[emulator]`` section (planted physics, seed).
    stator : dict
        ``BenchConfig.stator`` (k, n, radii, nominal frequency).
    port : {"pty", "tcp"}
        A pseudo-terminal (URL ``/dev/pts/N``) or TCP on 127.0.0.1 (``socket://``).
    realtime : bool
        Pace long operations to the wall clock (default: as fast as possible).
    tcp_port : int
        TCP port (0: any free one).
    idle : {"wall", "frozen"}
        Idle time passes at the wall-clock rate (default), or not at all (tests).

    Returns
    -------
    Emulator
        Started; ``stop()`` it (or use it as a context manager).
    """
    serial = spec.bench_id
    corrupt = float(spec.params.get("faults", {}).get("corrupt_rate", 0.0))
    device = Device(spec.params, stator, serial, realtime=realtime, idle=idle)
    return Emulator(device, serial, port=port, tcp_port=tcp_port,
                    corrupt_rate=corrupt).start()
