"""Reading run files: ``open_run``, ``list_runs`` and the ``RunRecord`` they return.

Works on finished runs, on runs killed mid-way and on runs still being written (see
:mod:`labctl.core.store` for why that is safe).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from labctl.core.benchstate import check_role
from labctl.core.errors import InputError, LabctlError
from labctl.core.store.hdf5 import (
    LIVE_PATHS,
    SCHEMA_VERSION,
    flat_scalars,
    h5py_module,
    iso_time,
    normal_units,
    py_value,
    split_params,
    stamp_time,
)

if TYPE_CHECKING:  # pragma: no cover
    import h5py
    import numpy as np

__all__ = [
    "STATUSES",
    "AttachedFile",
    "DatasetInfo",
    "GroupInfo",
    "RunRecord",
    "entry_from_run",
    "list_runs",
    "open_run",
]

#: Statuses a reader reports. ``running``: a live process is still writing the file;
#: ``incomplete``: the writer died (killed, crashed, power cut) before closing the run.
STATUSES = ("success", "aborted", "failed", "incomplete", "running", "unreadable")

HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


def _parse_iso(text: str | None) -> _dt.datetime | None:
    if not text:
        return None
    try:
        return _dt.datetime.fromisoformat(str(text).replace("Z", "+00:00"))
    except ValueError:
        return None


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
    param_units: dict[str, str | None] = field(default_factory=dict)
    bench: dict[str, Any] = field(default_factory=dict)
    bench_id: str | None = None
    results: dict[str, Any] = field(default_factory=dict)
    key_results: list[str] = field(default_factory=list)
    provides: dict[str, dict[str, Any]] = field(default_factory=dict)
    start_utc: _dt.datetime | None = None
    end_utc: _dt.datetime | None = None
    #: device-clock seconds the run took (None: not recorded: files of earlier versions)
    bench_time_s: float | None = None
    seed: int | None = None
    labctl_version: str | None = None
    command_line: list[str] = field(default_factory=list)
    links: dict[str, Path] = field(default_factory=dict)
    files: list[AttachedFile] = field(default_factory=list)
    schema_version: int | None = None
    h5py_version: str | None = None
    hdf5_version: str | None = None
    software: dict[str, str] = field(default_factory=dict)
    fpga: dict[str, str] = field(default_factory=dict)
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
            "start_utc": iso_time(self.start_utc) if self.start_utc else None,
            "end_utc": iso_time(self.end_utc) if self.end_utc else None,
            "duration_s": self.duration,
            "bench_time_s": self.bench_time_s,
            "seed": self.seed,
            "bench_id": self.bench_id,
            "labctl_version": self.labctl_version,
            "schema_version": self.schema_version,
            "h5py_version": self.h5py_version,
            "hdf5_version": self.hdf5_version,
            "command_line": self.command_line,
            "params": self.params,
            "param_units": self.param_units,
            "software": self.software,
            "fpga": self.fpga,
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
        flat = {k: py_value(v) for k, v in flat_scalars(self.results)}
        if self.key_results:
            return {k: flat[k] for k in self.key_results if k in flat}
        params = {k: py_value(v) for k, v in flat_scalars(self.params)}
        names = [k for k, v in flat.items() if k != "procedure" and params.get(k, object()) != v]
        names.sort(key=lambda k: isinstance(flat[k], str))  # stable: numbers keep their order
        return {k: flat[k] for k in names[:limit]}


def _writer_alive(path: Path) -> bool:
    """True if a live process holds the run file open for writing.

    This process: from the store's own list. Other processes: HDF5's exclusive ``flock``,
    which the kernel drops when the writer dies, so a killed run reads as free.
    """
    if str(path.resolve()) in LIVE_PATHS:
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
    h5py = h5py_module()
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
            out[key] = py_value(obj.attrs[key])
        except Exception as exc:  # a damaged attribute of a killed file: skip, say so
            if notes is not None:
                notes.append(f"{obj.name} attribute {key!r} unreadable ({exc})")
    return out


def _text(group: Any, name: str) -> str | None:
    obj = group.get(name)
    if obj is None or not isinstance(obj, h5py_module().Dataset):
        return None
    value = py_value(obj[()])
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
    h5py = h5py_module()
    for key in r.get(f"{group.name} (member list)", lambda: list(group), []):
        obj = r.get(f"{group.name}/{key}", lambda k=key: (
            group.get(k) if isinstance(group.get(k, getlink=True), h5py.HardLink) else None),
            None)
        if obj is not None:
            yield key, obj


def _walk(group: Any, out: list[DatasetInfo], r: _Reader) -> None:
    """Every dataset reachable by hard links."""
    h5py = h5py_module()
    for _key, obj in _hard_children(group, r):
        if isinstance(obj, h5py.Group):
            _walk(obj, out, r)
        elif isinstance(obj, h5py.Dataset):
            units = r.get(f"{obj.name} units", lambda o=obj: o.attrs.get("units"), None)
            out.append(DatasetInfo(obj.name, tuple(obj.shape), str(obj.dtype),
                                   None if units is None else normal_units(
                                       str(py_value(units)))))


def _read_group(g: Any, r: _Reader) -> GroupInfo:
    h5py = h5py_module()
    a = _attrs(g, r.notes)
    cols: dict[str, DatasetInfo] = {}
    units: dict[str, str] = {}
    for key, ds in _hard_children(g, r):
        if isinstance(ds, h5py.Dataset):
            u = r.get(f"{ds.name} units", lambda d=ds: d.attrs.get("units"), None)
            # "N*m" of older files reads as "N m"
            text = None if u is None else normal_units(str(py_value(u)))
            cols[key] = DatasetInfo(ds.name, tuple(ds.shape), str(ds.dtype), text)
            if text is not None:
                units[key] = text
    stream = bool(a.get("labctl_stream", 0))
    axes = a.get("axes", [])
    axes = [axes] if isinstance(axes, str) else list(axes)
    aux = a.get("auxiliary_signals", [])
    aux = [aux] if isinstance(aux, str) else list(aux)
    signal = a.get("signal")
    if stream:
        with contextlib.suppress(ValueError, TypeError):
            for k, v in json.loads(a.get("column_units", "{}")).items():
                units.setdefault(k, normal_units(str(v)))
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
    h5py = h5py_module()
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
        recorded = json.loads(py_value(lg.attrs.get("json", "{}")))
        return {role: linked(v.get("path", ""), v.get("absolute", ""))
                for role, v in recorded.items()}

    def read_files() -> list[AttachedFile]:
        fg = e.get("files")
        if not isinstance(fg, h5py.Group):
            return []
        return [AttachedFile(str(v.get("role", "")), linked(v.get("path", ""),
                                                            v.get("absolute", "")))
                for v in json.loads(py_value(fg.attrs.get("json", "[]")))]

    def read_provides() -> dict[str, dict[str, Any]]:
        pg = e.get("provides")
        if not isinstance(pg, h5py.Group):
            return {}
        return {role: r.json_dict(pg, role) for role, _ in _hard_children(pg, r)}

    results_group = r.get("/entry/results", lambda: e.get("results"), None)
    key_results = r.get("/entry/results key_results", lambda: list(json.loads(
        py_value(results_group.attrs.get("key_results", "[]")))) if results_group else [], [])
    nxdata: dict[str, GroupInfo] = {}
    for key, g in _hard_children(e, r):
        if isinstance(g, h5py.Group) and r.get(f"{g.name} NX_class", lambda g=g: py_value(
                g.attrs.get("NX_class")), None) == "NXdata":
            info = r.get(f"NXdata {g.name}", lambda g=g: _read_group(g, r), None)
            if info is not None:
                nxdata[key] = info
    datasets: list[DatasetInfo] = []
    _walk(f, datasets, r)
    root = _attrs(f, r.notes)
    seed = a.get("seed")
    params, param_units = split_params(r.json_dict(e.get("parameters"), "json"),
                                       schema if isinstance(schema, int) else None)
    return RunRecord(
        path=path,
        status=status,
        message=message,
        procedure=a.get("procedure"),
        params=params,
        param_units=param_units,
        bench=r.json_dict(e.get("instrument"), "json"),
        bench_id=a.get("bench_id"),
        results=r.json_dict(results_group, "json") if results_group is not None else {},
        key_results=[str(k) for k in key_results],
        provides=r.get("/entry/provides", read_provides, {}),
        start_utc=r.get("/entry/start_time", lambda: _parse_iso(_text(e, "start_time")), None),
        end_utc=r.get("/entry/end_time", lambda: _parse_iso(_text(e, "end_time")), None),
        bench_time_s=r.get("/entry/bench_time", lambda: float(e["bench_time"][()])
                           if "bench_time" in e else None, None),
        seed=None if seed is None else int(seed),
        labctl_version=a.get("labctl_version"),
        command_line=[str(x) for x in argv] if isinstance(argv, list) else [],
        links=r.get("/entry/links", read_links, {}),
        files=r.get("/entry/files", read_files, []),
        schema_version=schema if isinstance(schema, int) else None,
        h5py_version=root.get("h5py_version"),
        hdf5_version=root.get("HDF5_Version"),
        software={k[:-len("_version")]: str(v) for k, v in root.items()
                  if k in ("python_version", "numpy_version", "scipy_version")},
        fpga={k[len("fpga_"):]: str(v) for k, v in a.items() if k.startswith("fpga_")},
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
                             start_utc=stamp_time(p.name))
        truncated = "truncated file" in str(exc)
        raise InputError(f"{p}: HDF5 cannot read this file ({type(exc).__name__}: {exc})",
                         hint=f"a failed write cut it short: `labctl runs repair {p}`"
                         if truncated else "the file may be truncated or damaged") from None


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
                                     start_utc=stamp_time(p.name)))

    def key(r: RunRecord) -> tuple[float, str]:
        t = r.start_utc or stamp_time(r.path.name)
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
