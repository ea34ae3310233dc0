"""Room for the next write: a run file is never written where the write could fail.

HDF5 does not survive a failed write. Measured with h5py 3.16 / HDF5 2.0 under a file-size
limit (``ulimit -f``): the flush that hits the limit leaves a file whose superblock names an
end beyond its last byte (``h5py.File(path, "r")`` refuses it: every point lost), and closing
the file afterwards crashes the process (segmentation fault or bus error). So the writer asks
*before* each write whether the bytes it may add fit, keeping a reserve for closing the run
with its status, and refuses the write with :class:`~labctl.core.errors.StorageError`
(exit 3) when they do not: the file then still holds every point flushed so far.

Should a write fail anyway (another process filled the disk between the check and the
write), :func:`abandon` points HDF5's descriptor at ``/dev/null`` so the library can finish
closing without writing into the file again, and without crashing.

Standard library only.
"""

from __future__ import annotations

import contextlib
import math
import os
from pathlib import Path
from typing import Any

from labctl.core.errors import STORAGE_ERRNOS, StorageError

#: Metadata one write may add besides what its caller counts (object headers, heap and
#: aggregator blocks of 2 KiB), bytes: generous, since being wrong here costs the file
#: (the largest excess measured over the callers' counts was 13 KB).
SLACK = 32 * 1024
#: Kept free after every write for closing the run (status, message, end time and duration
#: take about 4 KB), bytes.
CLOSE_RESERVE = 32 * 1024

_KIB = 1024


def _limit_bytes() -> float:
    """The soft RLIMIT_FSIZE of this process, bytes (inf when unlimited or unknown)."""
    try:
        import resource
    except ImportError:  # pragma: no cover - not on POSIX
        return math.inf
    soft, _hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    return math.inf if soft == resource.RLIM_INFINITY else float(soft)


def room(path: str | os.PathLike[str], size: int) -> tuple[float, str]:
    """Bytes that may still be added to a file of ``size`` bytes at ``path``, and the limit.

    Parameters
    ----------
    path
        The file (or, for a file not yet made, its directory): its file system is asked.
    size
        The file's current size, bytes.

    Returns
    -------
    (float, str)
        The smaller of what the file-size limit and the file system's free space (for an
        unprivileged user) leave, bytes; and which of the two it is, in words.
    """
    limit = _limit_bytes()
    by_limit = limit - size
    existing = Path(path)
    while not existing.exists() and existing.parent != existing:  # a directory to be made
        existing = existing.parent
    try:
        st = os.statvfs(existing)
        by_disk = float(st.f_bavail * st.f_frsize)
    except OSError:
        by_disk = math.inf
    if by_limit <= by_disk:
        return by_limit, f"the file-size limit (ulimit -f) of {limit / _KIB:.0f} KiB"
    return by_disk, "the free space on its file system"


def check_room(path: Path, size: int, nbytes: int, what: str, *, reserve: int = CLOSE_RESERVE,
               slack: int = SLACK, label: str = "run file") -> None:
    """Refuse a write of up to ``nbytes`` (plus :data:`SLACK`) that may not fit.

    Parameters
    ----------
    path
        The run file.
    size
        Its current size, bytes.
    nbytes
        Data bytes the write adds at most.
    what
        The write, in words ("point 12 of stream 'points'").
    reserve
        Bytes that must stay free after it (the close of the run), bytes.
    slack
        Metadata bytes the write may add besides ``nbytes``.
    label
        What ``path`` is, for the message (``--out`` for a run file yet to be made).

    Raises
    ------
    StorageError
        If the write plus its slack and ``reserve`` do not fit.
    """
    need = int(nbytes) + slack + reserve
    left, limit = room(path, size)
    if need > left:
        kept = "; it keeps everything written before" if label == "run file" else ""
        raise StorageError(
            f"{label} {path}: no room for {what} ({need / _KIB:.0f} KiB needed, "
            f"{max(left, 0) / _KIB:.0f} KiB left under {limit}){kept}",
            hint="free disk space (or raise the limit) and run again")


def is_storage_failure(exc: BaseException) -> bool:
    """Whether ``exc``, raised by h5py during a write, is the storage refusing it."""
    if isinstance(exc, OSError) and exc.errno in STORAGE_ERRNOS:
        return True
    text = str(exc)
    return isinstance(exc, (OSError, RuntimeError)) and (
        "write failed" in text or "extend file" in text
        or any(os.strerror(e) in text for e in STORAGE_ERRNOS))


def abandon(h5file: Any) -> None:
    """Close an HDF5 file whose last write failed, without writing into it again.

    HDF5 retries its dirty metadata on close and crashes when that fails again; with its
    descriptor pointed at ``/dev/null`` the retries succeed harmlessly and the file on disk
    keeps what it had.
    """
    with contextlib.suppress(Exception):
        fd = h5file.id.get_vfd_handle()
        null = os.open(os.devnull, os.O_RDWR)
        try:
            os.dup2(null, int(fd))
        finally:
            os.close(null)
    with contextlib.suppress(Exception):
        h5file.close()


def file_size(h5file: Any, path: Path) -> int:
    """The larger of the file's size on disk and HDF5's end of allocated space, bytes."""
    size = 0
    with contextlib.suppress(OSError):
        size = os.stat(path).st_size
    with contextlib.suppress(Exception):
        size = max(size, int(h5file.id.get_filesize()))
    return size
