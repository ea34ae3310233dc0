"""``labctl runs repair``: make a run file that a failed write left truncated readable again.

When a write fails mid-flush (a full disk that :mod:`labctl.core.store.space` could not
foresee, e.g. another process filling it), HDF5 has already raised the file's end of
allocation in its superblock, but the bytes past the failure were never written: HDF5 then
refuses the whole file as "truncated" although every object flushed before still sits where
the superblock's tree says. Extending the file with zeros to the end the superblock names
makes those objects reachable again (measured: every such file of a fuzzed size-limit
campaign opened with all points of its last good flush). If the extended file still does not
open, it is cut back to its original size: the repair never makes a file worse.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from labctl.core.errors import STORAGE_ERRNOS, InputError, StorageError
from labctl.core.store.hdf5 import h5py_module
from labctl.core.store.reader import RunRecord, open_run

_TRUNCATED = re.compile(r"truncated file: eof = (\d+).*?stored_eof = (\d+)")


@dataclass(frozen=True)
class Repair:
    """What :func:`repair_run` did: ``record`` of the readable file, sizes in bytes."""

    record: RunRecord
    size_before: int
    size_after: int
    cut: dict[str, int] = field(default_factory=dict)  # stream -> points kept, if cut

    @property
    def repaired(self) -> bool:
        return self.size_after != self.size_before


def _open_error(path: Path) -> str | None:
    """HDF5's refusal of the file as text, or None if it opens."""
    try:
        h5py_module().File(path, "r", locking=False).close()
    except Exception as exc:  # h5py raises OSError for most damage, others for odd files
        return str(exc)
    return None


def repair_run(path: str | os.PathLike[str]) -> Repair:
    """Extend a truncated run file to the end its superblock names; return its record.

    Parameters
    ----------
    path
        The run file. A file that already opens is left untouched.

    Raises
    ------
    InputError
        The file is missing, not HDF5, still being written, or damaged in another way.
    StorageError
        The disk has no room for the extension.
    """
    p = Path(path)
    try:
        return Repair(open_run(p), p.stat().st_size, p.stat().st_size, {})
    except InputError as exc:
        if "truncated file" not in exc.message:
            raise
    size = p.stat().st_size
    error = _open_error(p) or ""
    m = _TRUNCATED.search(error)
    if not m or int(m.group(2)) <= size:
        raise InputError(f"run file {p}: cannot repair it: HDF5 says {error.splitlines()[0]}",
                         hint="only a file cut short by a failed write can be repaired")
    try:
        os.truncate(p, int(m.group(2)))
    except OSError as exc:
        if exc.errno in STORAGE_ERRNOS:
            raise StorageError(f"run file {p}: no room to extend it to {m.group(2)} bytes "
                               f"({exc.strerror})", hint="free disk space and repair again"
                               ) from None
        raise InputError(f"run file {p}: cannot extend it ({exc.strerror})") from None
    try:
        open_run(p)
        cut = _cut_unwritten_points(p, size)
        record = open_run(p)
    except (InputError, OSError) as exc:
        os.truncate(p, size)  # as it was: the repair never makes a file worse
        raise InputError(f"run file {p}: still unreadable after the repair, left as it was "
                         f"({getattr(exc, 'message', exc)})") from None
    return Repair(record, size, int(m.group(2)), cut)


def _cut_unwritten_points(path: Path, written: int) -> dict[str, int]:
    """Count only the stream rows whose every chunk lies in the bytes actually written.

    The failed flush may have written a stream's point counter but not every chunk the new
    point went into (its bytes would lie beyond ``written``, in the zeros the repair added):
    such a point was never completed, so the counter is cut back to before it.

    Returns
    -------
    dict
        Stream name -> points kept, for the streams whose counter was cut.
    """
    import numpy as np

    cut: dict[str, int] = {}
    with h5py_module().File(path, "r+", locking=False) as f:
        entry = f["entry"]
        for name, group in entry.items():
            if not hasattr(group, "attrs") or "labctl_stream" not in group.attrs:
                continue
            points = int(group.attrs.get("points", 0))
            good = points
            for ds in group.values():
                good = min(good, _rows_written(ds, written))
            if good < points:
                group.attrs.modify("points", np.int64(good))
                cut[name] = good
    return cut


def _rows_written(ds: object, written: int) -> int:
    """Leading rows of a chunked dataset whose chunks all lie below byte ``written``."""
    dsid = getattr(ds, "id", None)
    shape = getattr(ds, "shape", ())
    chunks = getattr(ds, "chunks", None)
    if dsid is None or not shape or chunks is None:
        return 1 << 62
    rows = int(shape[0])
    stored = {}
    for i in range(dsid.get_num_chunks()):
        info = dsid.get_chunk_info(i)
        stored[info.chunk_offset[0]] = info.byte_offset + info.size <= written
    step = int(chunks[0])
    for start in range(0, rows, step):
        if not stored.get(start, False):  # missing or beyond the written bytes
            return start
    return rows
