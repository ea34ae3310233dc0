"""The bench's current state: which resonance, calibration, plant model and controller are live.

One small JSON file per bench, ``<out>/bench-state/<bench-id>.json``, kept by the run store.
Each entry (role) is the value a run produced plus the run file it came from::

    {
      "schema": 1,
      "bench_id": "emu-3f2a9c01d4",
      "entries": {
        "calibration": {"c2": 0.52, ..., "source": "/abs/runs/...-calibrate-1a2b3c.h5",
                        "source_relative": "20260509T073525.123Z-calibrate-1a2b3c.h5",
                        "time": "2026-05-09T07:35:31.456789+00:00"}
      }
    }

Later procedures read an entry with :meth:`BenchState.get`; a ``--calibration RUN`` style option
overrides it with the value the given run file *provides* (``/entry/provides/<role>``), which
the run store's ``Run.use`` reads. Writes are atomic (temporary file + ``os.replace``) and
serialised between processes with an advisory lock, so a killed or concurrent writer never
leaves a half-written state file.

This module imports only the standard library, so config code can compute bench ids cheaply.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import os
import re
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from labctl.core.errors import STORAGE_ERRNOS, InputError, StorageError
from labctl.core.jsonable import to_jsonable

STATE_SCHEMA_VERSION = 1
STATE_DIR = "bench-state"
#: Keys an entry adds to the value it stores; a value may not use them itself.
RESERVED_KEYS = ("source", "source_relative", "time")

_BENCH_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
_ROLE_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]{0,63}$")


def _utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="microseconds")


def emulated_bench_id(emulator_section: Mapping[str, Any], seed: int) -> str:
    """Stable id of an emulated bench: a hash of its ``[emulator]`` section and seed.

    The hash is SHA-256 of the canonical JSON (sorted keys, no spaces) of the section with
    ``seed`` set to the given seed, so two bench files with the same planted physics and seed
    share one bench state regardless of key order or comments.

    Parameters
    ----------
    emulator_section
        The ``[emulator]`` table as parsed from TOML (nested dicts, lists, numbers, strings).
    seed
        The emulator's random seed (overrides a ``seed`` key in the section).

    Returns
    -------
    str
        ``"emu-"`` followed by 10 hex digits, e.g. ``"emu-3f2a9c01d4"``.
    """
    canon = dict(to_jsonable(dict(emulator_section), "emulator"))
    canon["seed"] = int(seed)
    text = json.dumps(canon, sort_keys=True, separators=(",", ":"))
    return "emu-" + hashlib.sha256(text.encode()).hexdigest()[:10]


def fpga_bench_id(serial: str) -> str:
    """Bench id of a real bench: the FPGA's serial number, made safe for a file name.

    Characters outside ``[A-Za-z0-9._-]`` become ``_``.

    Raises
    ------
    InputError
        If the serial number is empty.
    """
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", str(serial).strip())[:64].lstrip("._-")
    if not safe:
        raise InputError(f"FPGA serial number {serial!r} is empty; cannot name the bench state",
                         hint="check the FPGA link (the serial number comes from the board)")
    return safe


def check_bench_id(bench_id: str) -> str:
    """Return ``bench_id`` if it is usable as a file name, else raise :class:`InputError`."""
    if not isinstance(bench_id, str) or not _BENCH_ID_RE.match(bench_id):
        raise InputError(
            f"bench id {bench_id!r} is not usable as a state file name",
            hint="use 1-64 characters from A-Z a-z 0-9 . _ - (see fpga_bench_id / "
            "emulated_bench_id)",
        )
    return bench_id


def check_role(role: str) -> str:
    """Return ``role`` if it is a valid role name (``[A-Za-z_][A-Za-z0-9_]*``), else ValueError."""
    if not isinstance(role, str) or not _ROLE_RE.match(role):
        raise ValueError(f"role {role!r} must match [A-Za-z_][A-Za-z0-9_]* (e.g. 'calibration')")
    return role


@contextlib.contextmanager
def _locked(lock_path: Path) -> Iterator[None]:
    """Hold an exclusive advisory lock on ``lock_path`` (no-op where fcntl is missing)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    # never through a symlink planted in the run directory (the lock file is never written,
    # but O_CREAT through a dangling link would create the link's target)
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing the descriptor releases the lock


