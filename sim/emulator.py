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

Opening the port and moving bytes is :mod:`sim.port`; this module serves the protocol on it
and carries the test API.
"""

from __future__ import annotations

import collections
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any

import numpy as np

from drivers import protocol as P
from drivers.framing import FrameDecoder, encode_frame
from sim.fpga_device import Device
from sim.port import Link, Port

#: computing slice between two looks at the port while an operation runs, s
SLICE_S = 0.004


class Faults:
    """Fault injection of a running emulator (for tests; procedures never touch it).

    Attributes
    ----------
    corrupt_rate : float
        Fraction of the bytes of every frame the device sends that are flipped (0..1).
    corrupt_request_rate : float
        Fraction of the bytes the device receives that are flipped (0..1).
    delay_s : float
        Wall-clock delay before every reply, s.
    """

    def __init__(self, emu: Emulator, corrupt_rate: float = 0.0,
                 corrupt_request_rate: float = 0.0) -> None:
        self._emu = emu
        self.corrupt_rate = float(corrupt_rate)
        self.corrupt_request_rate = float(corrupt_request_rate)
        self.delay_s = 0.0
        self._drop_replies = 0
        self._drop_requests = 0
        self._drop_events = 0
        self._disconnect_after: int | None = None

    def drop_replies(self, n: int = 1) -> None:
        """Send no reply to the next ``n`` requests (they are still executed)."""
        self._drop_replies += int(n)

    def drop_requests(self, n: int = 1) -> None:
        """Lose the next ``n`` request frames on the way in (never executed, never
        answered), as a request hit by a byte error."""
        self._drop_requests += int(n)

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
        self.corrupt_rate = self.corrupt_request_rate = 0.0
        self.delay_s = 0.0
        self._drop_replies = self._drop_requests = self._drop_events = 0
        self._disconnect_after = None


class Emulator:
    """A running emulated bench: its URL, ground truth, fault injection and stop.

    Built by :func:`start_emulator`; a context manager (``stop`` on exit).

    Attributes
    ----------
    url : str
        ``/dev/pts/N`` or ``socket://127.0.0.1:PORT``.
    port : sim.port.Port
        The opened port (closed by :meth:`stop`).
    serial_number : str
        The FPGA's serial number, ``spec.bench_id``.
    faults : Faults
        Fault injection.
    device : Device
        The device model (touch it only through :meth:`call`).
    """

    def __init__(self, device: Device, serial_number: str, port: str = "pty",
                 tcp_port: int = 0, corrupt_rate: float = 0.0,
                 corrupt_request_rate: float = 0.0) -> None:
        self.port = Port(port, tcp_port)
        self.url = self.port.url
        self.device = device
        self.serial_number = serial_number
        self.faults = Faults(self, corrupt_rate, corrupt_request_rate)
        self._rng = np.random.default_rng([device.prm.seed, 3])
        self._stop = threading.Event()
        self._calls: queue.SimpleQueue = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self.frames_in = 0
        self.frames_out = 0
        self.bad_frames = 0
        self.log: collections.deque[str] = collections.deque(maxlen=200)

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
        self.port.close()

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

    def settle(self, duration_s: float) -> None:
        """Let ``duration_s`` of bench time pass on the device now (:meth:`Device.idle_for`):
        a test's "after the state has settled", deterministic with frozen idle."""
        self.call(lambda d: d.idle_for(duration_s), timeout=max(10.0, 5 * duration_s))

    def settle_until_still(self, still_s: float = 0.5, timeout_s: float = 30.0,
                           step_s: float = 0.05) -> float:
        """Let bench time pass in ``step_s`` steps until the rotor's true speed has been zero
        for ``still_s``; returns the bench time that passed. One call on the serving thread
        (a request round trip per step would cost a test seconds). AssertionError if the
        rotor is still moving after ``timeout_s``: a test's "after the state has settled"."""

        def run(d: Device) -> float:
            d.sync()
            waited = since = 0.0
            while waited < timeout_s:
                moving = abs(d.plant.truth()["speed_rad_s"]) > 1e-6
                since = 0.0 if moving else since + step_s
                if since >= still_s:
                    return waited
                d.idle_for(step_s)
                waited += step_s
            raise AssertionError(f"the rotor did not come to rest within {timeout_s:g} s")

        return self.call(run, timeout=max(10.0, 5 * timeout_s))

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
            if self.port.kind == "pty" and self._stop.is_set():
                self.port.close()

    def _accept(self) -> Link | None:
        port = self.port
        if not port.is_open:
            self._stop.set()
            return None
        if port.kind == "pty":
            return port.pty_link()
        # no client: keep the device alive (watchdog, a running operation)
        ready = port.wait_client(self._idle_wait())
        self._run_calls()
        for ev in self.device.poll(budget_s=SLICE_S):
            self.log.append("event dropped: no client")
            del ev
        return port.accept() if ready else None

    def _idle_wait(self) -> float:
        d = self.device
        if d.op_running:
            return 0.0 if not d.realtime else 0.001
        return min(0.02, d.next_deadline(d.clock()))

    def _serve_link(self, link: Link) -> bool:
        """Serve one connection; False if the emulator must stop serving (pty hung up)."""
        dec = FrameDecoder(P.MAX_MESSAGE)
        dev = self.device
        try:
            while not self._stop.is_set():
                ready = link.readable(self._idle_wait())
                self._run_calls()
                if ready:
                    data = link.read()
                    if data == b"":
                        if link.is_tcp:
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
                    for payload in dec.feed(self._corrupt(data,
                                                          self.faults.corrupt_request_rate)):
                        self.frames_in += 1
                        if self.faults._drop_requests > 0:
                            self.faults._drop_requests -= 1
                            self.log.append("request dropped")
                            continue
                        for msg in dev.handle(payload):
                            if not self._send(link, msg):
                                return self._hangup(link)
                    self.bad_frames += dec.bad_frames - bad
                for msg in dev.poll(budget_s=SLICE_S):
                    if not self._send(link, msg):
                        return self._hangup(link)
        finally:
            link.close()
        return False

    def _hangup(self, link: Link) -> bool:
        self.faults._disconnect_after = None
        self.log.append("hang-up")
        if link.is_tcp:
            link.close()
            return True
        # a pty cannot be unplugged and replugged under the same name: stop serving
        self._stop.set()
        self.port.close()
        return False

    def _send(self, link: Link, msg: bytes) -> bool:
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
        frame = self._corrupt(encode_frame(msg), f.corrupt_rate)
        if kind == P.Kind.REPLY and f.delay_s > 0:
            time.sleep(f.delay_s)
        # count before writing: the peer may react (and the test set a new fault) at once
        self.frames_out += 1
        if f._disconnect_after is not None and f._disconnect_after > 0:
            f._disconnect_after -= 1
        return link.write(frame)


    def _corrupt(self, data: bytes, rate: float) -> bytes:
        """``data`` with each byte flipped (xor a random non-zero byte) with probability
        ``rate``."""
        if rate <= 0 or not data:
            return data
        b = np.frombuffer(data, np.uint8).copy()
        hit = self._rng.random(len(b)) < rate
        if hit.any():
            b[hit] ^= self._rng.integers(1, 256, int(hit.sum()), dtype=np.uint8)
        return b.tobytes()


