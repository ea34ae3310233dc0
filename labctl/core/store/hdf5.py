"""How a run file encodes things, shared by the writer and the reader.

Fixed-length UTF-8 text, scalar attributes, SI units, object and run-file names, the
schema version, and the paths this process is writing. Standard library only at top
level (numpy and h5py are imported when used).
"""

from __future__ import annotations

import datetime as _dt
import re
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

#: Version of the file layout described in docs/runfile.md. Bump it (and document the change)
#: whenever a reader of the old layout would misread a new file.
#: 2: ``parameters/json`` holds ``{"name": {"value": ..., "units": ...}}`` (1: plain values).
SCHEMA_VERSION = 2

#: Name suffix -> SI units of a parameter the procedure names by its unit (``span_hz``).
_SUFFIX_UNITS = (
    ("_rad_s", "rad/s"), ("_nms2", "N m s^2"), ("_nms", "N m s"), ("_nm", "N m"),
    ("_hz", "Hz"), ("_rad", "rad"), ("_s", "s"), ("_m", "m"), ("_v", "V"), ("_a", "A"),
    ("_kg", "kg"), ("_pa", "Pa"), ("_n", "N"),
)

_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]{0,63}$")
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
LIVE_PATHS: set[str] = set()


def h5py_module() -> Any:
    import h5py

    return h5py


def iso_time(t: _dt.datetime) -> str:
    return t.isoformat(timespec="microseconds")


def file_stamp(t: _dt.datetime) -> str:
    return t.strftime("%Y%m%dT%H%M%S") + f".{t.microsecond // 1000:03d}Z"


def stamp_time(name: str) -> _dt.datetime | None:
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
    return normal_units(units)


def normal_units(units: str) -> str:
    """The one spelling of a unit: ``"N m"``, never ``"N*m"`` (files of labctl 0.x wrote
    ``N*m``; readers pass what they read through this)."""
    return " ".join(units.replace("*", " ").split())


def units_from_name(name: str, value: Any) -> str | None:
    """SI units of a parameter from its name's unit suffix (``span_hz`` -> Hz); ``"1"``
    for another number, None for text, flags and other non-numbers."""
    if isinstance(value, bool) or value is None:
        return None
    numeric = isinstance(value, (int, float)) or (
        isinstance(value, (list, tuple)) and bool(value)
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value))
    if not numeric and not hasattr(value, "dtype"):
        return None
    low = name.lower()
    for suffix, units in _SUFFIX_UNITS:
        if low.endswith(suffix):
            return units
    return "1"


def is_param_entry(value: Any) -> bool:
    """True for a schema-2 parameter entry ``{"value": ..., "units": ...}``."""
    return isinstance(value, Mapping) and set(value) == {"value", "units"}


def param_entries(params: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """Parameters as stored (schema 2): every name -> ``{"value": v, "units": u}``; an entry
    already in that form is kept, a plain value gets the units its name says."""
    return {str(k): dict(v) if is_param_entry(v) else {"value": v,
                                                          "units": units_from_name(str(k), v)}
            for k, v in params.items()}


def split_params(stored: Mapping[str, Any], schema: int | None
                 ) -> tuple[dict[str, Any], dict[str, str | None]]:
    """``(values, units)`` of a file's ``parameters``: schema 2 entries are unwrapped;
    schema 1 (plain values, no units) reads as it is, with no units."""
    if schema is None or schema < 2:
        return dict(stored), {}
    values: dict[str, Any] = {}
    units: dict[str, str | None] = {}
    for k, v in stored.items():
        if is_param_entry(v):
            values[k] = v["value"]
            units[k] = None if v["units"] is None else normal_units(str(v["units"]))
        else:  # not written by labctl's writer: kept as it is
            values[k] = v
    return values, units


def check_name(name: str, what: str) -> str:
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ValueError(f"{what} {name!r} must match [A-Za-z_][A-Za-z0-9_]* (max 64 chars)")
    return name


# Text is stored as *fixed-length* UTF-8 strings, never variable-length ones: variable-length
# strings live in a shared "global heap" block that every flush rewrites, and the kill tests
# showed a kill during that rewrite leaves the newest strings dangling (~5% of kills while
# results were being rewritten). Fixed-length text sits inside its own object. h5py returns
# it as bytes: decode with .decode() / Dataset.asstr() (docs/runfile.md).
def fixed_text(items: str | Sequence[str]) -> Any:
    import numpy as np

    encoded: bytes | list[bytes]
    if isinstance(items, str):
        encoded = items.encode("utf-8")
        longest = len(encoded)
    else:
        encoded = [s.encode("utf-8") for s in items]
        longest = max([len(b) for b in encoded] or [1])
    return np.array(encoded, dtype=h5py_module().string_dtype("utf-8", max(longest, 1)))


def str_array(items: Sequence[str]) -> Any:
    return fixed_text(list(items))


def set_attr(obj: Any, key: str, value: Any) -> None:
    """Set attribute ``key``; text (or a list of text) is stored as fixed-length UTF-8."""
    obj.attrs.create(key, fixed_text(value) if isinstance(value, str) else value)


def delete(group: Any, name: str) -> None:
    """Delete ``group[name]`` (if there) and flush at once.

    HDF5 reuses freed file space for the next raw data it writes, and raw data goes to disk
    immediately while metadata waits for the next flush: without this flush a kill right after
    re-creating an object leaves the on-disk (old) metadata pointing at overwritten bytes (the
    kill tests caught this as garbled results JSON in ~2% of kills).
    """
    if group.get(name, getlink=True) is not None:  # `in` would follow (broken) external links
        del group[name]
        group.file.flush()


def text_dataset(group: Any, name: str, text: str) -> Any:
    delete(group, name)
    return group.create_dataset(name, data=fixed_text(text))


def scalar_attr(value: Any) -> Any | None:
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


def flat_scalars(mapping: Mapping[str, Any], prefix: str = "", depth: int = 3
                  ) -> Iterator[tuple[str, Any]]:
    """(dotted key, attribute value) for the scalar leaves of nested mappings."""
    for key, value in mapping.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            if depth > 1:
                yield from flat_scalars(value, name + ".", depth - 1)
            continue
        attr = scalar_attr(value)
        # long text stays in the JSON only: attributes live in the object header (64 KiB);
        # HDF5 names and strings are C strings, so NUL-bearing ones stay in the JSON too
        if attr is not None and "/" not in name and "\x00" not in name and not (
                isinstance(attr, str) and (len(attr) > 1024 or "\x00" in attr)):
            yield name, attr


def py_value(value: Any) -> Any:
    """HDF5 attribute value -> plain Python."""
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    if hasattr(value, "tolist"):
        value = value.tolist()
        if isinstance(value, list):
            return [py_value(v) for v in value]
    return value