class BenchState:
    """The current state of one bench, in ``<out_dir>/bench-state/<bench_id>.json``.

    Parameters
    ----------
    out_dir
        The run directory (``--out``, default ``./runs``).
    bench_id
        The FPGA serial number (:func:`fpga_bench_id`) or :func:`emulated_bench_id`.

    Raises
    ------
    InputError
        If ``bench_id`` cannot be a file name.
    """

    def __init__(self, out_dir: str | os.PathLike[str], bench_id: str) -> None:
        self.out_dir = Path(out_dir)
        self.bench_id = check_bench_id(bench_id)
        self.path = self.out_dir / STATE_DIR / f"{bench_id}.json"

    def __repr__(self) -> str:
        return f"BenchState({str(self.out_dir)!r}, {self.bench_id!r})"

    # -- reading ------------------------------------------------------------------------------
    def _load(self) -> dict[str, Any]:
        try:
            text = self.path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return {"schema": STATE_SCHEMA_VERSION, "bench_id": self.bench_id, "entries": {}}
        except OSError as exc:
            raise InputError(f"bench state {self.path}: cannot read it ({exc.strerror})",
                             hint="check the permissions of the --out directory") from None
        try:
            data = json.loads(text)
            if not isinstance(data, dict) or not isinstance(data.get("entries"), dict):
                raise ValueError("no 'entries' object")
        except ValueError as exc:
            raise InputError(
                f"bench state {self.path} is not valid ({exc})",
                hint="fix the JSON, or delete the file to forget this bench's state "
                "(the run files it named are unaffected)",
            ) from None
        return data

    def entries(self) -> dict[str, dict[str, Any]]:
        """All entries, role -> entry (each with ``source`` and ``time``)."""
        return {role: self._present(e) for role, e in self._load()["entries"].items()}

    def roles(self) -> list[str]:
        """The roles this bench has a current value for."""
        return sorted(self._load()["entries"])

    def get(self, role: str) -> dict[str, Any] | None:
        """The current entry for ``role``, or None if the bench has none.

        Returns
        -------
        dict or None
            The stored value's keys plus ``source`` (path of the run file that produced it;
            resolved relative to ``out_dir`` when the runs directory was moved), and ``time``
            (UTC ISO 8601 time it was set).
        """
        entry = self._load()["entries"].get(check_role(role))
        return None if entry is None else self._present(entry)

    def _present(self, entry: dict[str, Any]) -> dict[str, Any]:
        out = dict(entry)
        rel = entry.get("source_relative")
        if rel is not None and (self.out_dir / rel).exists():
            out["source"] = str(self.out_dir / rel)
        return out

    # -- writing ------------------------------------------------------------------------------
    def set(self, role: str, value: Mapping[str, Any], *, source: str | os.PathLike[str]
            ) -> dict[str, Any]:
        """Make ``value`` the bench's current ``role``, produced by run file ``source``.

        The file is rewritten atomically (temporary file in the same directory, fsync,
        ``os.replace``) under an advisory lock, so readers see either the old or the new state.

        Parameters
        ----------
        role
            E.g. ``"resonance"``, ``"calibration"``, ``"plant_model"``, ``"controller"``.
        value
            JSON-able mapping (numpy values allowed, see :func:`to_jsonable`); it may not use
            the keys ``source``, ``source_relative`` or ``time``.
        source
            The run file that produced the value.

        Returns
        -------
        dict
            The stored entry.
        """
        check_role(role)
        if not isinstance(value, Mapping):
            raise TypeError(f"bench state '{role}': value must be a mapping, got "
                            f"{type(value).__name__}")
        clash = [k for k in RESERVED_KEYS if k in value]
        if clash:
            raise ValueError(f"bench state '{role}': value may not use the reserved keys {clash}")
        src = Path(source).resolve()
        try:
            rel = os.path.relpath(src, self.out_dir.resolve())
        except ValueError:  # pragma: no cover - different drive on Windows
            rel = None
        entry = dict(to_jsonable(dict(value), f"bench state '{role}'"))
        entry.update(source=str(src), source_relative=rel, time=_utc_now())
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with _locked(self.path.parent / f".{self.bench_id}.lock"):
                data = self._load()
                data["schema"] = STATE_SCHEMA_VERSION
                data["bench_id"] = self.bench_id
                data["entries"][role] = entry
                self._write(data)
        except OSError as exc:
            if exc.errno in STORAGE_ERRNOS:
                raise StorageError(f"bench state {self.path}: cannot write it "
                                   f"({exc.strerror})", hint="free disk space") from None
            raise InputError(f"bench state {self.path}: cannot write it ({exc})",
                             hint="check that the --out directory is writable") from None
        return self._present(entry)

    def _write(self, data: dict[str, Any]) -> None:
        fd, tmp = tempfile.mkstemp(prefix=f".{self.bench_id}.", suffix=".tmp",
                                   dir=self.path.parent)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                json.dump(data, fh, indent=2, sort_keys=True, allow_nan=False)
                fh.write("\n")
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, self.path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise


def dirs_with(role: str, bench_id: str, near: str | os.PathLike[str],
              limit: int = 5) -> list[Path]:
    """Run directories around ``near`` whose bench state of ``bench_id`` has a ``role``
    entry: ``near`` itself, its parent, the working directory and their subdirectories
    (one level), for a message saying which ``--out`` has, say, a calibration."""
    near = Path(near)
    roots = [near, near.parent if str(near.parent) else Path("."), Path(".")]
    seen: list[Path] = []
    for root in roots:
        if not root.is_dir():
            continue
        try:
            candidates = [root, *sorted(p for p in root.iterdir() if p.is_dir())]
        except OSError:
            continue
        for d in candidates:
            state = d / STATE_DIR / f"{bench_id}.json"
            if len(seen) >= limit or not state.is_file():
                continue
            try:
                data = json.loads(state.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                continue
            if role in data.get("entries", {}) and d.resolve() not in {
                    s.resolve() for s in seen}:
                seen.append(d)
    return seen
