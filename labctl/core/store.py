"""The run store: one NeXus-style HDF5 file per run, appended and flushed point by point.

A run file holds everything about one run: the procedure, its parameters, the bench
description, the labctl / h5py / HDF5 versions, the command line, UTC start and end times, the
exit status (``success`` / ``aborted`` / ``failed`` with the error message), the random seed,
links to the runs it used, and the data as NXdata groups (``signal`` / ``axes`` attributes, SI
``units`` on every numeric dataset) so h5web and silx show a default plot. The layout and its
schema version are documented in ``docs/runfile.md``.

Write mode (chosen knowingly, proved by ``tests/test_store.py::test_kill_9_*``): *plain* HDF5
(not SWMR), default (earliest) file format, and ``H5Fflush`` after every appended point. A run
killed at any moment, even by ``kill -9``, leaves a file that plain ``h5py.File(path, "r")``
opens, with every point flushed before the kill; its status attribute still says
``running``, which readers report as ``incomplete``. SWMR was rejected: it forbids creating
groups, datasets and attributes once streaming starts (results, links and figures are added
during and after a run), and a killed SWMR file opens only with ``swmr=True`` (its superblock
stays marked "open for writing").

A writer holds HDF5's exclusive file lock (``flock``) while the file is open; the kernel
releases it when the process dies. Readers use it to tell a live run (``running``) from a
dead one (``incomplete``), and open a live file with ``locking=False``.

This module imports only the standard library at top level (numpy and h5py are imported when
a file is written or read), so ``from labctl.core.store import RunStore`` is cheap anywhere.

Typical use::

    store = RunStore(out_dir)
    run = store.create("map", params={...}, bench={...}, command_line=sys.argv, seed=None)
    with run:
        s = run.stream("captures", {"u": "1", "twr": "1", "A_f": "m"}, signal="twr", axes=["u"])
        s.append(u=0.1, twr=0.02, A_f=1e-6)      # written and flushed at once
        run.write_nxdata("twr_map", signal=("twr", twr, "1"),
                         axes=[("phi2", p2, "rad"), ("phi3", p3, "rad")], default=True)
        run.set_results({"twr_min": 0.0})
    rec = open_run(run.path)
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import math
import os
import re
import secrets
import shlex
import signal
import sys
import threading
import weakref
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from labctl import __version__
from labctl.core.benchstate import BenchState, check_role
from labctl.core.errors import InputError, LabctlError
from labctl.core.jsonable import to_jsonable

if TYPE_CHECKING:  # pragma: no cover
    import h5py
    import numpy as np

__all__ = [
    "SCHEMA_VERSION",
    "AttachedFile",
    "DatasetInfo",
    "GroupInfo",
    "Run",
    "RunAborted",
    "RunRecord",
    "RunStore",
    "Stream",
    "entry_from_run",
    "list_runs",
    "open_run",
]

#: Version of the file layout described in docs/runfile.md. Bump it (and document the change)
#: whenever a reader of the old layout would misread a new file.
SCHEMA_VERSION = 1

#: Statuses a reader reports. ``running``: a live process is still writing the file;
#: ``incomplete``: the writer died (killed, crashed, power cut) before closing the run.
STATUSES = ("success", "aborted", "failed", "incomplete", "running", "unreadable")

HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"

# Names the store itself uses inside /entry; NXdata groups must not take them.
_RESERVED = frozenset({
    "title", "entry_identifier", "start_time", "end_time", "duration", "program_name",
    "parameters", "instrument", "results", "links", "files", "provides",
})
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]{0,63}$")
_PROCEDURE_RE = re.compile(r"^[a-z][a-z0-9_-]{0,39}$")
_STAMP_RE = re.compile(r"^(\d{8}T\d{6})\.(\d{3})Z-")

# Spellings that are not the SI unit the project stores; the value says what to use.
_NON_SI = {
    "deg": "rad", "degree": "rad", "degrees": "rad", "°": "rad", "rpm": "rad/s",
    "um": "m", "µm": "m", "μm": "m", "mm": "m", "cm": "m", "nm": "m",
    "kHz": "Hz", "MHz": "Hz", "ms": "s", "us": "s", "µs": "s", "μs": "s", "ns": "s",
    "mV": "V", "kV": "V", "mA": "A", "uA": "A", "%": "1", "percent": "1",
    "dimensionless": "1", "none": "1", "None": "1", "-": "1", "bar": "Pa", "mbar": "Pa",
    "kPa": "Pa", "g": "kg", "mN": "N", "mN m": "N m", "mNm": "N m",
}

# Paths open for writing in this process (the file lock cannot tell a process about itself).
_LIVE: set[str] = set()


class RunAborted(KeyboardInterrupt):
    """Raised in the main thread when SIGTERM arrives during ``with run:``.

    A KeyboardInterrupt subclass, so everything that cleans up after Ctrl-C (the bench's
    safe shutdown, the CLI's exit code 130) treats SIGTERM the same way.
    """


# ---------------------------------------------------------------------------------------------
# small helpers
# ---------------------------------------------------------------------------------------------
def _h5py() -> Any:
    import h5py

    return h5py


def _utc_now() -> _dt.datetime:
    return _dt.datetime.now(_dt.timezone.utc)


def _iso(t: _dt.datetime) -> str:
    return t.isoformat(timespec="microseconds")


def _parse_iso(text: str | None) -> _dt.datetime | None:
    if not text:
        return None
    try:
        return _dt.datetime.fromisoformat(str(text).replace("Z", "+00:00"))
    except ValueError:
        return None


def _file_stamp(t: _dt.datetime) -> str:
    return t.strftime("%Y%m%dT%H%M%S") + f".{t.microsecond // 1000:03d}Z"


def _stamp_time(name: str) -> _dt.datetime | None:
    """UTC time encoded at the start of a run file name, or None."""
    m = _STAMP_RE.match(name)
    if not m:
        return None
    try:
        t = _dt.datetime.strptime(m.group(1), "%Y%m%dT%H%M%S")
    except ValueError:
        return None
    return t.replace(microsecond=int(m.group(2)) * 1000, tzinfo=_dt.timezone.utc)


def check_units(units: Any, where: str) -> str:
    """Return ``units`` if it is an acceptable SI unit string, else raise ValueError.

    Dimensionless quantities use ``"1"``. Common non-SI spellings (deg, um, kHz, %, ...) are
    refused with the SI unit to use instead: the store keeps SI units only.
    """
    if not isinstance(units, str) or not units.strip():
        raise ValueError(f"{where}: units must be a non-empty SI unit string (\"1\" if "
                         f"dimensionless), got {units!r}")
    if units in _NON_SI:
        raise ValueError(f"{where}: units {units!r} are not SI; convert the data and use "
                         f"{_NON_SI[units]!r}")
    return units


def _check_name(name: str, what: str) -> str:
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ValueError(f"{what} {name!r} must match [A-Za-z_][A-Za-z0-9_]* (max 64 chars)")
    return name


# Text is stored as *fixed-length* UTF-8 strings, never variable-length ones: variable-length
# strings live in a shared "global heap" block that every flush rewrites, and the kill tests
# showed a kill during that rewrite leaves the newest strings dangling (~5% of kills while
# results were being rewritten). Fixed-length text sits inside its own object. h5py returns
# it as bytes: decode with .decode() / Dataset.asstr() (docs/runfile.md).
def _fixed_text(items: str | Sequence[str]) -> Any:
    import numpy as np

    encoded = ([s.encode("utf-8") for s in items] if not isinstance(items, str)
               else items.encode("utf-8"))
    longest = max([len(b) for b in encoded] or [1]) if not isinstance(items, str) else len(encoded)
    return np.array(encoded, dtype=_h5py().string_dtype("utf-8", max(longest, 1)))


def _str_array(items: Sequence[str]) -> Any:
    return _fixed_text(list(items))


def _seta(obj: Any, key: str, value: Any) -> None:
    """Set attribute ``key``; text (or a list of text) is stored as fixed-length UTF-8."""
    obj.attrs.create(key, _fixed_text(value) if isinstance(value, str) else value)


def _delete(group: Any, name: str) -> None:
    """Delete ``group[name]`` (if there) and flush at once.

    HDF5 reuses freed file space for the next raw data it writes, and raw data goes to disk
    immediately while metadata waits for the next flush: without this flush a kill right after
    re-creating an object leaves the on-disk (old) metadata pointing at overwritten bytes (the
    kill tests caught this as garbled results JSON in ~2% of kills).
    """
    if group.get(name, getlink=True) is not None:  # `in` would follow (broken) external links
        del group[name]
        group.file.flush()


def _text_dataset(group: Any, name: str, text: str) -> Any:
    _delete(group, name)
    return group.create_dataset(name, data=_fixed_text(text))


def _scalar_attr(value: Any) -> Any | None:
    """The HDF5 attribute form of a scalar value, or None if it is not a scalar."""
    import numpy as np

    if isinstance(value, (bool, np.bool_)):
        return np.bool_(value)
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        return np.int64(value) if -(2**63) <= int(value) < 2**63 else None
    if isinstance(value, (float, np.floating)):
        return np.float64(value)
    if isinstance(value, (complex, np.complexfloating)):
        return np.complex128(value)
    if isinstance(value, str):
        return value
    return None


def _flat_scalars(mapping: Mapping[str, Any], prefix: str = "", depth: int = 3
                  ) -> Iterator[tuple[str, Any]]:
    """(dotted key, attribute value) for the scalar leaves of nested mappings."""
    for key, value in mapping.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            if depth > 1:
                yield from _flat_scalars(value, name + ".", depth - 1)
            continue
        attr = _scalar_attr(value)
        # long text stays in the JSON only: attributes live in the object header (64 KiB)
        if attr is not None and "/" not in name and not (isinstance(attr, str)
                                                          and len(attr) > 1024):
            yield name, attr


def _json_group(parent: Any, name: str, nx_class: str, value: Mapping[str, Any],
                where: str) -> Any:
    """(Re)write group ``name``: a ``json`` text dataset plus scalar attributes."""
    data = to_jsonable(dict(value), where)
    _delete(parent, name)
    g = parent.create_group(name, track_order=True)
    _seta(g, "NX_class", nx_class)
    _text_dataset(g, "json", json.dumps(data, sort_keys=False, allow_nan=False))
    for key, attr in _flat_scalars(value):
        _seta(g, key, attr)
    return g


def _py(value: Any) -> Any:
    """HDF5 attribute value -> plain Python."""
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    if hasattr(value, "tolist"):
        value = value.tolist()
        if isinstance(value, list):
            return [_py(v) for v in value]
    return value


def _rel(target: Path, start: Path) -> str:
    try:
        return Path(os.path.relpath(target, start)).as_posix()
    except ValueError:  # pragma: no cover - different drives on Windows
        return target.as_posix()


# ---------------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------------
@dataclass
class _Column:
    name: str
    units: str
    dtype: Any = None  # numpy dtype, or None until the first value shows it
    shape: tuple[int, ...] | None = None  # per-point shape
    ds: Any = None


class Stream:
    """An appendable NXdata table: one row per measured point, flushed as it is written.

    Made by :meth:`Run.stream`. Each column is a dataset of shape ``(points, *point_shape)``;
    a column's dtype and per-point shape come from the spec or from its first value (real
    numbers are stored as float64, complex as complex128, booleans as bool). Unwritten rows
    read as NaN.
    """

    def __init__(self, run: Run, group: Any, columns: list[_Column], signal: str,
                 axes: list[str]) -> None:
        self._run = run
        self._group = group
        self._cols = {c.name: c for c in columns}
        self.name: str = group.name.rsplit("/", 1)[-1]
        self.signal = signal
        self.axes = axes
        self._n = 0

    @property
    def columns(self) -> dict[str, str]:
        """Column name -> SI units."""
        return {c.name: c.units for c in self._cols.values()}

    @property
    def points(self) -> int:
        """Rows written (and flushed) so far."""
        return self._n

    def __len__(self) -> int:
        return self._n

    def __repr__(self) -> str:
        return f"<Stream {self.name!r} {list(self._cols)} points={self._n}>"

    # -- helpers ------------------------------------------------------------------------------
    def _check_keys(self, keys: Iterable[str]) -> None:
        keys = set(keys)
        missing = [c for c in self._cols if c not in keys]
        extra = sorted(keys - set(self._cols))
        if missing or extra:
            raise ValueError(f"stream '{self.name}': "
                             + (f"missing columns {missing}" if missing else "")
                             + ("; " if missing and extra else "")
                             + (f"unknown columns {extra}" if extra else "")
                             + f" (columns: {list(self._cols)})")

    def _coerce(self, col: _Column, value: Any, batch: bool) -> Any:
        import numpy as np

        arr = np.asarray(value)
        where = f"stream '{self.name}' column '{col.name}'"
        if arr.dtype.kind not in "biufc":
            raise TypeError(f"{where}: values must be numbers or booleans, got dtype {arr.dtype}")
        if col.dtype is None:  # the first value fixes the column's type and shape
            kind = arr.dtype.kind
            col.dtype = np.dtype(bool if kind == "b" else complex if kind == "c" else float)
            col.shape = tuple(arr.shape[1:] if batch else arr.shape)
        if arr.dtype.kind == "c" and col.dtype.kind != "c":
            raise TypeError(f"{where}: complex value for a real column (declare it complex)")
        if col.dtype.kind in "iu" and arr.dtype.kind == "f" and not np.all(arr == np.round(arr)):
            raise TypeError(f"{where}: non-integer value for an integer column")
        got = arr.shape[1:] if batch else arr.shape
        if tuple(got) != col.shape:
            raise ValueError(f"{where}: per-point shape {tuple(got)} != {col.shape}")
        return arr.astype(col.dtype, copy=False)

    def _dataset(self, col: _Column) -> Any:
        import numpy as np

        if col.ds is None:
            shape = col.shape or ()
            row_bytes = max(1, col.dtype.itemsize * int(np.prod(shape, dtype=np.int64)))
            rows = int(max(1, min(1024, 65536 // row_bytes)))
            fill = {"f": np.nan, "c": complex(np.nan, np.nan)}.get(col.dtype.kind)
            col.ds = self._group.create_dataset(
                col.name, shape=(self._n, *shape), maxshape=(None, *shape), dtype=col.dtype,
                chunks=(rows, *shape), fillvalue=fill)
            _seta(col.ds, "units", col.units)
            self._run._stream_column_created(self, col)
        return col.ds

    # -- appending ----------------------------------------------------------------------------
    def append(self, **values: Any) -> int:
        """Append one point (every column, as keyword arguments); written and flushed at once.

        Returns
        -------
        int
            The number of points now in the stream.
        """
        self._run._check_open()
        self._check_keys(values)
        rows = {k: self._coerce(self._cols[k], v, batch=False) for k, v in values.items()}
        n = self._n
        for name, row in rows.items():
            ds = self._dataset(self._cols[name])
            ds.resize(n + 1, axis=0)
            ds[n] = row
        self._commit(n + 1)
        return self._n

    def append_many(self, values: Mapping[str, Any] | None = None, **kw: Any) -> int:
        """Append several points at once: column -> array whose first axis is the point index.

        Returns
        -------
        int
            The number of points now in the stream.
        """
        self._run._check_open()
        values = {**(values or {}), **kw}
        self._check_keys(values)
        import numpy as np

        arrays = {k: np.asarray(v) for k, v in values.items()}
        lengths = {k: (a.shape[0] if a.ndim else -1) for k, a in arrays.items()}
        if len(set(lengths.values())) != 1 or -1 in lengths.values():
            raise ValueError(f"stream '{self.name}': append_many needs arrays with one common "
                             f"first-axis length, got {lengths}")
        m = next(iter(lengths.values()))
        if m == 0:
            return self._n
        rows = {k: self._coerce(self._cols[k], a, batch=True) for k, a in arrays.items()}
        n = self._n
        for name, block in rows.items():
            ds = self._dataset(self._cols[name])
            ds.resize(n + m, axis=0)
            ds[n:n + m] = block
        self._commit(n + m)
        return self._n

    def _commit(self, n: int) -> None:
        # The point counter is written after the data, then everything is flushed: a reader
        # trusts min(counter, dataset lengths), so a point is only counted once it is whole.
        self._n = n
        self._group.attrs.modify("points", n)
        self._run.flush()


class Run:
    """One run file being written. Made by :meth:`RunStore.create`; use it as a context manager.

    ``with run:`` closes the run on exit with status ``success`` (no exception), ``aborted``
    (KeyboardInterrupt, or SIGTERM, which is turned into :class:`RunAborted` while inside the
    block) or ``failed`` (any other exception; its message is kept). The exception still
    propagates.
    """

    def __init__(self, path: Path, file: Any, procedure: str, start_utc: _dt.datetime) -> None:
        self.path = path
        self.procedure = procedure
        self.start_utc = start_utc
        self._file = file
        self._entry = file["entry"]
        self._status = "running"
        self._message = ""
        self._default: str | None = None
        self._results: dict[str, Any] = {}
        self._key_results: list[str] = []
        self._links: dict[str, dict[str, str]] = {}
        self._files: list[dict[str, str]] = []
        self._pending_state: list[tuple[BenchState, str, dict[str, Any]]] = []
        self._streams: dict[str, Stream] = {}
        self._old_sigterm: Any = None
        self._sigterm_installed = False

    def __repr__(self) -> str:
        return f"<Run {self.path.name} {self._status}>"

    # -- state --------------------------------------------------------------------------------
    @property
    def status(self) -> str:
        """``running`` until closed, then ``success`` / ``aborted`` / ``failed``."""
        return self._status

    @property
    def closed(self) -> bool:
        return self._status != "running"

    def _check_open(self) -> None:
        if self.closed:
            raise RuntimeError(f"run {self.path.name} is closed ({self._status})")

    def flush(self) -> None:
        """Write everything to the file now (done after every point and every group)."""
        self._file.flush()

    def _used_name(self, name: str, overwrite: bool) -> None:
        _check_name(name, "NXdata group name")
        if name in _RESERVED:
            raise ValueError(f"'{name}' is reserved in a run file; choose another group name")
        if name in self._entry:
            if not overwrite or name in self._streams:
                raise ValueError(f"run {self.path.name} already has a group '{name}'")
            _delete(self._entry, name)

    def _maybe_default(self, name: str, default: bool) -> None:
        if default or self._default is None:
            self._default = name
            _seta(self._entry, "default", name)

    # -- context manager ----------------------------------------------------------------------
    def __enter__(self) -> Run:
        self._check_open()
        if threading.current_thread() is threading.main_thread():
            with contextlib.suppress(ValueError, OSError):
                if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
                    self._old_sigterm = signal.signal(signal.SIGTERM, _raise_aborted)
                    self._sigterm_installed = True
        return self

    def __exit__(self, exc_type: Any, exc: BaseException | None, tb: Any) -> bool:
        status, message = _classify(exc)
        try:
            self.close(status, message)
        except Exception:
            if exc is None:
                raise
            # never let a close problem hide the exception that ended the run
        return False

    def _restore_sigterm(self) -> None:
        if self._sigterm_installed:
            self._sigterm_installed = False
            with contextlib.suppress(ValueError, OSError, TypeError):
                signal.signal(signal.SIGTERM, self._old_sigterm or signal.SIG_DFL)

    def close(self, status: str = "success", message: str | None = None) -> None:
        """End the run: record status, message, end time and duration; close the file.

        On ``success`` the bench-state entries given to :meth:`provide` are published first
        (if that fails the run is recorded as ``failed`` and the error is raised).
        Closing twice does nothing.
        """
        if self.closed:
            return
        if status not in ("success", "aborted", "failed"):
            raise ValueError(f"status must be success, aborted or failed, got {status!r}")
        self._restore_sigterm()
        error: BaseException | None = None
        if status == "success":
            try:
                for state, role, value in self._pending_state:
                    state.set(role, value, source=self.path)
            except Exception as exc:
                status, message, error = "failed", f"{type(exc).__name__}: {exc}", exc
        try:
            end = _utc_now()
            _seta(self._entry, "status", status)
            _seta(self._entry, "message", message or "")
            _text_dataset(self._entry, "end_time", _iso(end))
            ds = self._entry.create_dataset(
                "duration", data=(end - self.start_utc).total_seconds())
            _seta(ds, "units", "s")
            self._file.flush()
        finally:
            self._status = status
            self._message = message or ""
            self._file.close()
            _LIVE.discard(str(self.path.resolve()))
        if error is not None:
            raise error

    # -- data ---------------------------------------------------------------------------------
    def write_nxdata(
        self,
        name: str,
        signal: tuple[str, Any, str],
        axes: Sequence[tuple[str, Any, str] | None] = (),
        extra: Sequence[tuple[str, Any, str]] = (),
        *,
        default: bool = False,
        attrs: Mapping[str, Any] | None = None,
        overwrite: bool = False,
    ) -> str:
        """Write a complete NXdata group ``/entry/<name>`` (a map, a fit, a spectrum...).

        Parameters
        ----------
        name
            Group name, ``[A-Za-z_][A-Za-z0-9_]*``.
        signal
            ``(name, array, units)``: the plotted quantity, SI units (``"1"`` dimensionless).
        axes
            One ``(name, array, units)`` per leading dimension of the signal, in order (use
            None to leave a dimension without an axis). A 1-D axis must match that dimension's
            length; an axis with the signal's full shape is a multi-dimensional coordinate.
        extra
            More ``(name, array, units)`` datasets; those with the signal's shape are listed as
            ``auxiliary_signals`` (h5web overlays them), others are stored alongside.
        default
            Make this the entry's default plot (the first NXdata written is the default
            unless a later one says ``default=True``).
        attrs
            Extra scalar attributes for the group.
        overwrite
            Replace an existing group of that name.

        Returns
        -------
        str
            The HDF5 path of the group.
        """
        import numpy as np

        self._check_open()
        sig_name, sig, sig_units = signal
        sig = np.asarray(sig)
        entries: list[tuple[str, Any, str, str]] = [(sig_name, sig, sig_units, "signal")]
        if len(axes) > max(sig.ndim, 1):
            raise ValueError(f"NXdata '{name}': {len(axes)} axes for a {sig.ndim}-D signal")
        axes_attr = ["."] * sig.ndim
        indices: dict[str, Any] = {}
        for dim, ax in enumerate(axes):
            if ax is None:
                continue
            ax_name, ax_arr, ax_units = ax
            ax_arr = np.asarray(ax_arr)
            if ax_arr.shape == sig.shape and sig.ndim > 1:
                indices[ax_name] = list(range(sig.ndim))
            elif ax_arr.ndim == 1 and sig.ndim >= 1 and ax_arr.shape[0] == sig.shape[dim]:
                indices[ax_name] = dim
            else:
                raise ValueError(f"NXdata '{name}': axis '{ax_name}' shape {ax_arr.shape} does "
                                 f"not fit dimension {dim} of signal shape {sig.shape}")
            if sig.ndim:
                axes_attr[dim] = ax_name
            entries.append((ax_name, ax_arr, ax_units, "axis"))
        aux = []
        for ex_name, ex_arr, ex_units in extra:
            ex_arr = np.asarray(ex_arr)
            if ex_arr.shape == sig.shape:
                aux.append(ex_name)
            entries.append((ex_name, ex_arr, ex_units, "extra"))
        names = [e[0] for e in entries]
        if len(set(names)) != len(names):
            raise ValueError(f"NXdata '{name}': dataset names repeat: {names}")
        for ds_name, arr, units, _ in entries:
            _check_name(ds_name, f"NXdata '{name}' dataset")
            check_units(units, f"NXdata '{name}' dataset '{ds_name}'")
            if arr.dtype.kind not in "biufc":
                raise TypeError(f"NXdata '{name}' dataset '{ds_name}': numeric data only, got "
                                f"dtype {arr.dtype}")
        self._used_name(name, overwrite)
        g = self._entry.create_group(name, track_order=True)
        _seta(g, "NX_class", "NXdata")
        _seta(g, "signal", sig_name)
        _seta(g, "axes", _str_array(axes_attr))
        for ax_name, idx in indices.items():
            _seta(g, f"{ax_name}_indices", np.asarray(idx, dtype=np.int64))
        if aux:
            _seta(g, "auxiliary_signals", _str_array(aux))
        for key, value in (attrs or {}).items():
            attr = _scalar_attr(value)
            if attr is None:
                raise TypeError(f"NXdata '{name}': attribute {key!r} must be a scalar")
            _seta(g, key, attr)
        for ds_name, arr, units, _ in entries:
            big = arr.size >= 4096 and arr.ndim >= 1
            ds = g.create_dataset(ds_name, data=arr,
                                  **({"compression": "gzip", "compression_opts": 4,
                                      "shuffle": True} if big else {}))
            _seta(ds, "units", units)
        self._maybe_default(name, default)
        self.flush()
        return g.name

    def stream(
        self,
        name: str,
        columns: Mapping[str, str | tuple[Any, ...]],
        *,
        signal: str | None = None,
        axes: Sequence[str] = (),
        default: bool = False,
        attrs: Mapping[str, Any] | None = None,
    ) -> Stream:
        """Start an appendable NXdata table ``/entry/<name>``, one row per measured point.

        Parameters
        ----------
        name
            Group name.
        columns
            Column name -> SI units, or -> ``(units, dtype)`` / ``(units, dtype, point_shape)``
            to fix a column's type (e.g. ``("m", complex)``, ``("1", float, (3,))``). Without a
            dtype the first value decides (real -> float64, complex -> complex128).
        signal
            The column h5web plots (default: the first column).
        axes
            Column(s) to plot it against (default: the point index).
        default
            Make this the entry's default plot.
        attrs
            Extra scalar attributes for the group.
        """
        import numpy as np

        self._check_open()
        if not columns:
            raise ValueError(f"stream '{name}': give at least one column")
        cols = []
        for col_name, spec in columns.items():
            _check_name(col_name, f"stream '{name}' column")
            if isinstance(spec, str):
                units, dtype, shape = spec, None, None
            else:
                units, dtype, shape = (tuple(spec) + (None, None))[:3]
            check_units(units, f"stream '{name}' column '{col_name}'")
            cols.append(_Column(col_name, units,
                                None if dtype is None else np.dtype(dtype),
                                None if shape is None else tuple(shape)))
            if dtype is not None and shape is None:
                cols[-1].shape = ()
        signal = signal or cols[0].name
        names = [c.name for c in cols]
        for col in [signal, *axes]:
            if col not in names:
                raise ValueError(f"stream '{name}': '{col}' is not one of its columns {names}")
        self._used_name(name, overwrite=False)
        g = self._entry.create_group(name, track_order=True)
        _seta(g, "NX_class", "NXdata")
        _seta(g, "signal", signal)
        _seta(g, "axes", _str_array(list(axes) or ["."]))
        for ax in axes:
            _seta(g, f"{ax}_indices", np.int64(0))
        _seta(g, "labctl_stream", np.int64(1))
        _seta(g, "columns", _str_array(names))
        _seta(g, "column_units", json.dumps({c.name: c.units for c in cols}))
        _seta(g, "points", np.int64(0))
        for key, value in (attrs or {}).items():
            attr = _scalar_attr(value)
            if attr is None:
                raise TypeError(f"stream '{name}': attribute {key!r} must be a scalar")
            _seta(g, key, attr)
        s = Stream(self, g, cols, signal, list(axes))
        self._streams[name] = s
        for col in cols:  # a declared dtype lets the column exist before the first point
            if col.dtype is not None:
                s._dataset(col)
        self._maybe_default(name, default)
        self.flush()
        return s

    def _stream_column_created(self, s: Stream, col: _Column) -> None:
        # NeXus wants one axes entry per signal dimension, and auxiliary signals of the
        # signal's shape; both are known only once the columns' shapes are.
        g = s._group
        if col.name == s.signal and col.shape:
            _seta(g, "axes", _str_array((s.axes or ["."]) + ["."] * len(col.shape)))
        sig = s._cols[s.signal]
        aux = [c.name for c in s._cols.values()
               if c.name != s.signal and c.name not in s.axes and c.ds is not None
               and sig.shape is not None and c.shape == sig.shape]
        if aux:
            _seta(g, "auxiliary_signals", _str_array(aux))
        elif "auxiliary_signals" in g.attrs:
            del g.attrs["auxiliary_signals"]

    # -- results, links, files ----------------------------------------------------------------
    def set_results(self, results: Mapping[str, Any], *, key: Sequence[str] | None = None,
                    merge: bool = False) -> None:
        """Store the run's results: a JSON string dataset plus scalar attributes.

        Parameters
        ----------
        results
            JSON-able mapping (numpy allowed; see :func:`to_jsonable` for NaN and complex).
            Scalar leaves (up to 3 levels, dotted names) also become attributes of
            ``/entry/results`` for a quick look in any HDF5 viewer.
        key
            Names of the results ``labctl runs list`` shows (default: the first few scalars).
        merge
            Update the stored results instead of replacing them.
        """
        self._check_open()
        new = dict(results)
        if merge:
            new = {**self._results, **new}
        g = _json_group(self._entry, "results", "NXcollection", new, "results")
        if key is not None:
            self._key_results = [str(k) for k in key]
        if self._key_results:
            _seta(g, "key_results", json.dumps(self._key_results))
        self._results = new
        self.flush()

    def link(self, role: str, path: str | os.PathLike[str]) -> None:
        """Record that this run used run file ``path`` in ``role`` (e.g. ``"calibration"``).

        Stored as the path relative to this run's directory and the absolute path, plus an
        HDF5 external link ``/entry/links/<role>`` -> ``<file>:/entry`` that viewers can follow.
        """
        self._check_open()
        check_role(role)
        target = Path(path).resolve()
        rel = _rel(target, self.path.parent.resolve())
        self._links[role] = {"path": rel, "absolute": str(target)}
        g = self._entry.require_group("links")
        _seta(g, "NX_class", "NXcollection")
        _seta(g, "json", json.dumps(self._links))
        _seta(g, role, rel)
        _delete(g, role)
        if target.suffix in (".h5", ".hdf5", ".nxs"):
            g[role] = _h5py().ExternalLink(rel, "/entry")
        self.flush()

    def add_file(self, path: str | os.PathLike[str], role: str = "figure") -> None:
        """Record a file written next to the run file (a figure, a CSV table...)."""
        self._check_open()
        target = Path(path).resolve()
        # one record per file: adding it again updates its role
        self._files = [f for f in self._files if f["absolute"] != str(target)]
        self._files.append({"role": str(role), "path": _rel(target, self.path.parent.resolve()),
                            "absolute": str(target)})
        g = self._entry.require_group("files")
        _seta(g, "NX_class", "NXcollection")
        _seta(g, "json", json.dumps(self._files))
        self.flush()

    def provide(self, role: str, value: Mapping[str, Any],
                state: BenchState | None = None) -> None:
        """Record a value this run produces for the bench (resonance, calibration, ...).

        The value is stored in ``/entry/provides/<role>`` (so ``--<role> RUN`` can use it
        later); with ``state`` it also becomes the bench's current ``role`` when the run closes
        with status ``success`` (a failed or aborted run never changes the bench state).
        """
        self._check_open()
        check_role(role)
        data = to_jsonable(dict(value), f"provides['{role}']")
        g = self._entry.require_group("provides")
        _seta(g, "NX_class", "NXcollection")
        _text_dataset(g, role, json.dumps(data, allow_nan=False))
        if state is not None:
            self._pending_state = [p for p in self._pending_state if p[1] != role]
            self._pending_state.append((state, role, dict(value)))
        self.flush()

    def use(self, role: str, state: BenchState | None, override: str | os.PathLike[str] | None
            = None, *, required: bool = False) -> dict[str, Any] | None:
        """Get the value for ``role`` (``override`` run file, else the bench state) and link it.

        Returns
        -------
        dict or None
            The entry (value keys plus ``source`` and ``time``), None if there is none and
            ``required`` is false.

        Raises
        ------
        InputError
            If ``required`` and there is none, or ``override`` is not a usable run file.
        """
        self._check_open()
        if override is not None:
            entry = entry_from_run(override, role)
        else:
            entry = state.get(role) if state is not None else None
        if entry is None:
            if required:
                option = "--" + role.replace("_", "-")
                bench = f" for bench {state.bench_id}" if state is not None else ""
                raise InputError(f"no current {role}{bench}",
                                 hint=f"run the procedure that measures it first, or pass "
                                 f"{option} RUN")
            return None
        self.link(role, entry["source"])
        return entry


def _raise_aborted(signum: int, frame: Any) -> None:
    raise RunAborted(f"terminated by signal {signal.Signals(signum).name}")


def _classify(exc: BaseException | None) -> tuple[str, str]:
    """Run status and message for the exception (or None) that ended a ``with run:`` block."""
    if exc is None:
        return "success", ""
    if isinstance(exc, RunAborted):
        return "aborted", str(exc) or "terminated"
    if isinstance(exc, KeyboardInterrupt):
        return "aborted", "interrupted (Ctrl-C)"
    code: Any = None
    if isinstance(exc, SystemExit):
        code = exc.code
    elif type(exc).__name__ == "Exit" and not isinstance(exc, LabctlError):  # typer/click Exit
        code = getattr(exc, "exit_code", None)
    else:
        return "failed", f"{type(exc).__name__}: {exc}"
    if code in (None, 0):
        return "success", ""
    if code == 130:
        return "aborted", "interrupted (exit code 130)"
    return "failed", f"exited with code {code}"


class RunStore:
    """The run directory (``--out``, default ``./runs``): one new HDF5 file per run.

    Parameters
    ----------
    out_dir
        Directory for run files; created (with parents) when the first run is created.

    Raises
    ------
    InputError
        If ``out_dir`` exists but is not a writable directory.
    """

    def __init__(self, out_dir: str | os.PathLike[str] = "runs") -> None:
        self.out_dir = Path(out_dir)
        if self.out_dir.exists():
            if not self.out_dir.is_dir():
                raise InputError(f"--out {self.out_dir}: exists and is not a directory",
                                 hint="give a directory for the run files (default ./runs)")
            if not os.access(self.out_dir, os.W_OK | os.X_OK):
                raise InputError(f"--out {self.out_dir}: directory is not writable",
                                 hint="choose another --out directory or fix its permissions")

    def __repr__(self) -> str:
        return f"RunStore({str(self.out_dir)!r})"

    def bench_state(self, bench_id: str) -> BenchState:
        """The current state of bench ``bench_id`` (``<out>/bench-state/<bench_id>.json``)."""
        return BenchState(self.out_dir, bench_id)

    def list(self) -> list[RunRecord]:
        """All runs in the directory (see :func:`list_runs`)."""
        return list_runs(self.out_dir) if self.out_dir.is_dir() else []

    def create(
        self,
        procedure: str,
        params: Mapping[str, Any] | None = None,
        bench: Mapping[str, Any] | None = None,
        command_line: Sequence[str] | None = None,
        seed: int | None = None,
        links: Mapping[str, str | os.PathLike[str]] | None = None,
        *,
        bench_id: str | None = None,
        title: str | None = None,
    ) -> Run:
        """Create a new run file, status ``running``, with its provenance written and flushed.

        Parameters
        ----------
        procedure
            Procedure name, ``[a-z][a-z0-9_-]*`` (it goes into the file name).
        params
            The procedure's parameters (JSON-able mapping, numpy allowed), SI units.
        bench
            The bench description (``BenchConfig.describe()``), without the emulator section.
        command_line
            argv of the command (default ``sys.argv``).
        seed
            Random seed the run used, or None.
        links
            Role -> run file this run uses (see :meth:`Run.link`).
        bench_id
            The bench's id (FPGA serial or emulated-bench hash), recorded for provenance.
        title
            NeXus title (default ``"<procedure> <start UTC>"``).

        Returns
        -------
        Run
            Named ``<UTC yyyymmddTHHMMSS.mmmZ>-<procedure>-<6 hex>.h5`` in ``out_dir``.
        """
        import numpy as np

        h5py = _h5py()
        if not isinstance(procedure, str) or not _PROCEDURE_RE.match(procedure):
            raise ValueError(f"procedure name {procedure!r} must match [a-z][a-z0-9_-]* "
                             "(max 40 chars)")
        # convert before touching the disk: a refused value leaves no half-made file
        to_jsonable(dict(params or {}), "params")
        to_jsonable(dict(bench or {}), "bench")
        argv = [str(a) for a in (sys.argv if command_line is None else command_line)]
        if seed is not None and not isinstance(seed, (int, np.integer)):
            raise TypeError(f"seed must be an int or None, got {type(seed).__name__}")
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"--out {self.out_dir}: cannot create the directory "
                             f"({exc.strerror or exc})",
                             hint="choose another --out directory") from None
        start = _utc_now()
        for _attempt in range(20):
            path = self.out_dir / f"{_file_stamp(start)}-{procedure}-{secrets.token_hex(3)}.h5"
            if path.exists():
                continue
            try:
                f = h5py.File(path, "w-", track_order=True)
                break
            except FileExistsError:
                continue
            except OSError as exc:
                if path.exists():
                    continue
                raise InputError(f"--out {self.out_dir}: cannot create a run file there ({exc})",
                                 hint="check that the directory is writable") from None
        else:  # pragma: no cover - 20 collisions of 24 random bits within one millisecond
            raise RuntimeError("could not find a free run file name")
        try:
            _init_file(f, path, procedure, start, params or {}, bench or {}, argv, seed,
                       bench_id, title)
            f.flush()
        except BaseException:
            f.close()
            with contextlib.suppress(OSError):
                path.unlink()
            raise
        key = str(path.resolve())
        _LIVE.add(key)
        run = Run(path, f, procedure, start)
        weakref.finalize(run, _LIVE.discard, key)  # a run dropped without close() is not live
        for role, target in (links or {}).items():
            run.link(role, target)
        return run


def _init_file(f: Any, path: Path, procedure: str, start: _dt.datetime,
               params: Mapping[str, Any], bench: Mapping[str, Any], argv: list[str],
               seed: int | None, bench_id: str | None, title: str | None) -> None:
    import numpy as np

    h5py = _h5py()
    _seta(f, "NX_class", "NXroot")
    _seta(f, "default", "entry")
    _seta(f, "file_name", path.name)
    _seta(f, "file_time", _iso(start))
    _seta(f, "creator", "labctl")
    _seta(f, "creator_version", __version__)
    _seta(f, "HDF5_Version", h5py.version.hdf5_version)
    _seta(f, "h5py_version", h5py.version.version)
    _seta(f, "labctl_schema_version", np.int64(SCHEMA_VERSION))
    e = f.create_group("entry", track_order=True)
    _seta(e, "NX_class", "NXentry")
    _seta(e, "labctl_schema_version", np.int64(SCHEMA_VERSION))
    _seta(e, "procedure", procedure)
    _seta(e, "status", "running")
    _seta(e, "message", "")
    _seta(e, "labctl_version", __version__)
    _seta(e, "command_line", json.dumps(argv))
    if seed is not None:
        _seta(e, "seed", np.int64(seed))
    if bench_id is not None:
        _seta(e, "bench_id", str(bench_id))
    _text_dataset(e, "title", title or f"{procedure} {_iso(start)}")
    _text_dataset(e, "entry_identifier", path.stem)
    _text_dataset(e, "start_time", _iso(start))
    prog = _text_dataset(e, "program_name", "labctl")
    _seta(prog, "version", __version__)
    _seta(prog, "configuration", shlex.join(argv))
    _json_group(e, "parameters", "NXparameters", params, "params")
    inst = _json_group(e, "instrument", "NXinstrument", bench, "bench")
    _text_dataset(inst, "name", str(bench_id or bench.get("name") or "unknown"))


# ---------------------------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DatasetInfo:
    """One dataset of a run file: HDF5 path, stored shape, dtype and units."""

    path: str
    shape: tuple[int, ...]
    dtype: str
    units: str | None


@dataclass(frozen=True)
class GroupInfo:
    """One NXdata group: its plot attributes, datasets and completed points."""

    name: str
    signal: str | None
    axes: list[str]
    auxiliary: list[str]
    stream: bool
    points: int
    columns: dict[str, DatasetInfo]
    units: dict[str, str]


@dataclass(frozen=True)
class AttachedFile:
    """A file written next to a run (figure, CSV) as recorded in the run."""

    role: str
    path: Path


@dataclass
class RunRecord:
    """What a run file says, read once (use :meth:`data` for the arrays).

    ``status`` is one of ``success``, ``aborted``, ``failed``, ``incomplete`` (the writer died
    before closing: every flushed point is there), ``running`` (a live process is writing it)
    or ``unreadable`` (``message`` says why; only from :func:`list_runs`).
    """

    path: Path
    status: str
    message: str = ""
    procedure: str | None = None
    params: dict[str, Any] = field(default_factory=dict)
    bench: dict[str, Any] = field(default_factory=dict)
    bench_id: str | None = None
    results: dict[str, Any] = field(default_factory=dict)
    key_results: list[str] = field(default_factory=list)
    provides: dict[str, dict[str, Any]] = field(default_factory=dict)
    start_utc: _dt.datetime | None = None
    end_utc: _dt.datetime | None = None
    seed: int | None = None
    labctl_version: str | None = None
    command_line: list[str] = field(default_factory=list)
    links: dict[str, Path] = field(default_factory=dict)
    files: list[AttachedFile] = field(default_factory=list)
    schema_version: int | None = None
    h5py_version: str | None = None
    hdf5_version: str | None = None
    default: str | None = None
    nxdata: dict[str, GroupInfo] = field(default_factory=dict)
    datasets: list[DatasetInfo] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def duration(self) -> float | None:
        """Seconds from start to end (None while running or if incomplete)."""
        if self.start_utc and self.end_utc:
            return (self.end_utc - self.start_utc).total_seconds()
        return None

    @property
    def incomplete(self) -> bool:
        return self.status == "incomplete"

    def groups(self) -> list[str]:
        """Names of the NXdata groups, in creation order."""
        return list(self.nxdata)

    def _group(self, name: str) -> GroupInfo:
        try:
            return self.nxdata[name]
        except KeyError:
            raise KeyError(f"{self.path.name} has no NXdata group {name!r}; it has "
                           f"{self.groups()}") from None

    def units(self, name: str) -> dict[str, str]:
        """Dataset name -> SI units in NXdata group ``name``."""
        return dict(self._group(name).units)

    def points(self, name: str) -> int:
        """Completed points (rows) in NXdata group ``name``.

        For a stream: rows whose every column was written before the last flush. For a
        complete NXdata group: the length of the signal's first axis (1 for a scalar).
        """
        return self._group(name).points

    def data(self, name: str) -> dict[str, np.ndarray]:
        """All datasets of NXdata group ``name`` as numpy arrays (streams cut to ``points``)."""
        import numpy as np

        info = self._group(name)
        out: dict[str, np.ndarray] = {}
        with _open_for_read(self.path) as f:
            g = f["entry"][name]
            for col in info.columns:
                try:
                    ds = g[col]
                    out[col] = ds[: info.points] if info.stream and ds.ndim else ds[()]
                except Exception as exc:
                    raise InputError(f"{self.path}: dataset /entry/{name}/{col} cannot be read "
                                     f"({type(exc).__name__}: {exc})",
                                     hint="the file may be damaged") from None
        if info.stream:
            for col in info.units:
                out.setdefault(col, np.empty(0))
        return out

    def summary(self) -> dict[str, Any]:
        """A JSON-able dict of everything in the record (what ``labctl runs show --json``
        prints)."""
        return {
            "file": str(self.path),
            "name": self.path.name,
            "procedure": self.procedure,
            "status": self.status,
            "message": self.message,
            "start_utc": _iso(self.start_utc) if self.start_utc else None,
            "end_utc": _iso(self.end_utc) if self.end_utc else None,
            "duration_s": self.duration,
            "seed": self.seed,
            "bench_id": self.bench_id,
            "labctl_version": self.labctl_version,
            "schema_version": self.schema_version,
            "h5py_version": self.h5py_version,
            "hdf5_version": self.hdf5_version,
            "command_line": self.command_line,
            "params": self.params,
            "bench": self.bench,
            "results": self.results,
            "key_results": self.key_results,
            "provides": self.provides,
            "links": {k: str(v) for k, v in self.links.items()},
            "files": [{"role": a.role, "path": str(a.path)} for a in self.files],
            "default": self.default,
            "nxdata": {
                g.name: {
                    "signal": g.signal, "axes": g.axes, "auxiliary_signals": g.auxiliary,
                    "stream": g.stream, "points": g.points,
                    "datasets": {k: {"shape": list(d.shape), "dtype": d.dtype, "units": d.units}
                                 for k, d in g.columns.items()},
                }
                for g in self.nxdata.values()
            },
            "datasets": [{"path": d.path, "shape": list(d.shape), "dtype": d.dtype,
                          "units": d.units} for d in self.datasets],
            "notes": self.notes,
        }

    def key_values(self, limit: int = 4) -> dict[str, Any]:
        """The results ``labctl runs list`` shows.

        The names given as ``key`` to :meth:`Run.set_results`; without them, the first
        ``limit`` scalar results, numbers first, leaving out those that only repeat a
        parameter of the same name and value.
        """
        flat = {k: _py(v) for k, v in _flat_scalars(self.results)}
        if self.key_results:
            return {k: flat[k] for k in self.key_results if k in flat}
        params = {k: _py(v) for k, v in _flat_scalars(self.params)}
        names = [k for k, v in flat.items() if k != "procedure" and params.get(k, object()) != v]
        names.sort(key=lambda k: isinstance(flat[k], str))  # stable: numbers keep their order
        return {k: flat[k] for k in names[:limit]}


def _writer_alive(path: Path) -> bool:
    """True if a live process holds the run file open for writing.

    This process: from the store's own list. Other processes: HDF5's exclusive ``flock``,
    which the kernel drops when the writer dies, so a killed run reads as free.
    """
    if str(path.resolve()) in _LIVE:
        return True
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        return False
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError:
        return True  # EWOULDBLOCK: an exclusive lock is held
    finally:
        os.close(fd)  # also releases our shared lock
    return False


def _looks_hdf5(path: Path) -> bool:
    """HDF5 signature at offset 0, 512, 1024, ... (a user block shifts it)."""
    try:
        with open(path, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            offset = 0
            while offset + 8 <= size:
                fh.seek(offset)
                if fh.read(8) == HDF5_SIGNATURE:
                    return True
                offset = 512 if offset == 0 else offset * 2
    except OSError:
        return False
    return False


@contextlib.contextmanager
def _open_for_read(path: Path) -> Iterator[h5py.File]:
    """Open read-only; a file locked by a live writer is opened with ``locking=False``."""
    h5py = _h5py()
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        if "lock" not in str(exc).lower():
            raise
        f = h5py.File(path, "r", locking=False)
    try:
        yield f
    finally:
        f.close()


def _attrs(obj: Any, notes: list[str] | None = None) -> dict[str, Any]:
    out = {}
    for key in obj.attrs:
        try:
            out[key] = _py(obj.attrs[key])
        except Exception as exc:  # a damaged attribute of a killed file: skip, say so
            if notes is not None:
                notes.append(f"{obj.name} attribute {key!r} unreadable ({exc})")
    return out


def _text(group: Any, name: str) -> str | None:
    obj = group.get(name)
    if obj is None or not isinstance(obj, _h5py().Dataset):
        return None
    value = _py(obj[()])
    return value if isinstance(value, str) else str(value)


class _Reader:
    """Best-effort reading: a part a kill damaged becomes a note, never an exception.

    A kill in the middle of an ``H5Fflush`` can leave the newest metadata half written (e.g.
    a string that points into a heap block not yet on disk). Only objects written at that
    moment are affected, so each part of the record is read on its own.
    """

    def __init__(self) -> None:
        self.notes: list[str] = []

    def get(self, what: str, fn: Any, default: Any) -> Any:
        try:
            return fn()
        except Exception as exc:
            self.notes.append(f"{what}: unreadable ({type(exc).__name__}: {exc})")
            return default

    def json_dict(self, group: Any, name: str) -> dict[str, Any]:
        def read() -> dict[str, Any]:
            text = _text(group, name)
            if text is None:
                return {}
            value = json.loads(text)
            return value if isinstance(value, dict) else {"value": value}

        if group is None:
            return {}
        return self.get(f"{group.name}/{name}", read, {})


def _hard_children(group: Any, r: _Reader) -> Iterator[tuple[str, Any]]:
    """(name, object) for children reachable by hard links (external links not followed)."""
    h5py = _h5py()
    for key in r.get(f"{group.name} (member list)", lambda: list(group), []):
        obj = r.get(f"{group.name}/{key}", lambda k=key: (
            group.get(k) if isinstance(group.get(k, getlink=True), h5py.HardLink) else None),
            None)
        if obj is not None:
            yield key, obj


def _walk(group: Any, out: list[DatasetInfo], r: _Reader) -> None:
    """Every dataset reachable by hard links."""
    h5py = _h5py()
    for _key, obj in _hard_children(group, r):
        if isinstance(obj, h5py.Group):
            _walk(obj, out, r)
        elif isinstance(obj, h5py.Dataset):
            units = r.get(f"{obj.name} units", lambda o=obj: o.attrs.get("units"), None)
            out.append(DatasetInfo(obj.name, tuple(obj.shape), str(obj.dtype),
                                   None if units is None else str(_py(units))))


def _read_group(g: Any, r: _Reader) -> GroupInfo:
    h5py = _h5py()
    a = _attrs(g, r.notes)
    cols: dict[str, DatasetInfo] = {}
    units: dict[str, str] = {}
    for key, ds in _hard_children(g, r):
        if isinstance(ds, h5py.Dataset):
            u = r.get(f"{ds.name} units", lambda d=ds: d.attrs.get("units"), None)
            cols[key] = DatasetInfo(ds.name, tuple(ds.shape), str(ds.dtype),
                                    None if u is None else str(_py(u)))
            if u is not None:
                units[key] = str(_py(u))
    stream = bool(a.get("labctl_stream", 0))
    axes = a.get("axes", [])
    axes = [axes] if isinstance(axes, str) else list(axes)
    aux = a.get("auxiliary_signals", [])
    aux = [aux] if isinstance(aux, str) else list(aux)
    signal = a.get("signal")
    if stream:
        with contextlib.suppress(ValueError, TypeError):
            for k, v in json.loads(a.get("column_units", "{}")).items():
                units.setdefault(k, v)
        declared = a.get("columns", [])
        declared = [declared] if isinstance(declared, str) else list(declared)
        lengths = [c.shape[0] if c.shape else 0 for c in cols.values()]
        if any(c not in cols for c in declared):
            lengths.append(0)  # a declared column never got its first value
        points = min([int(a.get("points", 0)), *lengths])
    else:
        sig = cols.get(signal) if signal else None
        points = (sig.shape[0] if sig.shape else 1) if sig is not None else 0
    return GroupInfo(g.name.rsplit("/", 1)[-1], signal, axes, aux, stream, max(points, 0),
                     cols, units)


def _read_record(f: Any, path: Path, live: bool) -> RunRecord:
    h5py = _h5py()
    r = _Reader()
    e = r.get("/entry", lambda: f.get("entry"), None)
    if not isinstance(e, h5py.Group) or "labctl_schema_version" not in e.attrs:
        raise InputError(f"{path} is an HDF5 file but not a labctl run file "
                         "(no /entry with labctl_schema_version)",
                         hint="labctl runs show reads files written by labctl's run store")
    a = _attrs(e, r.notes)
    schema = a.get("labctl_schema_version")
    if isinstance(schema, int) and schema > SCHEMA_VERSION:
        r.notes.append(f"schema version {schema} is newer than this labctl reads "
                       f"({SCHEMA_VERSION}); fields it does not know are ignored")
    raw = str(a.get("status", "running"))
    message = str(a.get("message", ""))
    if raw == "running":
        if live:
            status, message = "running", "a live process is still writing this run"
        else:
            status = "incomplete"
            message = ("the run did not finish (its process was killed or crashed); every point "
                       "flushed before that is kept")
    else:
        status = raw
    argv = r.get("command_line", lambda: json.loads(a.get("command_line", "[]")), [])

    def linked(rel_text: str, abs_text: str) -> Path:
        rel = Path(os.path.normpath(path.parent / rel_text))
        absolute = Path(abs_text) if abs_text else rel
        return rel if rel.exists() or not absolute.exists() else absolute

    def read_links() -> dict[str, Path]:
        lg = e.get("links")
        if not isinstance(lg, h5py.Group):
            return {}
        recorded = json.loads(_py(lg.attrs.get("json", "{}")))
        return {role: linked(v.get("path", ""), v.get("absolute", ""))
                for role, v in recorded.items()}

    def read_files() -> list[AttachedFile]:
        fg = e.get("files")
        if not isinstance(fg, h5py.Group):
            return []
        return [AttachedFile(str(v.get("role", "")), linked(v.get("path", ""),
                                                            v.get("absolute", "")))
                for v in json.loads(_py(fg.attrs.get("json", "[]")))]

    def read_provides() -> dict[str, dict[str, Any]]:
        pg = e.get("provides")
        if not isinstance(pg, h5py.Group):
            return {}
        return {role: r.json_dict(pg, role) for role, _ in _hard_children(pg, r)}

    results_group = r.get("/entry/results", lambda: e.get("results"), None)
    key_results = r.get("/entry/results key_results", lambda: list(json.loads(
        _py(results_group.attrs.get("key_results", "[]")))) if results_group else [], [])
    nxdata: dict[str, GroupInfo] = {}
    for key, g in _hard_children(e, r):
        if isinstance(g, h5py.Group) and r.get(f"{g.name} NX_class", lambda g=g: _py(
                g.attrs.get("NX_class")), None) == "NXdata":
            info = r.get(f"NXdata {g.name}", lambda g=g: _read_group(g, r), None)
            if info is not None:
                nxdata[key] = info
    datasets: list[DatasetInfo] = []
    _walk(f, datasets, r)
    root = _attrs(f, r.notes)
    seed = a.get("seed")
    return RunRecord(
        path=path,
        status=status,
        message=message,
        procedure=a.get("procedure"),
        params=r.json_dict(e.get("parameters"), "json"),
        bench=r.json_dict(e.get("instrument"), "json"),
        bench_id=a.get("bench_id"),
        results=r.json_dict(results_group, "json") if results_group is not None else {},
        key_results=[str(k) for k in key_results],
        provides=r.get("/entry/provides", read_provides, {}),
        start_utc=r.get("/entry/start_time", lambda: _parse_iso(_text(e, "start_time")), None),
        end_utc=r.get("/entry/end_time", lambda: _parse_iso(_text(e, "end_time")), None),
        seed=None if seed is None else int(seed),
        labctl_version=a.get("labctl_version"),
        command_line=[str(x) for x in argv] if isinstance(argv, list) else [],
        links=r.get("/entry/links", read_links, {}),
        files=r.get("/entry/files", read_files, []),
        schema_version=schema if isinstance(schema, int) else None,
        h5py_version=root.get("h5py_version"),
        hdf5_version=root.get("HDF5_Version"),
        default=a.get("default"),
        nxdata=nxdata,
        datasets=datasets,
        notes=r.notes,
    )


def open_run(path: str | os.PathLike[str]) -> RunRecord:
    """Read a run file (read-only). Works on a run killed mid-way and on one still running.

    Raises
    ------
    InputError
        If the path is missing, is a directory, is not HDF5, is not a labctl run file, or is
        too damaged for HDF5 to open (the message names the path).
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"run file {p} not found",
                         hint="`labctl runs list DIR` shows the run files in a directory")
    if p.is_dir():
        raise InputError(f"{p} is a directory, not a run file",
                         hint=f"`labctl runs list {p}` lists the runs in it")
    if not _looks_hdf5(p):
        raise InputError(f"{p} is not an HDF5 file", hint="give a .h5 file written by labctl")
    live = _writer_alive(p)
    try:
        with _open_for_read(p) as f:
            return _read_record(f, p, live)
    except LabctlError:
        raise
    except Exception as exc:
        if live:  # a writer mid-flush can show a reader inconsistent metadata: not an error
            return RunRecord(path=p, status="running",
                             message=f"a live process is writing this run; could not read it "
                             f"yet ({type(exc).__name__}: {exc})",
                             start_utc=_stamp_time(p.name))
        raise InputError(f"{p}: HDF5 cannot read this file ({type(exc).__name__}: {exc})",
                         hint="the file may be truncated or damaged") from None


