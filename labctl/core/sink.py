"""Where a procedure writes what it measures: the :class:`RunSink` protocol.

Procedures take a ``run: RunSink`` rather than the run store's :class:`~labctl.core.store.Run`,
so a test (or another store) can hand them anything with these members. The store's ``Run``
and ``Stream`` satisfy them structurally.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

#: Columns of a stream: name -> SI units, or ``(units, dtype[, point_shape])``.
Columns = Mapping[str, "str | tuple[Any, ...]"]


class RunStream(Protocol):
    """An appendable table of measured points (one row per point, SI units per column)."""

    def append(self, **values: Any) -> int:
        """Append one point (every column as a keyword); returns the points now stored."""

    def append_many(self, values: Mapping[str, Any] | None = None, **kw: Any) -> int:
        """Append several points (column -> array over points); returns the points now
        stored."""


class RunSink(Protocol):
    """A run being written, as procedures use it."""

    @property
    def path(self) -> Path:
        """The run file (procedures name it as the source of what they produce)."""

    def stream(self, name: str, columns: Columns, *, signal: str | None = None,
               axes: Sequence[str] = (), attrs: Mapping[str, Any] | None = None
               ) -> RunStream:
        """Start a table ``name`` (:data:`Columns`); ``signal`` is the column viewers plot
        against ``axes``; ``attrs`` are extra scalar attributes of the table."""
