"""Compare the layout of the run files in two directories, procedure by procedure.

Usage::

    python -m tests.helpers.runfile_layout BEFORE_DIR AFTER_DIR

The run files of each directory are matched by procedure name (the newest run of a procedure
when a directory holds several). For each pair it compares every group, dataset and link
(hard links followed, external and soft links listed, not followed): kind, shape, dtype, the
``units`` attribute and the attribute keys. What changes from run to run is masked: attribute
values other than ``units`` (times, ids, paths, versions, results) are not compared, nor the
length of fixed-length text (it is the length of that text). A stream's first dimension (its
point count, ``labctl_stream`` groups) may depend on timing: a difference there is printed as
a note when the rank and the trailing dimensions agree, never as a difference.

Prints the differences and exits 1 if there are any, else 0 (2 for a bad argument).
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class Node:
    """One object of a run file, as far as its layout goes."""

    kind: str  # "group", "dataset", "external link", "soft link"
    shape: tuple[int, ...] | None = None
    dtype: str | None = None
    units: str | None = None
    attrs: tuple[str, ...] = ()
    in_stream: bool = False  # a column of a labctl stream (first axis = points so far)


def _text(value: Any) -> str:
    return value.decode("utf-8", errors="replace") if isinstance(value, bytes) else str(value)


def _dtype(dt: Any) -> str:
    import h5py

    info = h5py.check_string_dtype(dt)
    if info is not None:  # fixed-length text: its length is the text's, masked
        return f"string ({info.encoding}, {'variable' if info.length is None else 'fixed'})"
    return str(dt)


def _walk(group: Any, in_stream: bool = False) -> Iterator[tuple[str, Node]]:
    import h5py

    yield group.name, Node("group", attrs=tuple(sorted(group.attrs)))
    stream = bool(group.attrs.get("labctl_stream", 0))
    for key in group:
        link = group.get(key, getlink=True)
        path = f"{group.name.rstrip('/')}/{key}"
        if isinstance(link, h5py.ExternalLink):
            yield path, Node("external link")
        elif isinstance(link, h5py.SoftLink):
            yield path, Node("soft link")
        else:
            obj = group[key]
            if isinstance(obj, h5py.Group):
                yield from _walk(obj, stream)
            else:
                units = obj.attrs.get("units")
                yield path, Node("dataset", tuple(obj.shape), _dtype(obj.dtype),
                                 None if units is None else _text(units),
                                 tuple(sorted(obj.attrs)), stream)


def layout(path: Path) -> dict[str, Node]:
    """HDF5 path -> :class:`Node` for everything in run file ``path``."""
    import h5py

    with h5py.File(path, "r", locking=False) as f:
        return dict(_walk(f))


def procedure_of(path: Path) -> str:
    import h5py

    with h5py.File(path, "r", locking=False) as f:
        return _text(f["entry"].attrs.get("procedure", path.stem))


def runs_by_procedure(directory: Path) -> tuple[dict[str, Path], list[str]]:
    """Procedure -> its newest run file in ``directory``; notes on the runs left out."""
    found: dict[str, list[Path]] = {}
    for path in sorted(directory.glob("*.h5")):  # names start with the UTC start time
        found.setdefault(procedure_of(path), []).append(path)
    notes = [f"{directory}: {len(paths)} '{proc}' runs, comparing the newest ({paths[-1].name})"
             for proc, paths in found.items() if len(paths) > 1]
    return {proc: paths[-1] for proc, paths in found.items()}, notes


def _shape(a: Node, b: Node) -> tuple[str | None, str | None]:
    """(difference, note) between the shapes of two datasets."""
    if a.shape == b.shape or a.shape is None or b.shape is None:
        return None, None
    if (a.in_stream and b.in_stream and len(a.shape) == len(b.shape) and a.shape
            and a.shape[1:] == b.shape[1:]):
        return None, f"stream length {a.shape[0]} -> {b.shape[0]} (timing-dependent; rank " \
                     f"and trailing dims {a.shape[1:]} agree)"
    return f"shape {a.shape} -> {b.shape}", None


def compare(before: dict[str, Node], after: dict[str, Node]) -> tuple[list[str], list[str]]:
    """(differences, notes) between two layouts, one line each."""
    diffs: list[str] = []
    notes: list[str] = []
    for path in sorted(set(before) | set(after)):
        a, b = before.get(path), after.get(path)
        if a is None or b is None:
            node = a or b
            assert node is not None
            side = "before" if b is None else "after"
            diffs.append(f"{path}: only {side} ({node.kind})")
            continue
        if a.kind != b.kind:
            diffs.append(f"{path}: {a.kind} -> {b.kind}")
            continue
        if a.dtype != b.dtype:
            diffs.append(f"{path}: dtype {a.dtype} -> {b.dtype}")
        if a.units != b.units:
            diffs.append(f"{path}: units {a.units!r} -> {b.units!r}")
        gone, new = sorted(set(a.attrs) - set(b.attrs)), sorted(set(b.attrs) - set(a.attrs))
        if gone:
            diffs.append(f"{path}: attributes only before: {', '.join(gone)}")
        if new:
            diffs.append(f"{path}: attributes only after: {', '.join(new)}")
        diff, note = _shape(a, b)
        if diff:
            diffs.append(f"{path}: {diff}")
        if note:
            notes.append(f"{path}: {note}")
    return diffs, notes


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2 or not all(Path(a).is_dir() for a in args):
        print(__doc__.split("\n\n")[1].strip(), file=sys.stderr)
        print("error: give two run directories", file=sys.stderr)
        return 2
    before_dir, after_dir = Path(args[0]), Path(args[1])
    before, notes_b = runs_by_procedure(before_dir)
    after, notes_a = runs_by_procedure(after_dir)
    for note in notes_b + notes_a:
        print(f"note: {note}")
    different = False
    for proc in sorted(set(before) | set(after)):
        if proc not in after or proc not in before:
            side = "before" if proc not in after else "after"
            print(f"{proc}: DIFFERENT: a run only {side}")
            different = True
            continue
        diffs, notes = compare(layout(before[proc]), layout(after[proc]))
        head = f"{proc}: {before[proc].name} vs {after[proc].name}:"
        print(f"{head} {'DIFFERENT' if diffs else 'same layout'}")
        for line in diffs:
            print(f"  difference: {line}")
        for line in notes:
            print(f"  note: {line}")
        different = different or bool(diffs)
    return 1 if different else 0


if __name__ == "__main__":
    sys.exit(main())
