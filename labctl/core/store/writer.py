"""Writing run files: ``RunStore`` makes one ``Run`` per run, ``Stream`` appends points.

See :mod:`labctl.core.store` for the file layout and the write mode.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import re
import secrets
import shlex
import signal
import sys
import threading
import weakref
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, overload

from labctl import __version__
from labctl.core.benchstate import BenchState, check_role
from labctl.core.errors import (
    EXIT_INTERRUPTED,
    EXIT_TERMINATED,
    STORAGE_ERRNOS,
    InputError,
    LabctlError,
    StorageError,
    Terminated,
)
from labctl.core.jsonable import to_jsonable
from labctl.core.store.hdf5 import (
    LIVE_PATHS,
    SCHEMA_VERSION,
    check_name,
    check_units,
    delete,
    file_stamp,
    flat_scalars,
    h5py_module,
    iso_time,
    param_entries,
    scalar_attr,
    set_attr,
    str_array,
    text_dataset,
)
from labctl.core.store.reader import RunRecord, entry_from_run, list_runs
from labctl.core.store.space import (
    abandon,
    check_room,
    file_size,
    is_storage_failure,
)

__all__ = ["Run", "RunAborted", "RunStore", "Stream"]

# Names the store itself uses inside /entry; NXdata groups must not take them.
_RESERVED = frozenset({
    "title", "entry_identifier", "start_time", "end_time", "duration", "bench_time",
    "program_name",
    "parameters", "instrument", "results", "links", "files", "provides",
})
_PROCEDURE_RE = re.compile(r"^[a-z][a-z0-9_-]{0,39}$")


class RunAborted(Terminated):
    """Raised in the main thread when SIGTERM arrives during ``with run:``.

    A KeyboardInterrupt subclass (:class:`~labctl.core.errors.Terminated`), so everything
    that cleans up after Ctrl-C (the bench's safe shutdown) does so after SIGTERM too; the
    CLI exits 143.
    """


def _utc_now() -> _dt.datetime:
    return _dt.datetime.now(_dt.timezone.utc)


def _json_group(parent: Any, name: str, nx_class: str, value: Mapping[str, Any],
                where: str, scalars: Mapping[str, Any] | None = None) -> Any:
    """(Re)write group ``name``: a ``json`` text dataset plus scalar attributes (of
    ``scalars`` if given, else of ``value``)."""
    data = to_jsonable(dict(value), where)
    delete(parent, name)
    g = parent.create_group(name, track_order=True)
    set_attr(g, "NX_class", nx_class)
    text_dataset(g, "json", json.dumps(data, sort_keys=False, allow_nan=False))
    for key, attr in flat_scalars(value if scalars is None else scalars):
        set_attr(g, key, attr)
    return g


def _rel(target: Path, start: Path) -> str:
    try:
        return Path(os.path.relpath(target, start)).as_posix()
    except ValueError:  # pragma: no cover - different drives on Windows
        return target.as_posix()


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

    @staticmethod
    def _row_bytes(col: _Column) -> int:
        import numpy as np

        return max(1, col.dtype.itemsize * int(np.prod(col.shape or (), dtype=np.int64)))

    def _chunk_rows(self, col: _Column) -> int:
        return int(max(1, min(1024, 65536 // self._row_bytes(col))))

    def _growth(self, rows: Mapping[str, Any], m: int) -> int:
        """Bytes appending ``m`` points adds to the file: the chunks rows n..n+m-1 open.

        Points are appended in order, so the chunk of row n-1 is already allocated and
        HDF5 allocates whole chunks (fill value included) as rows first reach them.
        """
        total = 0
        for k in rows:
            col = self._cols[k]
            c = self._chunk_rows(col)
            new_chunks = -(-(self._n + m) // c) - -(-self._n // c)
            # each new chunk also gets an entry in the column's chunk index (B-tree nodes)
            total += new_chunks * (c * self._row_bytes(col) + 4096)
        return total

    def _dataset(self, col: _Column) -> Any:
        if col.ds is None:
            shape = col.shape or ()
            rows = self._chunk_rows(col)
            nan = float("nan")
            fill = {"f": nan, "c": complex(nan, nan)}.get(col.dtype.kind)
            col.ds = self._group.create_dataset(
                col.name, shape=(self._n, *shape), maxshape=(None, *shape), dtype=col.dtype,
                chunks=(rows, *shape), fillvalue=fill)
            set_attr(col.ds, "units", col.units)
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
        with self._run._writing(self._growth(rows, 1), f"point {n + 1} of '{self.name}'"):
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
        with self._run._writing(self._growth(rows, m),
                                f"points {n + 1}-{n + m} of '{self.name}'"):
            for name, block in rows.items():
                ds = self._dataset(self._cols[name])
                ds.resize(n + m, axis=0)
                ds[n:n + m] = block
            self._commit(n + m)
        return self._n

    def _commit(self, n: int) -> None:
        # The point counter is written after the data, then everything is flushed: a reader
        # trusts min(counter, dataset lengths), so a point is only counted once it is whole.
        self._group.attrs.modify("points", n)
        self._run.flush()
        self._n = n  # only a flushed point counts (a failed flush leaves the old count)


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
        #: the ``level`` of the calibration this run used (``use("calibration")``): every
        #: other value it provides records it as ``drive_level`` (the drive it was measured
        #: at; ``procedures.gap.check_level``). Unset: no calibration used.
        self._drive_level: dict[str, Any] | None | bool = False
        self._streams: dict[str, Stream] = {}
        self._old_sigterm: Any = None
        self._sigterm_installed = False
        self._broken = ""  # why the file takes no more writes (a write into it failed)
        self._bench_clock: Callable[[], float] | None = None
        self._bench_t0 = 0.0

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

    @contextlib.contextmanager
    def _writing(self, nbytes: int, what: str) -> Iterator[None]:
        """A write of up to ``nbytes`` data bytes (``what``, in words) into the file.

        Refused before anything is written when it may not fit with the close's reserve
        (:mod:`labctl.core.store.space`); a failed HDF5 write inside it leaves the run
        ``broken``: nothing more goes into the file, which is closed without writing.

        Raises
        ------
        StorageError
            Not enough room, or the write failed; the message names the file.
        """
        if self._broken:
            raise StorageError(f"run file {self.path}: not writing {what}: {self._broken}")
        check_room(self.path, file_size(self._file, self.path), nbytes, what)
        try:
            yield
        except (OSError, RuntimeError) as exc:
            if not is_storage_failure(exc):
                raise
            self._broken = f"writing {what} failed ({str(exc).splitlines()[0][:200]})"
            raise StorageError(
                f"run file {self.path}: {self._broken}",
                hint=f"free disk space, then `labctl runs repair {self.path}` makes the points "
                     "written before readable again") from None

    def _used_name(self, name: str, overwrite: bool) -> None:
        check_name(name, "NXdata group name")
        if name in _RESERVED:
            raise ValueError(f"'{name}' is reserved in a run file; choose another group name")
        if name in self._entry:
            if not overwrite or name in self._streams:
                raise ValueError(f"run {self.path.name} already has a group '{name}'")
            delete(self._entry, name)

    def _maybe_default(self, name: str, default: bool) -> None:
        if default or self._default is None:
            self._default = name
            set_attr(self._entry, "default", name)

    # -- context manager ----------------------------------------------------------------------
    def __enter__(self) -> Run:
        self._check_open()
        if threading.current_thread() is threading.main_thread():
            with contextlib.suppress(ValueError, OSError):
                if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
                    self._old_sigterm = signal.signal(signal.SIGTERM, _raise_aborted)
                    self._sigterm_installed = True
        return self

    def __exit__(self, exc_type: Any, exc: BaseException | None, tb: Any) -> Literal[False]:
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

    def time_bench(self, clock: Callable[[], float]) -> None:
        """Record, when the run closes, the bench (device) time it took: ``clock()`` (s)
        now and then. An emulator runs faster than its bench: wall and bench time differ."""
        self._bench_t0 = float(clock())
        self._bench_clock = clock

    def _bench_elapsed(self) -> float | None:
        if self._bench_clock is None:
            return None
        try:
            return float(self._bench_clock()) - self._bench_t0
        except Exception:  # a lost link must not keep the status from being written
            return None

    def close(self, status: str = "success", message: str | None = None) -> None:
        """End the run: record status, message, end time, duration (wall clock) and bench
        time (device clock, when :meth:`time_bench` was called); close the file.

        On ``success`` the bench-state entries given to :meth:`provide` are published first
        (if that fails the run is recorded as ``failed`` and the error is raised).
        Closing twice does nothing.
        """
        if self.closed:
            return
        if status not in ("success", "aborted", "failed"):
            raise ValueError(f"status must be success, aborted or failed, got {status!r}")
        self._restore_sigterm()
        self._room_to_close(message or "")
        error: BaseException | None = None
        if status == "success":
            try:
                for state, role, value in self._pending_state:
                    state.set(role, value, source=self.path)
            except Exception as exc:
                status, message, error = "failed", f"{type(exc).__name__}: {exc}", exc
        bench_s = self._bench_elapsed()
        try:
            end = _utc_now()
            set_attr(self._entry, "status", status)
            set_attr(self._entry, "message", message or "")
            text_dataset(self._entry, "end_time", iso_time(end))
            ds = self._entry.create_dataset(
                "duration", data=(end - self.start_utc).total_seconds())
            set_attr(ds, "units", "s")
            if bench_s is not None:
                ds = self._entry.create_dataset("bench_time", data=bench_s)
                set_attr(ds, "units", "s")
                set_attr(ds, "long_name", "bench (device clock) time from start to end")
            self._file.flush()
        except (OSError, RuntimeError) as exc:
            if not is_storage_failure(exc):
                raise
            abandon(self._file)  # closing normally after a failed write crashes HDF5
            error = StorageError(f"run file {self.path}: writing its status failed "
                                 f"({str(exc).splitlines()[0][:200]})",
                                 hint="free disk space; the points written before are kept")
        finally:
            self._status = status
            self._message = message or ""
            self._file.close()
            LIVE_PATHS.discard(str(self.path.resolve()))
        if error is not None:
            raise error

    def _room_to_close(self, message: str) -> None:
        """Return if the status can be written; else close the file without writing, raise.

        Every write keeps a reserve for this, so it fails only when something else took the
        space (or a write broke the file): the run then reads as ``incomplete``, with its
        points, and the bench state is not changed.

        Raises
        ------
        StorageError
            No room for the status, or an earlier write failed.
        """
        try:
            if not self._broken:
                check_room(self.path, file_size(self._file, self.path),
                           3 * len(message.encode()) + 16 * 1024, "the run's status",
                           reserve=0, slack=0)
                return
        except StorageError as exc:
            self._broken = str(exc)
        self._status, self._message = "failed", self._broken
        abandon(self._file)
        LIVE_PATHS.discard(str(self.path.resolve()))
        raise StorageError(f"run file {self.path}: its status was not written (it reads as "
                           "incomplete): " + self._broken.removeprefix(f"run file {self.path}: "),
                           hint="free disk space; the points written before are kept")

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
        # one spelling on disk ("N m", not "N*m")
        entries = [(n, a, check_units(u, f"NXdata '{name}' dataset '{n}'"), k)
                   for n, a, u, k in entries]
        for ds_name, arr, _units, _ in entries:
            check_name(ds_name, f"NXdata '{name}' dataset")
            if arr.dtype.kind not in "biufc":
                raise TypeError(f"NXdata '{name}' dataset '{ds_name}': numeric data only, got "
                                f"dtype {arr.dtype}")
        nbytes = sum(int(e[1].nbytes) * 101 // 100 + 4096 for e in entries)
        with self._writing(nbytes, f"NXdata '{name}'"):
            self._used_name(name, overwrite)
            g = self._entry.create_group(name, track_order=True)
            set_attr(g, "NX_class", "NXdata")
            set_attr(g, "signal", sig_name)
            set_attr(g, "axes", str_array(axes_attr))
            for ax_name, idx in indices.items():
                set_attr(g, f"{ax_name}_indices", np.asarray(idx, dtype=np.int64))
            if aux:
                set_attr(g, "auxiliary_signals", str_array(aux))
            for key, value in (attrs or {}).items():
                attr = scalar_attr(value)
                if attr is None:
                    raise TypeError(f"NXdata '{name}': attribute {key!r} must be a scalar")
                set_attr(g, key, attr)
            for ds_name, arr, units, _ in entries:
                big = arr.size >= 4096 and arr.ndim >= 1
                ds = g.create_dataset(ds_name, data=arr,
                                      **({"compression": "gzip", "compression_opts": 4,
                                          "shuffle": True} if big else {}))
                set_attr(ds, "units", units)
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
            check_name(col_name, f"stream '{name}' column")
            if isinstance(spec, str):
                units, dtype, shape = spec, None, None
            else:
                units, dtype, shape = (tuple(spec) + (None, None))[:3]
            units = check_units(units, f"stream '{name}' column '{col_name}'")
            cols.append(_Column(col_name, units,
                                None if dtype is None else np.dtype(dtype),
                                None if shape is None else tuple(shape)))
            if dtype is not None and shape is None:
                cols[-1].shape = ()
        signal = signal or cols[0].name
        names = [c.name for c in cols]
        for wanted in [signal, *axes]:
            if wanted not in names:
                raise ValueError(f"stream '{name}': '{wanted}' is not one of its columns "
                                 f"{names}")
        with self._writing(4096 * (len(cols) + 1), f"stream '{name}'"):
            self._used_name(name, overwrite=False)
            g = self._entry.create_group(name, track_order=True)
            set_attr(g, "NX_class", "NXdata")
            set_attr(g, "signal", signal)
            set_attr(g, "axes", str_array(list(axes) or ["."]))
            for ax in axes:
                set_attr(g, f"{ax}_indices", np.int64(0))
            set_attr(g, "labctl_stream", np.int64(1))
            set_attr(g, "columns", str_array(names))
            set_attr(g, "column_units", json.dumps({c.name: c.units for c in cols}))
            set_attr(g, "points", np.int64(0))
            for key, value in (attrs or {}).items():
                attr = scalar_attr(value)
                if attr is None:
                    raise TypeError(f"stream '{name}': attribute {key!r} must be a scalar")
                set_attr(g, key, attr)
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
            set_attr(g, "axes", str_array((s.axes or ["."]) + ["."] * len(col.shape)))
        sig = s._cols[s.signal]
        aux = [c.name for c in s._cols.values()
               if c.name != s.signal and c.name not in s.axes and c.ds is not None
               and sig.shape is not None and c.shape == sig.shape]
        if aux:
            set_attr(g, "auxiliary_signals", str_array(aux))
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
        text = json.dumps(to_jsonable(new, "results"), allow_nan=False)
        with self._writing(3 * len(text), "the run's results"):
            g = _json_group(self._entry, "results", "NXcollection", new, "results")
            if key is not None:
                self._key_results = [str(k) for k in key]
            if self._key_results:
                set_attr(g, "key_results", json.dumps(self._key_results))
            self._results = new
            self.flush()

    def add_params(self, params: Mapping[str, Any]) -> None:
        """Add (or replace) parameters resolved once the run is open (a frequency taken from
        the bench's resonance, a settle time): stored as :meth:`RunStore.create` stores them,
        ``{"value": v, "units": u}`` per name."""
        self._check_open()
        g = self._entry["parameters"]
        current = json.loads(g["json"].asstr()[()])
        new = {**current, **param_entries(dict(params))}
        text = json.dumps(to_jsonable(new, "params"), allow_nan=False)
        with self._writing(3 * len(text), "the run's parameters"):
            _json_group(self._entry, "parameters", "NXparameters", new, "params",
                        scalars={k: v["value"] for k, v in new.items()})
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
        text = json.dumps(self._links)
        with self._writing(3 * len(text) + 4096, f"link '{role}'"):
            g = self._entry.require_group("links")
            set_attr(g, "NX_class", "NXcollection")
            set_attr(g, "json", text)
            set_attr(g, role, rel)
            delete(g, role)
            if target.suffix in (".h5", ".hdf5", ".nxs"):
                g[role] = h5py_module().ExternalLink(rel, "/entry")
            self.flush()

    def add_file(self, path: str | os.PathLike[str], role: str = "figure") -> None:
        """Record a file written next to the run file (a figure, a CSV table...)."""
        self._check_open()
        target = Path(path).resolve()
        # one record per file: adding it again updates its role
        self._files = [f for f in self._files if f["absolute"] != str(target)]
        self._files.append({"role": str(role), "path": _rel(target, self.path.parent.resolve()),
                            "absolute": str(target)})
        text = json.dumps(self._files)
        with self._writing(3 * len(text), f"the record of file {target.name}"):
            g = self._entry.require_group("files")
            set_attr(g, "NX_class", "NXcollection")
            set_attr(g, "json", text)
            self.flush()

    def provide(self, role: str, value: Mapping[str, Any],
                state: BenchState | None = None) -> None:
        """Record a value this run produces for the bench (resonance, calibration, ...).

        The value is stored in ``/entry/provides/<role>`` (so ``--<role> RUN`` can use it
        later); with ``state`` it also becomes the bench's current ``role`` when the run closes
        with status ``success`` (a failed or aborted run never changes the bench state). A run
        that used a calibration adds its ``level`` to every other value as ``drive_level``
        (None: that calibration records none), unless the value names its own.
        """
        self._check_open()
        check_role(role)
        if role not in ("calibration", "resonance") and self._drive_level is not False \
                and "drive_level" not in value:
            value = {**value, "drive_level": self._drive_level}
        data = to_jsonable(dict(value), f"provides['{role}']")
        text = json.dumps(data, allow_nan=False)
        with self._writing(2 * len(text), f"the run's {role}"):
            g = self._entry.require_group("provides")
            set_attr(g, "NX_class", "NXcollection")
            text_dataset(g, role, text)
            if state is not None:
                self._pending_state = [p for p in self._pending_state if p[1] != role]
                self._pending_state.append((state, role, dict(value)))
            self.flush()

    @overload
    def use(self, role: str, state: BenchState | None,
            override: str | os.PathLike[str] | None = None, *, required: Literal[True]
            ) -> dict[str, Any]: ...

    @overload
    def use(self, role: str, state: BenchState | None,
            override: str | os.PathLike[str] | None = None, *, required: bool = False
            ) -> dict[str, Any] | None: ...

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
        entry: dict[str, Any] | None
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
        if role == "calibration":
            self._drive_level = entry.get("level")
        return entry


def _raise_aborted(signum: int, frame: Any) -> None:
    raise RunAborted(signum)


def _classify(exc: BaseException | None) -> tuple[str, str]:
    """Run status and message for the exception (or None) that ended a ``with run:`` block."""
    if exc is None:
        return "success", ""
    if isinstance(exc, Terminated):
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
    if code == EXIT_INTERRUPTED:
        return "aborted", "interrupted (exit code 130)"
    if code == EXIT_TERMINATED:      # the Bench's SIGTERM handler (drivers.BenchTerminated)
        return "aborted", "terminated by signal SIGTERM (exit code 143)"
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
        fpga: Mapping[str, str] | None = None,
    ) -> Run:
        """Create a new run file, status ``running``, with its provenance written and flushed.

        Parameters
        ----------
        procedure
            Procedure name, ``[a-z][a-z0-9_-]*`` (it goes into the file name).
        params
            The run's parameters (JSON-able mapping, numpy allowed), SI units: a plain value
            is stored as ``{"value": v, "units": u}`` with the units its name's suffix says
            (``span_hz`` -> Hz, another number "1", text None); an entry already in that
            form is kept.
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
        fpga
            The FPGA's identity for provenance (``model``, ``serial``, ``firmware``,
            ``protocol``): ``/entry`` attributes ``fpga_<key>``.

        Returns
        -------
        Run
            Named ``<UTC yyyymmddTHHMMSS.mmmZ>-<procedure>-<6 hex>.h5`` in ``out_dir``.
        """
        import numpy as np

        h5py = h5py_module()
        if not isinstance(procedure, str) or not _PROCEDURE_RE.match(procedure):
            raise ValueError(f"procedure name {procedure!r} must match [a-z][a-z0-9_-]* "
                             "(max 40 chars)")
        # convert before touching the disk: a refused value leaves no half-made file
        params = param_entries(dict(params or {}))
        to_jsonable(params, "params")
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
        # provenance and the close's reserve must fit before the file exists
        check_room(self.out_dir, 0, 3 * len(json.dumps(to_jsonable(
            {"p": dict(params or {}), "b": dict(bench or {}), "a": argv}, "params")))
            + 32 * 1024, "a new run file", label="--out")  # measured: 13 KB besides the JSON
        start = _utc_now()
        for _attempt in range(20):
            path = self.out_dir / f"{file_stamp(start)}-{procedure}-{secrets.token_hex(3)}.h5"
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
                if exc.errno in STORAGE_ERRNOS:
                    raise StorageError(f"--out {self.out_dir}: cannot create a run file there "
                                       f"({exc.strerror})",
                                       hint="free disk space and run again") from None
                raise InputError(f"--out {self.out_dir}: cannot create a run file there ({exc})",
                                 hint="check that the directory is writable") from None
        else:  # pragma: no cover - 20 collisions of 24 random bits within one millisecond
            raise RuntimeError("could not find a free run file name")
        try:
            _init_file(f, path, procedure, start, params, bench or {}, argv, seed,
                       bench_id, title)
            for key, value in (fpga or {}).items():
                set_attr(f["entry"], f"fpga_{key}", str(value))
            f.flush()
        except BaseException as exc:
            failed = isinstance(exc, (OSError, RuntimeError)) and is_storage_failure(exc)
            if failed:
                abandon(f)  # closing normally after a failed write crashes HDF5
            else:
                f.close()
            with contextlib.suppress(OSError):
                path.unlink()
            if failed:
                raise StorageError(f"--out {self.out_dir}: writing a new run file failed "
                                   f"({str(exc).splitlines()[0][:200]})",
                                   hint="free disk space and run again") from None
            raise
        key = str(path.resolve())
        LIVE_PATHS.add(key)
        run = Run(path, f, procedure, start)
        weakref.finalize(run, LIVE_PATHS.discard, key)  # a run dropped without close() is not live
        for role, target in (links or {}).items():
            run.link(role, target)
        return run


def _software_versions() -> dict[str, str]:
    """Python, numpy and scipy versions for provenance (scipy's without importing it for
    this; "not installed" if absent)."""
    import platform

    import numpy as np

    return {"python": platform.python_version(), "numpy": np.__version__,
            "scipy": distribution_version("scipy")}


def distribution_version(name: str) -> str:
    """The installed version of the distribution of package ``name`` ("not installed" if
    absent): the imported package's ``__version__``, else the name of its ``.dist-info``
    beside it, else its metadata (importlib.metadata: its import and its scan of every
    installed distribution cost ~50-100 ms of each run file)."""
    import importlib.util

    version = getattr(sys.modules.get(name), "__version__", None)
    if isinstance(version, str):
        return version
    try:
        spec = importlib.util.find_spec(name)      # finds, does not import
    except (ImportError, ValueError):
        spec = None
    if spec is None:
        return "not installed"
    for where in spec.submodule_search_locations or ():
        infos = list(Path(where).parent.glob(f"{name}-*.dist-info"))
        found = re.fullmatch(re.escape(name) + r"-(.+)\.dist-info", infos[0].name) \
            if len(infos) == 1 else None
        if found:
            return found.group(1)
    import importlib.metadata

    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def _init_file(f: Any, path: Path, procedure: str, start: _dt.datetime,
               params: Mapping[str, Any], bench: Mapping[str, Any], argv: list[str],
               seed: int | None, bench_id: str | None, title: str | None) -> None:
    import numpy as np

    h5py = h5py_module()
    set_attr(f, "NX_class", "NXroot")
    set_attr(f, "default", "entry")
    set_attr(f, "file_name", path.name)
    set_attr(f, "file_time", iso_time(start))
    set_attr(f, "creator", "labctl")
    set_attr(f, "creator_version", __version__)
    set_attr(f, "HDF5_Version", h5py.version.hdf5_version)
    set_attr(f, "h5py_version", h5py.version.version)
    for name, version in _software_versions().items():
        set_attr(f, f"{name}_version", version)
    set_attr(f, "labctl_schema_version", np.int64(SCHEMA_VERSION))
    e = f.create_group("entry", track_order=True)
    set_attr(e, "NX_class", "NXentry")
    set_attr(e, "labctl_schema_version", np.int64(SCHEMA_VERSION))
    set_attr(e, "procedure", procedure)
    set_attr(e, "status", "running")
    set_attr(e, "message", "")
    set_attr(e, "labctl_version", __version__)
    set_attr(e, "command_line", json.dumps(argv))
    if seed is not None:
        set_attr(e, "seed", np.int64(seed))
    if bench_id is not None:
        set_attr(e, "bench_id", str(bench_id))
    text_dataset(e, "title", title or f"{procedure} {iso_time(start)}")
    text_dataset(e, "entry_identifier", path.stem)
    text_dataset(e, "start_time", iso_time(start))
    prog = text_dataset(e, "program_name", "labctl")
    set_attr(prog, "version", __version__)
    set_attr(prog, "configuration", shlex.join(argv))
    # attributes keep the plain values (as schema 1) for h5py users; the json has the units
    _json_group(e, "parameters", "NXparameters", params, "params",
                scalars={k: v["value"] for k, v in params.items()})
    inst = _json_group(e, "instrument", "NXinstrument", bench, "bench")
    text_dataset(inst, "name", str(bench_id or bench.get("name") or "unknown"))