#: environment variable that sets the default idle mode of every emulator started
IDLE_ENV = "LABCTL_EMULATOR_IDLE"


def idle_mode() -> str:
    """The idle mode ``LABCTL_EMULATOR_IDLE`` asks for (``"wall"`` when unset).

    Raises
    ------
    InputError
        Any other value than ``wall`` or ``frozen``.
    """
    import os

    from labctl.core.errors import InputError

    mode = os.environ.get(IDLE_ENV, "").strip().lower() or "wall"
    if mode not in ("wall", "frozen"):
        raise InputError(f"{IDLE_ENV}={os.environ[IDLE_ENV]!r}: expected 'wall' or 'frozen'",
                         hint=f"unset {IDLE_ENV} for an emulator whose idle time passes at "
                         "the wall clock")
    return mode


def start_emulator(spec: Any, stator: dict[str, Any], port: str = "pty", realtime: bool = False,
                   *, tcp_port: int = 0, idle: str | None = None) -> Emulator:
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
    idle : {"wall", "frozen"}, optional
        Idle time passes at the wall-clock rate, or not at all (deterministic runs: the
        host's computing time between requests is not bench time). Default: the
        environment variable ``LABCTL_EMULATOR_IDLE`` (:data:`IDLE_ENV`), else ``"wall"``.

    Returns
    -------
    Emulator
        Started; ``stop()`` it (or use it as a context manager).
    """
    serial = spec.bench_id
    faults = spec.params.get("faults", {})
    idle = idle_mode() if idle is None else idle
    device = Device(spec.params, stator, serial, realtime=realtime, idle=idle)
    return Emulator(device, serial, port=port, tcp_port=tcp_port,
                    corrupt_rate=float(faults.get("corrupt_rate", 0.0)),
                    corrupt_request_rate=float(faults.get("corrupt_request_rate",
                                                          0.0))).start()
