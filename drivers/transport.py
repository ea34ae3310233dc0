"""The host side of the wire protocol over any pyserial URL.

:class:`Transport` owns one port: it frames and sends requests, matches replies by
sequence number, checks every CRC, resends idempotent commands a bounded number of times,
refuses to share its port with a second process, and logs every exchange (logger
``labctl.wire`` at DEBUG; optionally a wire-log file with hex and decoded text).

Long operations (``kind == "long"`` in the command table) are started with
:meth:`Transport.start`, which returns the device's immediate ACK, and finished with
:meth:`Transport.wait_done`, which blocks on the serial port (never on a sleep) until the
device's ``op_done`` event arrives; when the line stays silent it polls ``status``, which
also recovers a lost event. :meth:`Transport.run` does both.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import fcntl
import logging
import os
import re
import select
import socket
import stat
import threading
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, TextIO

import drivers.codec as C
import drivers.protocol as P
from drivers.framing import FrameDecoder, encode_frame
from labctl.core.errors import HardwareError, InputError

log = logging.getLogger("labctl.wire")

DEFAULT_TIMEOUT = 1.0
DEFAULT_RETRIES = 2
DEFAULT_BAUDRATE = 921600
#: An exchange gives up after this long even while bytes keep arriving.
MAX_EXCHANGE_S = 120.0
#: Longest silence towards a device at its power-up watchdog (2 s), s.
KEEPALIVE_S = 0.5
#: Extra attempts of an idempotent command whose replies arrive corrupted: the link is
#: alive but noisy, unlike a silent one (whose attempts ``retries`` bounds).
NOISY_RETRIES = 6


class PortBusyError(HardwareError):
    """Another process (or another Transport in this one) holds the port.

    Attributes
    ----------
    holder_pid : int or None
        The pid the port's lock file names (None: unknown, e.g. pyserial's exclusive lock).
    lock_file : Path or None
        The lock file.
    """

    def __init__(self, message: str, *, hint: str | None = None,
                 holder_pid: int | None = None, lock_file: Path | None = None) -> None:
        super().__init__(message, hint=hint)
        self.holder_pid = holder_pid
        self.lock_file = lock_file


def lock_holders(path: Path) -> set[int] | None:
    """Pids holding an ``flock`` on the lock file ``path``, from ``/proc/locks`` (Linux);
    None where that cannot be read. Empty: nobody holds it (or the file is gone)."""
    try:
        st = os.stat(path)
        table = Path("/proc/locks").read_text()
    except OSError:
        return None if not os.path.exists("/proc/locks") else set()
    pids: set[int] = set()
    for line in table.splitlines():
        parts = line.split()
        # "1: FLOCK  ADVISORY  WRITE 4242 fd:01:1234567 0 EOF"; waiters are "1: -> FLOCK ..."
        if len(parts) < 6 or parts[1] != "FLOCK":
            continue
        try:
            major, minor, inode = parts[5].split(":")
            same = (int(inode) == st.st_ino and int(major, 16) == os.major(st.st_dev)
                    and int(minor, 16) == os.minor(st.st_dev))
            if same:
                pids.add(int(parts[4]))
        except ValueError:
            continue
    return pids


def is_labctl_process(pid: int) -> bool:
    """Whether process ``pid`` runs labctl (its command line, from ``/proc``; False if it
    cannot be read): the console script, ``python -m labctl`` or ``labctl/__main__.py``."""
    try:
        argv = Path(f"/proc/{int(pid)}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return False
    words = [a.decode("utf-8", "replace") for a in argv if a]
    return any(os.path.basename(a) == "labctl" or a.endswith(os.path.join("labctl",
                                                                           "__main__.py"))
               for a in words[:3])


class LinkError(HardwareError):
    """No valid reply: timeout, corrupt frames, a wrong reply, or the link went away."""


def lock_path(url: str, lock_dir: str | os.PathLike = "/tmp") -> Path | None:
    """Advisory lock file guarding ``url``, or None for ``loop://`` (private to a process).

    Device paths are resolved (``/dev/serial/by-id/...`` and ``/dev/ttyUSB0`` share a
    lock); ``spy://`` and URL options (``?logging=debug``) are ignored, so
    ``spy:///dev/ttyUSB0`` and ``/dev/ttyUSB0`` share a lock too.
    """
    target = url.split("?", 1)[0]
    if target.startswith("spy://"):
        target = target[len("spy://"):]
    if target.startswith("loop://"):
        return None
    if "://" not in target:
        target = os.path.realpath(target)
    else:
        target = _network_identity(target)
    key = re.sub(r"[^A-Za-z0-9.-]+", "_", target).strip("_") or "port"
    # one private directory per user: a shared, world-writable one lets anyone plant a
    # symlink where a lock file will be opened
    return Path(lock_dir) / f"labctl-{os.getuid()}" / f"labctl-{key}.lock"


def _network_identity(target: str) -> str:
    """``scheme://host:port`` with the host resolved, every loopback name as 127.0.0.1.

    ``socket://localhost:P`` and ``socket://127.0.0.1:P`` reach the same server, so they
    must share a lock; a host that does not resolve keeps its (lower-cased) name.
    """
    import ipaddress

    m = re.fullmatch(r"([a-z0-9+]+)://\[?([^\]/]*?)\]?:(\d+)/?", target, re.IGNORECASE)
    if not m:
        return target
    scheme, host, port = m.group(1).lower(), m.group(2).lower(), m.group(3)
    try:
        infos = socket.getaddrinfo(host, int(port), proto=socket.IPPROTO_TCP)
        addrs = sorted({str(i[4][0]) for i in infos}, key=lambda a: (":" in a, a))
    except (OSError, UnicodeError, ValueError):
        addrs = []
    if addrs:
        ips = [ipaddress.ip_address(a.split("%", 1)[0]) for a in addrs]
        host = "127.0.0.1" if all(ip.is_loopback for ip in ips) else addrs[0]
    return f"{scheme}://{host}:{port}"


def _private_dir(path: Path) -> None:
    """Make ``path`` (mode 0700) or check that it is this user's own private directory."""
    with contextlib.suppress(FileExistsError):
        os.makedirs(path, mode=0o700)
    st = os.lstat(path)
    if (not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid()
            or st.st_mode & (stat.S_IWGRP | stat.S_IWOTH)):
        raise HardwareError(f"lock directory {path} is not a private directory of this user",
                            hint=f"remove {path}; labctl makes it again (mode 0700)")


