"""Where a procedure writes what it measures: the :class:`RunSink` protocol.

Procedures take a ``run: RunSink`` rather than the run store's
:class:`~labctl.core.store.writer.Run`,
so a test (or another store) can hand them anything with these members. The store's ``Run``
and ``Stream`` satisfy them structurally.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol, overload

if TYPE_CHECKING:  # pragma: no cover
    import os

    from labctl.core.benchstate import BenchState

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
               axes: Sequence[str] = (), default: bool = False,
               attrs: Mapping[str, Any] | None = None) -> RunStream:
        """Start a table ``name`` (:data:`Columns`); ``signal`` is the column viewers plot
        against ``axes``; ``default`` makes it the run's default plot; ``attrs`` are extra
        scalar attributes of the table."""

    def write_nxdata(self, name: str, signal: tuple[str, Any, str],
                     axes: Sequence[tuple[str, Any, str] | None] = (),
                     extra: Sequence[tuple[str, Any, str]] = (), *, default: bool = False,
                     attrs: Mapping[str, Any] | None = None, overwrite: bool = False) -> str:
        """Write a complete NXdata group ``name`` (signal, axes and extra datasets, SI units);
        returns its path in the file."""

    def set_results(self, results: Mapping[str, Any], *, key: Sequence[str] | None = None,
                    merge: bool = False) -> None:
        """Store (or ``merge`` into) the run's results; ``key`` names the headline ones."""

    def link(self, role: str, path: str | os.PathLike[str]) -> None:
        """Record that this run used run file ``path`` in ``role``."""

    def provide(self, role: str, value: Mapping[str, Any],
                state: BenchState | None = None) -> None:
        """Record a value this run produces for the bench (it becomes the bench's current
        ``role`` in ``state`` when the run succeeds)."""

    @overload
    def use(self, role: str, state: BenchState | None,
            override: str | os.PathLike[str] | None = None, *, required: Literal[True]
            ) -> dict[str, Any]: ...

    @overload
    def use(self, role: str, state: BenchState | None,
            override: str | os.PathLike[str] | None = None, *, required: bool = False
            ) -> dict[str, Any] | None: ...

    def use(self, role: str, state: BenchState | None,
            override: str | os.PathLike[str] | None = None, *, required: bool = False
            ) -> dict[str, Any] | None:
        """The value for ``role`` (run file ``override``, else the bench state), linked;
        with ``required`` there always is one (else the store raises InputError)."""
