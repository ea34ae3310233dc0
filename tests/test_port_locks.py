"""Port locks (issue 14): private lock directory, no symlink followed, one identity per port."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest

from drivers.transport import PortBusyError, Transport, lock_path
from labctl.core.errors import HardwareError


@pytest.fixture
def listener():
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(4)
    yield srv.getsockname()[1]
    srv.close()


def test_localhost_and_127_0_0_1_exclude_each_other(tmp_path: Path, listener: int) -> None:
    assert lock_path(f"socket://localhost:{listener}", tmp_path) == \
        lock_path(f"socket://127.0.0.1:{listener}", tmp_path)
    with Transport(f"socket://127.0.0.1:{listener}", timeout=0.2, lock_dir=tmp_path):
        with pytest.raises(PortBusyError, match="in use by another labctl process"):
            Transport(f"socket://localhost:{listener}", timeout=0.2, lock_dir=tmp_path)
    assert lock_path(f"socket://localhost:{listener}", tmp_path) != \
        lock_path(f"socket://localhost:{listener + 1}", tmp_path)


def test_planted_symlink_is_not_followed(tmp_path: Path, listener: int) -> None:
    url = f"socket://127.0.0.1:{listener}"
    lock = lock_path(url, tmp_path)
    assert lock is not None
    lock.parent.mkdir(mode=0o700)
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    lock.symlink_to(victim)
    with pytest.raises(HardwareError, match="symbolic link"):
        Transport(url, timeout=0.2, lock_dir=tmp_path)
    assert victim.read_text() == "precious\n"         # not truncated


def test_lock_directory_is_private(tmp_path: Path, listener: int) -> None:
    url = f"socket://127.0.0.1:{listener}"
    with Transport(url, timeout=0.2, lock_dir=tmp_path) as t:
        lock = t._port_lock.path
        assert (lock.parent.stat().st_mode & 0o777) == 0o700
        assert (lock.stat().st_mode & 0o777) == 0o600
    os.chmod(lock.parent, 0o777)                       # a shared, writable directory: refused
    with pytest.raises(HardwareError, match="not a private directory"):
        Transport(url, timeout=0.2, lock_dir=tmp_path)