def _is_device_path(url: str) -> bool:
    return "://" not in url or url.startswith("spy://")


class _PortLock:
    """``fcntl.flock`` on a lock file holding the owner's pid (released on close/exit)."""

    def __init__(self, path: Path, url: str) -> None:
        self.path = path
        _private_dir(path.parent)
        try:  # never through a symlink, never anything but a plain file of ours
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
        except OSError as exc:
            raise HardwareError(f"lock file {path} of port {url}: cannot open it "
                                f"({exc.strerror})",
                                hint=f"remove {path} if it is a symbolic link") from None
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_uid != os.getuid():
            os.close(fd)
            raise HardwareError(f"lock file {path} of port {url} is not a plain file of yours",
                                hint=f"remove {path}")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = text = ""
            try:
                text = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
                holder = f" (held by pid {int(text)})" if text.isdigit() else ""
            except (OSError, ValueError):
                pass
            os.close(fd)
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise
            raise PortBusyError(
                f"port {url} is in use by another labctl process{holder}",
                hint=f"stop that process (or its emulator/bench session) first; lock file "
                     f"{path}", holder_pid=int(text) if holder else None,
                lock_file=path) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        self.fd: int | None = fd

    def release(self) -> None:
        if self.fd is not None:
            # Truncate first so a stale pid is never reported; the file itself stays
            # (unlinking a lock file races with a process that just opened it).
            os.ftruncate(self.fd, 0)
            os.close(self.fd)
            self.fd = None


