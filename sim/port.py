"""The emulator's end of the serial link: a pseudo-terminal or a TCP server on 127.0.0.1.

* ``pty``: the URL is the slave's path (``/dev/pts/N``). The emulator keeps the slave open
  too, so a client may close and reopen it; the master is the one link.
* ``tcp``: ``socket://127.0.0.1:PORT`` bound to 127.0.0.1 only (port 0 picks a free one);
  each accepted connection is a link, one client at a time.
"""

from __future__ import annotations

import os
import pty
import select
import socket
import tty

from labctl.core.errors import InputError

#: the port kinds :class:`Port` opens
KINDS = ("pty", "tcp")


class Link:
    """A connected byte stream: a TCP connection or the pty master (non-blocking)."""

    def __init__(self, fd: int, sock: socket.socket | None = None) -> None:
        self.fd = fd
        self.sock = sock

    @property
    def is_tcp(self) -> bool:
        """A TCP connection: its hang-up ends only this client (the next one may connect)."""
        return self.sock is not None

    def readable(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for bytes (or a hang-up) to read."""
        ready, _, _ = select.select([self.fd], [], [], timeout)
        return bool(ready)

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
        """Write all of ``data``; False if the link broke."""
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
        """Close a TCP connection (the pty master belongs to the :class:`Port`)."""
        if self.sock is not None:
            try:
                self.sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            self.sock.close()


class Port:
    """An opened emulator port.

    Parameters
    ----------
    kind : {"pty", "tcp"}
        A pseudo-terminal or a TCP server on 127.0.0.1.
    tcp_port : int
        TCP port (0: any free one); ignored for a pty.

    Attributes
    ----------
    kind : str
    url : str
        ``/dev/pts/N`` or ``socket://127.0.0.1:PORT``.
    """

    def __init__(self, kind: str = "pty", tcp_port: int = 0) -> None:
        if kind not in KINDS:
            raise InputError(f"emulator port {kind!r}: expected 'pty' or 'tcp'")
        self.kind = kind
        self._server: socket.socket | None = None
        self._fds: tuple[int, int] | None = None
        if kind == "tcp":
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

    @property
    def is_open(self) -> bool:
        return self._server is not None or self._fds is not None

    def pty_link(self) -> Link | None:
        """The pty master as a link (None for TCP or once closed)."""
        return Link(self._fds[0]) if self._fds is not None else None

    def wait_client(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for a TCP client; whether one is waiting to be accepted."""
        if self._server is None:
            return False
        ready, _, _ = select.select([self._server], [], [], timeout)
        return bool(ready)

    def accept(self) -> Link | None:
        """Accept the waiting TCP client (None if it went away)."""
        if self._server is None:
            return None
        try:
            conn, _ = self._server.accept()
        except OSError:
            return None
        conn.setblocking(False)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return Link(conn.fileno(), conn)

    def close(self) -> None:
        """Close the server or both pty ends (idempotent)."""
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
