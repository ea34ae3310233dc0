"""The one-line declarations the device drivers are built from, and their base class.

The declarations (:func:`control`, :func:`measurement`, :func:`action`) make a driver one line
per command, PyMeasure style: a *control* is a property written with one command and read
back from the ``status`` reply, with an optional validator; a *measurement* is a query that
returns a typed record (:func:`record`); an *action* sends a command with fixed fields. The
wire protocol's own ranges (``drivers.protocol``) are always checked too; the bench's safety
limits (:mod:`drivers.limits`) by the drivers' methods.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import fields
from typing import Any

import numpy as np

import drivers.protocol as P
from drivers.limits import Limits
from labctl.core.errors import InputError

# --------------------------------------------------------------------------- records

def record(cls: type, msg: P.Message, **extra: Any) -> Any:
    """Build dataclass ``cls`` from a reply's fields (names that match), plus ``extra``.

    A field ``clock_s`` of ``cls`` receives the device clock of the reply, in seconds.
    """
    names = {f.name for f in fields(cls)}
    vals = {k: v for k, v in msg.fields.items() if k in names}
    if "clock_s" in names:
        vals["clock_s"] = msg.clock_s
    vals.update(extra)
    return cls(**vals)


# --------------------------------------------------------------------------- declarations

Validator = Callable[[Any, Any], None]   # (driver, value) -> None or raise InputError

#: Commands that only read or make the bench safer: always allowed, also after a trip.
SAFE_COMMANDS = frozenset({"identify", "status", "abort", "get_position", "amp_status",
                           "set_watchdog"})


def is_safe(cmd: str, fields_: Mapping[str, Any]) -> bool:
    """True for a command that cannot start anything (reads, abort, switching off)."""
    if cmd in SAFE_COMMANDS:
        return True
    return cmd in ("output_enable", "amp_enable") and not fields_.get("enable", True)


class Device:
    """Base of the drivers: one protocol link, a name for messages, the bench limits.

    Parameters
    ----------
    transport : drivers.transport.Transport
        The open link (several drivers may share one).
    limits : Limits
        The bench's safety limits.
    name : str
        What to call the device in messages (``"FPGA"``, ``"amplifier rack"``).
    """

    def __init__(self, transport: Any, *, limits: Limits | None = None,
                 name: str = "device") -> None:
        self.transport = transport
        self.limits = limits or Limits()
        self.name = name
        self._last: dict[str, Any] = {}
        #: ``guard(cmd, fields)`` runs before every request that is not a safe one (the
        #: Bench refuses further work there once it has tripped).
        self.guard: Callable[[str, Mapping[str, Any]], None] | None = None

    @property
    def port(self) -> str:
        return getattr(self.transport, "url", "?")

    def _check_guard(self, cmd: str, fields_: Mapping[str, Any]) -> None:
        if self.guard is not None and not is_safe(cmd, fields_):
            self.guard(cmd, fields_)

    def _request(self, cmd: str, **fields_: Any) -> P.Message:
        self._check_guard(cmd, fields_)
        return self.transport.request(cmd, **fields_)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.port!r})"


class control:  # noqa: N801 - used like a keyword in class bodies, PyMeasure style
    """A device setting: ``obj.x = v`` sends ``command(field=v)``; ``obj.x`` reads it back.

    Parameters
    ----------
    command, field : str
        The protocol command that sets it and its request field.
    readback : str or None
        Field of the ``status`` reply that reports it (None: the last value set).
    doc : str
        Meaning and unit.
    validator : callable, optional
        ``validator(driver, value)``, raising InputError for a value the bench refuses
        (the protocol's own range is checked anyway).
    """

    def __init__(self, command: str, field: str, *, readback: str | None = None,
                 doc: str = "", validator: Validator | None = None) -> None:
        self.command, self.field, self.readback = command, field, readback
        self.validator = validator
        self.__doc__ = doc

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, obj: Any, owner: type | None = None) -> Any:
        if obj is None:
            return self
        if self.readback is None:
            return obj._last.get(self.name)
        return obj._request("status")[self.readback]

    def __set__(self, obj: Device, value: Any) -> None:
        if self.validator is not None:
            self.validator(obj, value)
        obj._request(self.command, **{self.field: value})
        obj._last[self.name] = value


def measurement(command: str, cls: type | None = None, doc: str = "") -> Callable[..., Any]:
    """A query method: sends ``command`` (no fields) and returns ``cls`` built from the reply
    (:func:`record`), or the reply itself if ``cls`` is None."""

    def method(self: Device) -> Any:
        msg = self._request(command)
        return msg if cls is None else record(cls, msg)

    method.__name__ = command
    method.__doc__ = doc or P.command(command).doc
    return method


def action(command: str, doc: str = "", **fixed: Any) -> Callable[..., Any]:
    """A method that sends ``command`` with the ``fixed`` fields and returns the reply."""

    def method(self: Device) -> P.Message:
        return self._request(command, **fixed)

    method.__name__ = command
    method.__doc__ = doc or P.command(command).doc
    return method


def as_pairs(values: Sequence[Any] | np.ndarray, n: int, what: str) -> np.ndarray:
    """``values`` as a float array of length ``n`` (one per channel); InputError otherwise."""
    a = np.asarray(values, dtype=float).reshape(-1)
    if a.size != n:
        raise InputError(f"{what}: expected {n} values (one per channel), got {a.size}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{what}: values must be finite")
    return a
