"""Files a user names (``--wire-log``, ``report -o``) and files a run file names.

A path that cannot be written is bad input (exit 2: a missing directory, ``/proc``, no
permission) or a storage fault (exit 3: a full disk, ``/dev/full``), reported with the option
that named it; never an internal error. A path a run file names is trusted only inside the
run's own directory (:func:`inside`): a run file is data, and data should not make labctl
read or write elsewhere. Standard library only.
"""

from __future__ import annotations

import datetime as _dt
import os
from pathlib import Path

from labctl.core.errors import STORAGE_ERRNOS, InputError, LabctlError, StorageError


def write_error(option: str, path: str | os.PathLike[str], exc: OSError) -> LabctlError:
    """The error to report when writing ``path`` (given as ``option``) raised ``exc``."""
    why = exc.strerror or str(exc)
    if exc.errno in STORAGE_ERRNOS:
        return StorageError(f"{option} {path}: cannot write it ({why})",
                            hint="free disk space, or give a file on another disk")
    return InputError(f"{option} {path}: cannot write it ({why})",
                      hint="give a file in an existing directory you can write")


def check_appendable(option: str, path: str | os.PathLike[str]) -> Path:
    """Make sure a log file can be appended to: open it and write one comment line.

    Parameters
    ----------
    option
        The option that named it (``--wire-log``), for the message.
    path
        The file; created if missing.

    Raises
    ------
    InputError
        It cannot be created or opened (missing directory, ``/proc``, permissions).
    StorageError
        The line cannot be written (a full disk, ``/dev/full``).
    """
    p = Path(path)
    if p.is_dir():
        raise InputError(f"{option} {p}: is a directory", hint="give a file name")
    stamp = _dt.datetime.now(_dt.timezone.utc).isoformat()
    try:
        with open(p, "a", encoding="utf-8") as fh:
            fh.write(f"# {stamp} labctl {option}\n")
            fh.flush()
    except OSError as exc:
        raise write_error(option, p, exc) from None
    return p


def write_text(option: str, path: str | os.PathLike[str], text: str, *,
               make_parents: bool = True) -> Path:
    """Write ``text`` (UTF-8) to ``path`` (its missing directories made first with
    ``make_parents``); a failure is reported naming ``option``.

    Raises
    ------
    InputError, StorageError
        See :func:`write_error`.
    """
    p = Path(path)
    try:
        if make_parents:
            p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise write_error(option, p, exc) from None
    return p


def inside(path: str | os.PathLike[str], directory: str | os.PathLike[str]) -> bool:
    """Whether ``path`` (symlinks resolved) lies inside ``directory`` (resolved)."""
    try:
        target = Path(path).resolve()
        root = Path(directory).resolve()
    except (OSError, RuntimeError):
        return False
    return target == root or root in target.parents
