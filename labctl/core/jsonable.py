"""Strict-JSON conversion of the values run files and bench-state files store.

Standard library only (numpy values are converted by duck typing), so any layer can use it
cheaply.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import math
import os
from collections.abc import Mapping
from typing import Any


def to_jsonable(obj: Any, where: str = "value") -> Any:
    """Convert ``obj`` into strict-JSON values (the form run files and state files store).

    Conventions (documented in docs/runfile.md): numpy scalars and arrays become Python numbers
    and nested lists; NaN and +-inf become ``null`` (strict JSON has no NaN; null means
    "undefined"); complex numbers become ``{"re": x, "im": y}``; paths, dates and dataclasses
    become strings / ISO 8601 strings / dicts; tuples and sets become lists.

    Parameters
    ----------
    obj
        The value to convert.
    where
        Where the value sits (for the error message), e.g. ``"results['minima']"``.

    Raises
    ------
    TypeError
        For a value with no JSON form (the message names ``where``).
    """
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, int):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, complex):
        return {"re": to_jsonable(obj.real), "im": to_jsonable(obj.imag)}
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v, f"{where}[{k!r}]") for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        items = sorted(obj, key=repr) if isinstance(obj, (set, frozenset)) else obj
        return [to_jsonable(v, f"{where}[{i}]") for i, v in enumerate(items)]
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, (_dt.datetime, _dt.date)):
        return obj.isoformat()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return to_jsonable(dataclasses.asdict(obj), where)
    if isinstance(obj, bytes):
        return obj.decode("utf-8", errors="replace")
    if hasattr(obj, "tolist") and hasattr(obj, "dtype"):  # numpy scalar or array
        if getattr(obj.dtype, "kind", "") == "V":
            raise TypeError(f"{where}: numpy dtype {obj.dtype} has no JSON form")
        return to_jsonable(obj.tolist(), where)
    raise TypeError(f"{where}: {type(obj).__name__} has no JSON form (value {obj!r:.80})")