def list_runs(directory: str | os.PathLike[str]) -> list[RunRecord]:
    """Every ``*.h5`` run file in ``directory`` (not recursive), sorted by start time.

    A file that cannot be read is listed with status ``unreadable`` and the reason in
    ``message``; this never raises for a bad file.

    Raises
    ------
    InputError
        If ``directory`` is not a directory.
    """
    d = Path(directory)
    if not d.is_dir():
        raise InputError(f"run directory {d} not found" if not d.exists()
                         else f"{d} is not a directory",
                         hint="give the --out directory of the runs (default ./runs)")
    records = []
    for p in sorted(d.glob("*.h5")):
        try:
            records.append(open_run(p))
        except Exception as exc:  # one bad file must not hide the others
            reason = exc.message if isinstance(exc, LabctlError) else f"{type(exc).__name__}: {exc}"
            records.append(RunRecord(path=p, status="unreadable", message=reason,
                                     start_utc=_stamp_time(p.name)))

    def key(r: RunRecord) -> tuple[float, str]:
        t = r.start_utc or _stamp_time(r.path.name)
        if t is None:
            with contextlib.suppress(OSError):
                return (r.path.stat().st_mtime, r.path.name)
            return (math.inf, r.path.name)
        return (t.timestamp(), r.path.name)

    return sorted(records, key=key)


def entry_from_run(path: str | os.PathLike[str], role: str) -> dict[str, Any]:
    """The value run file ``path`` provides for ``role``, as a bench-state style entry.

    Raises
    ------
    InputError
        If ``path`` is not a readable run file, did not finish successfully, or does not
        provide ``role`` (the message names the option ``--<role>`` and the file).
    """
    check_role(role)
    rec = open_run(path)
    option = "--" + role.replace("_", "-")
    if rec.status != "success":
        raise InputError(
            f"{option} {path}: that run's status is '{rec.status}', not 'success'",
            hint=f"pass a run that finished successfully (labctl runs list {rec.path.parent})",
        )
    if role not in rec.provides:
        offers = ", ".join(sorted(rec.provides)) or "nothing"
        raise InputError(f"{option} {path}: that '{rec.procedure}' run provides no '{role}'",
                         hint=f"it provides: {offers}")
    entry = dict(rec.provides[role])
    when = rec.end_utc or rec.start_utc
    entry["source"] = str(rec.path)
    entry["time"] = when.isoformat() if when else None
    return entry