def _summary(fields: dict[str, Any], limit: int = 8) -> str:
    """Request fields for logs: scalars as they are, blocks as a record count."""
    parts = []
    for k, v in list(fields.items())[:limit]:
        if isinstance(v, (str, int, float, bool)):
            parts.append(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v!r}")
        else:
            try:
                parts.append(f"{k}=[{len(v)} records]")
            except TypeError:
                parts.append(f"{k}=?")
    return " ".join(parts)


class _Failed(Exception):
    """One exchange failed (internal): reason text; ``noisy`` when frames did arrive (the
    link is alive, the reply was corrupted), not a silence."""

    def __init__(self, text: str, noisy: bool = False) -> None:
        super().__init__(text)
        self.noisy = noisy


class Transport:
    """One open device link, speaking :mod:`drivers.protocol` over :mod:`drivers.framing`.

    Parameters
    ----------
    url : str
        Any pyserial URL: a device path (``/dev/ttyUSB0``, a pty ``/dev/pts/N``),
        ``socket://127.0.0.1:PORT``, ``loop://``, ``spy://PATH?file=...``.
    timeout : float
        Seconds of silence after which an exchange fails (reset while a long reply is
        still arriving, up to :data:`MAX_EXCHANGE_S`).
    retries : int
        Extra attempts for idempotent commands after a silent exchange (timeout); a reply
        that arrives corrupted (CRC, COBS, malformed) allows :data:`NOISY_RETRIES` more.
        Long operations are never resent blindly: a lost ACK is recovered from ``status``
        (:meth:`start`).
    wire_log : path or None
        Append one line per frame (time, direction, message hex, decoded summary).
    baudrate : int
        For real serial ports; ignored by socket/loop URLs.
    lock_dir : path
        Where the advisory lock files live (default ``/tmp``).

    Raises
    ------
    PortBusyError
        The port is held by another process (names the pid when known).
    HardwareError
        The port cannot be opened.
    InputError
        The URL is not a valid pyserial URL.
    """

    def __init__(self, url: str, *, timeout: float = DEFAULT_TIMEOUT,
                 retries: int = DEFAULT_RETRIES, wire_log: str | os.PathLike | None = None,
                 baudrate: int = DEFAULT_BAUDRATE, lock_dir: str | os.PathLike = "/tmp"
                 ) -> None:
        import serial  # pyserial; imported here so `import drivers.transport` stays light

        if not isinstance(url, str) or not url.strip():
            raise InputError(f"invalid port {url!r}", hint="e.g. /dev/ttyUSB0 or "
                             "socket://127.0.0.1:5000")
        if timeout <= 0 or retries < 0:
            raise InputError(f"timeout must be > 0 and retries >= 0 (got {timeout}, "
                             f"{retries})")
        self.url = url
        self.timeout = float(timeout)
        self.retries = int(retries)
        self._serial = serial
        self._lock = threading.RLock()
        self._decoder = FrameDecoder(P.MAX_MESSAGE)
        self._events: collections.deque[P.Message] = collections.deque(maxlen=256)
        self._seq = 0
        self._dirty = True          # the device's receiver may hold a partial frame
        self._last_tx = 0.0         # monotonic time of the last frame sent, s
        self._last_request_seq = 0  # seq of the last attempt of request()
        #: Longest silence towards the device while :meth:`wait_done` waits, s: a quarter
        #: of the device's watchdog (power-up 2 s; follows every ``set_watchdog`` sent).
        self.keepalive_s = KEEPALIVE_S
        self._t0 = time.monotonic()
        self.stats: collections.Counter[str] = collections.Counter()
        self._wire: TextIO | None = None
        path = lock_path(url, lock_dir)
        self._port_lock = _PortLock(path, url) if path is not None else None
        try:
            kwargs: dict[str, Any] = {"baudrate": baudrate, "timeout": 0,
                                      "write_timeout": max(2.0, self.timeout)}
            if _is_device_path(url):
                kwargs["exclusive"] = True
            try:
                self.port = serial.serial_for_url(url, **kwargs)
            except ValueError as exc:
                raise InputError(f"invalid port URL {url!r}: {exc}") from None
            except serial.SerialException as exc:
                text = str(exc)
                if "exclusive" in text.lower():
                    raise PortBusyError(f"port {url} is held exclusively by another "
                                        f"process: {text}",
                                        hint="find it with `fuser " + url + "`") from None
                raise HardwareError(f"cannot open port {url}: {text}",
                                    hint="check the port named in the bench TOML, "
                                    "that the device (or emulator) is running, and "
                                    "permissions (group dialout)") from None
            try:
                self._fd: int | None = self.port.fileno()
            except (AttributeError, OSError, ValueError):
                self._fd = None   # loop:// has no file descriptor
            # a plain serial device (a tty or pty): its bytes are the descriptor's, so a
            # read after select takes them with one os.read (pyserial's read selects
            # again first: a second system call for every chunk of a bulk reply, ~4 kB on
            # a pty); URL handlers (socket://, rfc2217://) keep pyserial's read
            self._raw_fd = (self._fd if type(self.port).__module__ == "serial.serialposix"
                            else None)
            if wire_log is not None:
                self._wire = open(wire_log, "a", encoding="utf-8")  # noqa: SIM115
                self._wire.write(f"# {datetime.now(timezone.utc).isoformat()} open {url}\n")
        except BaseException:
            self._release()
            raise

    # ------------------------------------------------------------------ lifetime

    def close(self) -> None:
        """Close the port, the wire log and release the lock (idempotent)."""
        with self._lock:
            try:
                port: Any = getattr(self, "port", None)
                sock = getattr(port, "_socket", None)
                if sock is not None and type(port).__module__.endswith("protocol_socket"):
                    # pyserial's socket close() sleeps 0.3 s "for quick reconnects"; our
                    # servers (emulator, test devices) do not need it, so close directly.
                    try:
                        sock.shutdown(socket.SHUT_RDWR)
                    except OSError:
                        pass
                    sock.close()
                    port._socket = None
                    port.is_open = False
                elif port is not None and port.is_open:
                    port.close()
            finally:
                self._release()

    def _release(self) -> None:
        if self._wire is not None:
            self._wire.close()
            self._wire = None
        if self._port_lock is not None:
            self._port_lock.release()
            self._port_lock = None

    def __enter__(self) -> Transport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Transport({self.url!r})"

    # ------------------------------------------------------------------ public API

    def request(self, cmd: str, /, *, timeout: float | None = None,
                noisy_retries: int | None = None, **fields: Any) -> P.Message:
        """Send one command and return its checked reply.

        Parameters
        ----------
        cmd : str
            Command name from :data:`drivers.protocol.COMMANDS`.
        timeout : float, optional
            Overrides the transport's silence timeout for this exchange.
        noisy_retries : int, optional
            Overrides the extra attempts after a corrupted reply (default ``retries`` +
            :data:`NOISY_RETRIES`): a bulk read gives up early to ask for a shorter chunk.
        **fields
            The command's request fields (validated before anything is sent).

        Returns
        -------
        Message
            The reply (for a long operation: its ACK, see :meth:`start`).

        Raises
        ------
        InputError
            Invalid field values (nothing was sent).
        DeviceError
            The device answered with an error status (never resent).
        LinkError
            No valid reply after the allowed attempts. For a command that is not
            idempotent this happens after the first failed exchange, since the device
            may have executed it.
        """
        c = P.command(cmd)
        if c.kind == P.E:
            raise InputError(f"{c.name} is an event: only devices send it")
        payload = bytearray(C.encode_request(c, 0, **fields))   # validates first
        silent_budget = self.retries if c.idempotent else 0
        noisy_budget = (silent_budget + NOISY_RETRIES if noisy_retries is None
                        else int(noisy_retries)) if c.idempotent else 0
        silent = noisy = 0
        reasons: list[str] = []
        with self._lock:
            while silent <= silent_budget and noisy <= noisy_budget:
                seq = self._last_request_seq = self._next_seq()
                payload[2:4] = seq.to_bytes(2, "little")
                try:
                    # with no attempt left for a corrupt reply, wait for a good one instead,
                    # unless the caller has a better plan (a bulk read asks for less)
                    reply = self._exchange(c, bytes(payload), seq, timeout,
                                           fail_fast=noisy < noisy_budget
                                           or noisy_retries is not None,
                                           summary=_summary(fields))
                except BaseException as exc:
                    # a Ctrl-C or a link error mid-exchange can leave a partial frame
                    self._dirty = True
                    if not isinstance(exc, _Failed):
                        raise
                    reasons.append(str(exc))
                    self.stats["failed_exchanges"] += 1
                    noisy += exc.noisy
                    silent += not exc.noisy
                    if silent <= silent_budget and noisy <= noisy_budget:
                        self.stats["retries"] += 1
                        log.warning("%s: %s (seq %d); retrying (%d)", self.url, exc, seq,
                                    len(reasons))
                    continue
                reply = C.check(reply, self.url)
                if c.name == "set_watchdog":
                    self.keepalive_s = min(KEEPALIVE_S, float(fields["timeout_s"]) / 4)
                return reply
        if c.idempotent:
            raise LinkError(
                f"no valid reply to {c.name} from {self.url} after {len(reasons)} attempts: "
                + "; ".join(reasons[-3:]),
                hint="check the cable/port and that the device is powered; "
                     "`labctl bench info` identifies it")
        raise LinkError(
            f"no valid reply to {c.name} from {self.url}: {reasons[-1]}; not resent "
            f"because {c.name} is not idempotent: the device may or may not have started it",
            hint="query the device status (op_seq tells whether it started), abort it if "
                 "needed, then start again")

    def start(self, cmd: str, /, *, timeout: float | None = None, **fields: Any
              ) -> P.Message:
        """Start a long operation; return its ACK (``op_id``, ``duration_s``, ``records``).

        A long operation is never resent blindly (it is not idempotent). When its ACK does
        not arrive, ``status`` tells whether the device started it: ``op_seq`` is the seq of
        the request that started the last operation. Started: the ACK is rebuilt from the
        status (``duration_s`` from the request; ``records`` so far). Not started (the
        request itself was lost): it is sent again, at most :attr:`retries` times.

        Raises
        ------
        LinkError
            No ACK and no ``status`` either, or the request lost every time.
        """
        c = P.command(cmd)
        if not c.long:
            raise InputError(f"{c.name} is not a long operation; use request()")
        with self._lock:          # no other thread's request between the start and its check
            for attempt in range(self.retries + 1):
                try:
                    return self.request(c.name, timeout=timeout, **fields)
                except LinkError:
                    seq = self._last_request_seq      # not a keep-alive ping's
                    st = self.request("status")
                    if st["op_seq"] == seq and st["op_cmd"] == c.id:
                        return self._recovered_ack(c, seq, st, fields)
                    if attempt == self.retries:
                        raise
                    self.stats["retries"] += 1
                    log.warning("%s: %s (seq %d) was not received by the device; sending it "
                                "again", self.url, c.name, seq)
        raise AssertionError("unreachable")  # pragma: no cover

    def _recovered_ack(self, c: P.Command, seq: int, st: P.Message, fields: dict[str, Any]
                       ) -> P.Message:
        """The ACK of an operation the device started, whose ACK was lost, from ``status``."""
        if "duration_s" in fields:
            duration = float(fields["duration_s"])
        else:   # capture_sensors: its periods at the drive frequency
            freq = float(st["freq_hz"]) or 1.0
            duration = float(fields.get("n_periods", 0)) * float(fields.get("repeats", 1)) \
                / freq
        self.stats["acks_recovered"] += 1
        log.warning("%s: the ACK of %s (seq %d, op %d) was lost; recovered from status",
                    self.url, c.name, seq, st["op_id"])
        return P.Message(P.Kind.REPLY, c, seq, P.Status.OK, st.clock_ns,
                         {"op_id": st["op_id"], "duration_s": duration,
                          "records": st["op_records"]})

    def wait_done(self, ack: P.Message, *, timeout: float | None = None,
                  check: bool = True) -> P.Message:
        """Block until the long operation ``ack`` started has ended; return its ``op_done``.

        The wait reads the port (it never sleeps a computed time) and holds the transport's
        lock only while it reads, so another thread's requests (the Bench's keep-alive) go
        through during the operation. Whenever the line stays silent for the transport
        timeout it polls ``status``: that proves the device is alive and recovers a lost
        ``op_done`` (the returned event is then rebuilt from the status, with ``seq`` of the
        starting request). It also polls ``status`` when no frame has been sent to the
        device for :attr:`keepalive_s`: a device with capability ``op_watchdog`` counts its
        watchdog during the operation, and must hear from the host.

        Parameters
        ----------
        ack : Message
            The reply of :meth:`start`.
        timeout : float, optional
            Wall-clock limit; default ``1.25 * duration_s + 5 * timeout`` (the device's
            expected duration; an emulator in emulated time finishes much sooner).
        check : bool
            Raise :class:`~drivers.protocol.DeviceError` if the operation did not end OK
            (aborted, encoder lost, watchdog, amplifier fault).
        """
        op_id = ack["op_id"]
        limit = timeout if timeout is not None else 1.25 * ack["duration_s"] + 5 * self.timeout
        t_end = time.monotonic() + limit
        last_rx = time.monotonic()
        while True:
            # The lock is held only to look at the port, never for the whole wait: another
            # thread (the Bench's keep-alive) keeps the device's watchdog fed meanwhile, and
            # the frames it reads queue this operation's op_done for us.
            with self._lock:
                ev = self._pop_event(op_id)
                if ev is None:
                    now = time.monotonic()
                    if now >= t_end:
                        raise LinkError(f"{ack.name} (op {op_id}) on {self.url} did not "
                                        f"finish within {limit:.3g} s",
                                        hint="the operation may still run: send abort")
                    if self._pump(0.0):
                        last_rx = now
                        continue
                    if now - last_rx >= self.timeout or now - self._last_tx >= self.keepalive_s:
                        # silence: prove the device alive and recover a lost op_done; also
                        # the watchdog's traffic when no other thread sends any
                        last_rx = now
                        ev = self._status_event(ack)
            if ev is None:
                self._wait_readable(min(0.05, self.keepalive_s, max(0.0, t_end - now)))
                continue
            if check and ev.status != P.Status.OK:
                st = ev.status.name if isinstance(ev.status, P.Status) else ev.status
                raise P.DeviceError(ack.name, ev.status,
                                    f"op {op_id} ended {st} after {ev['records']} records",
                                    port=self.url)
            return ev

    def run(self, cmd: str, /, *, timeout: float | None = None, **fields: Any
            ) -> tuple[P.Message, P.Message]:
        """Start a long operation and wait for it: returns ``(ack, op_done)``."""
        ack = self.start(cmd, **fields)
        return ack, self.wait_done(ack, timeout=timeout)

    def events(self) -> list[P.Message]:
        """Take the events received so far and not yet consumed by :meth:`wait_done`."""
        with self._lock:
            out = list(self._events)
            self._events.clear()
            return out

    # ------------------------------------------------------------------ internals

    def _next_seq(self) -> int:
        # 1..65535: seq 0 never appears in a request, so it can never match a stale reply
        self._seq = self._seq % 0xFFFF + 1
        return self._seq

    def _pop_event(self, op_id: int) -> P.Message | None:
        for ev in self._events:
            if ev.fields.get("op_id") == op_id:
                # drop this and any duplicate (a late event after a status recovery)
                keep = [e for e in self._events if e.fields.get("op_id") != op_id]
                self._events.clear()
                self._events.extend(keep)
                return ev
        return None

    def _status_event(self, ack: P.Message) -> P.Message | None:
        st = self.request("status")
        if st["op_id"] != ack["op_id"]:
            raise LinkError(f"{ack.name} (op {ack['op_id']}) vanished on {self.url}: the "
                            f"device reports op {st['op_id']} (was it reset?)")
        if st["op_state"] == P.OpState.RUNNING:
            return None
        self.stats["events_recovered"] += 1
        log.warning("%s: op_done for op %d not received; recovered from status", self.url,
                    ack["op_id"])
        return P.Message(P.Kind.EVENT, P.COMMANDS["op_done"], ack.seq, P.as_status(st["op_status"]),
                         st.clock_ns, {"op_id": st["op_id"], "op_cmd": st["op_cmd"],
                                       "records": st["op_records"],
                                       "t_start_ns": st["op_t_start_ns"]})

    def _ping(self) -> None:
        """Send a ``status`` request whose reply nobody waits for (keep-alive)."""
        seq = self._next_seq()
        payload = C.encode_request("status", seq)
        self._wire_line("TX", payload, f"request status seq={seq} (keep-alive)")
        self._write(encode_frame(payload))
        self.stats["tx_frames"] += 1
        self.stats["pings"] += 1

    def _wait_readable(self, wait: float) -> None:
        """Wait up to ``wait`` s for bytes, without the lock (another thread may read them)."""
        if self._fd is not None:
            try:
                select.select([self._fd], [], [], wait)
            except (OSError, ValueError):
                pass         # closed under us: the next read reports it
        else:
            time.sleep(min(wait, 0.005))     # loop:// has no descriptor

    def _write(self, data: bytes) -> None:
        self._last_tx = time.monotonic()
        try:
            self.port.write(data)
        except self._serial.SerialTimeoutException:
            raise _Failed(f"write timed out on {self.url}") from None
        except (self._serial.SerialException, OSError) as exc:
            raise LinkError(f"link to {self.url} lost while writing: {exc}") from None

    def _read(self, wait: float) -> bytes:
        """Bytes available within ``wait`` seconds (b"" if none)."""
        port = self.port
        try:
            if self._fd is not None:
                ready, _, _ = select.select([self._fd], [], [], max(wait, 0.0))
                if not ready:
                    return b""
                if self._raw_fd is None:
                    return port.read(1 << 16)
                try:
                    data = os.read(self._raw_fd, 1 << 16)
                except BlockingIOError:
                    return b""
                if not data:
                    # readable but nothing: the other end is gone (pyserial's words)
                    raise self._serial.SerialException(
                        "device reports readiness to read but returned no data "
                        "(device disconnected or multiple access on port?)")
                return data
            # loop:// has no descriptor: block in pyserial for the first byte
            port.timeout = max(wait, 0.0)
            first = port.read(1)
            port.timeout = 0
            return first + port.read(port.in_waiting) if first else b""
        except (self._serial.SerialException, OSError) as exc:
            raise LinkError(f"link to {self.url} lost: {exc}",
                            hint="the device or emulator closed the connection") from None

    def _feed(self, data: bytes) -> list[bytes]:
        bad = self._decoder.bad_frames
        payloads = self._decoder.feed(data)
        n_bad = self._decoder.bad_frames - bad
        if n_bad:
            self.stats["bad_frames"] += n_bad
            log.warning("%s: %d corrupt frame(s) dropped: %s", self.url, n_bad,
                        self._decoder.last_error)
            self._wire_line("RX!", b"", f"bad frame: {self._decoder.last_error}")
        return payloads

    def _decode(self, payload: bytes) -> P.Message | None:
        """Decode one received payload; queue events; None for anything unusable."""
        self.stats["rx_frames"] += 1
        try:
            msg = C.decode_reply(payload)
        except P.ProtocolError as exc:
            self.stats["bad_messages"] += 1
            log.warning("%s: malformed message dropped: %s", self.url, exc)
            self._wire_line("RX!", payload, f"malformed: {exc}")
            return None
        self._wire_line("RX", payload, P.describe(msg))
        if msg.kind == P.Kind.EVENT:
            log.debug("%s: %s", self.url, P.describe(msg))
            self._events.append(msg)
            return None
        return msg

    def _pump(self, wait: float) -> bool:
        """Read for up to ``wait`` s, queueing events; stale replies dropped. True if any."""
        data = self._read(wait)
        if not data:
            return False
        for payload in self._feed(data):
            msg = self._decode(payload)
            if msg is not None:
                self.stats["stale_replies"] += 1
                log.debug("%s: stale reply dropped: %s", self.url, P.describe(msg))
        return True

    def _exchange(self, c: P.Command, payload: bytes, seq: int, timeout: float | None,
                  fail_fast: bool, summary: str = "") -> P.Message:
        """Send one request and wait for the reply with its seq; _Failed if none."""
        silence = self.timeout if timeout is None else float(timeout)
        frame = encode_frame(payload)
        if self._dirty:
            # terminate whatever partial frame the device's receiver may hold
            frame = b"\x00" + frame
            self._dirty = False
        t_send = time.monotonic()
        self._wire_line("TX", payload, f"request {c.name} seq={seq} {summary}".rstrip())
        self._write(frame)
        self.stats["tx_frames"] += 1
        t_cap = t_send + MAX_EXCHANGE_S
        deadline = t_send + silence
        next_ping = t_send + self.keepalive_s
        seen_corrupt = False
        while True:
            now = time.monotonic()
            if now >= next_ping:
                if c.name != "status" and not self._decoder.pending:
                    # a late reply (or a lost request) must not starve the device's
                    # watchdog: a status frame restarts it; its reply is dropped as stale
                    self._ping()
                next_ping = now + self.keepalive_s
            if now >= deadline:
                raise _Failed(f"no reply to {c.name} within {silence:g} s"
                              + (" (a corrupt frame came)" if seen_corrupt else ""),
                              noisy=seen_corrupt)
            data = self._read(min(deadline, next_ping) - now)
            if not data:
                continue
            bad = self._decoder.bad_frames
            payloads = self._feed(data)
            corrupt = self._decoder.bad_frames > bad
            seen_corrupt = seen_corrupt or corrupt
            if self._decoder.pending:
                # a long frame is still arriving: the timeout counts silence, not size
                deadline = min(max(deadline, time.monotonic() + silence), t_cap)
            found: P.Message | None = None
            wrong: str | None = None
            # decode the whole chunk: events after the reply must be queued, not lost
            for rx in payloads:
                msg = self._decode(rx)
                if msg is None:
                    continue
                if msg.seq != seq or found is not None or wrong is not None:
                    self.stats["stale_replies"] += 1
                    log.debug("%s: stale reply dropped (want seq %d): %s", self.url, seq,
                              P.describe(msg))
                elif msg.command.id != c.id:
                    wrong = f"reply seq {seq} is for {msg.name}, not {c.name}"
                else:
                    found = msg
            if wrong is not None:
                raise _Failed(wrong, noisy=True)
            if found is not None:
                dt = (time.monotonic() - t_send) * 1e3
                log.debug("%s: %s seq=%d %s-> %s in %.1f ms", self.url, c.name, seq,
                          summary + " " if summary else "", P.describe(found), dt)
                return found
            if corrupt and fail_fast:
                # our reply may have been the corrupt frame: resend now, not at the timeout
                raise _Failed(f"corrupt frame while waiting for {c.name}: "
                              f"{self._decoder.last_error}", noisy=True)

    def _wire_line(self, direction: str, payload: bytes, text: str) -> None:
        if self._wire is None:
            return
        t = time.monotonic() - self._t0
        self._wire.write(f"{t:12.6f} {direction:3s} {len(payload):6d} {payload.hex(' ')} | "
                         f"{text}\n")
        self._wire.flush()
