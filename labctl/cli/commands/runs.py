"""``labctl runs list [DIR]``, ``labctl runs show RUN``, ``labctl runs repair RUN``.

Top level imports only typer and the standard library (start-up time); h5py, numpy and rich
are imported inside the command bodies.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import typer

from labctl.cli.commands.common import JSON_OPTION
from labctl.cli.commands.guard import guarded

app = typer.Typer(no_args_is_help=True, help="List and inspect run files.")

_STYLE = {
    "success": "green",
    "aborted": "yellow",
    "failed": "red",
    "incomplete": "magenta",
    "running": "cyan",
    "unreadable": "red",
}


def _status(status: str, upper: bool = False) -> str:
    return f"[{_STYLE.get(status, 'white')}]{status.upper() if upper else status}[/]"


def _fmt_duration(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    if seconds < 60:
        return f"{seconds:.1f} s"
    minutes, sec = divmod(seconds, 60)
    if minutes < 60:
        return f"{int(minutes)} min {sec:.0f} s"
    hours, minutes = divmod(minutes, 60)
    return f"{int(hours)} h {int(minutes)} min"


def _fmt_time(t: Any) -> str:
    return t.strftime("%Y-%m-%d %H:%M:%S") if t is not None else "-"


def _fmt_value(value: Any, width: int = 70) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, str):
        text = value
    else:
        text = json.dumps(value, separators=(", ", ": "), default=str)
    return text if len(text) <= width else text[: width - 3] + "..."


def _flatten(mapping: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    rows: list[tuple[str, Any]] = []
    for key, value in mapping.items():
        if isinstance(value, dict) and value and not set(value) <= {"re", "im"}:
            rows.extend(_flatten(value, f"{prefix}{key}."))
        else:
            rows.append((f"{prefix}{key}", value))
    return rows


def _esc(value: Any, width: int = 70) -> str:
    """A data value as display text, with rich markup characters escaped."""
    from rich.markup import escape

    return escape(_fmt_value(value, width))


def _kv_table(title: str, rows: list[tuple[str, str]]) -> Any:
    """Two-column table; values are rich markup (escape data with :func:`_esc`)."""
    from rich.markup import escape
    from rich.table import Table

    table = Table(title=title, title_justify="left", show_header=False, box=None,
                  padding=(0, 1))
    table.add_column(style="bold", no_wrap=True)
    table.add_column(overflow="fold")
    for key, value in rows:
        table.add_row(escape(key), value)
    return table


def _list_entry(rec: Any) -> dict[str, Any]:
    return {
        "file": str(rec.path),
        "name": rec.path.name,
        "procedure": rec.procedure,
        "status": rec.status,
        "message": rec.message,
        "start_utc": rec.start_utc.isoformat() if rec.start_utc else None,
        "end_utc": rec.end_utc.isoformat() if rec.end_utc else None,
        "duration_s": rec.duration,
        "key_results": rec.key_values() if rec.status != "unreadable" else {},
        "seed": rec.seed,
        "bench_id": rec.bench_id,
    }


@app.command("list")
@guarded
def list_(
    directory: Path | None = typer.Argument(
        None, help="Run directory (default: ./runs).", show_default=False),
    json_out: bool = JSON_OPTION,
) -> None:
    """List the runs in DIR: procedure, start time, status, duration, key results."""
    from labctl.cli.console import emit_json, err
    from labctl.core.store.reader import list_runs

    if directory is None and not Path("runs").exists():
        records = []  # no run yet in the default place: an empty list, not an error
        shown = Path("runs")
    else:
        shown = directory or Path("runs")
        records = list_runs(shown)
    if json_out:
        emit_json({"dir": str(shown), "count": len(records),
                   "runs": [_list_entry(r) for r in records]})
        return
    if not records:
        err.print(f"no run files in {shown}")
        return
    _print_list(shown, records, err)
    counts: dict[str, int] = {}
    for rec in records:
        counts[rec.status] = counts.get(rec.status, 0) + 1
    err.print(f"{len(records)} run(s): " + ", ".join(f"{n} {s}" for s, n in counts.items()))


def _list_rows(records: list[Any]) -> list[tuple[list[str], str, list[str]]]:
    """Per run: the plain-text cells (file, procedure, start, status, duration), the status
    and the key results as whole ``name=value`` items (never cut: ``--json`` has them too)."""
    rows = []
    for rec in records:
        if rec.status == "unreadable":
            items = [str(rec.message)]
        else:
            items = [f"{k}={_fmt_value(v, 10**6)}" for k, v in rec.key_values().items()]
        cells = [rec.path.name, rec.procedure or "-", _fmt_time(rec.start_utc), rec.status,
                 _fmt_duration(rec.duration)]
        rows.append((cells, rec.status, items))
    return rows


def _pack(items: list[str], width: int) -> list[str]:
    """``items`` joined by ", " into lines of at most ``width`` characters, breaking only
    between items; an item longer than ``width`` gets a line of its own, whole."""
    lines: list[str] = []
    for i, item in enumerate(items):
        text = item + ("," if i < len(items) - 1 else "")
        if lines and len(lines[-1]) + 1 + len(text) <= width:
            lines[-1] += " " + text
        else:
            lines.append(text)
    return lines


def _print_list(shown: Path, records: list[Any], err: Any) -> None:
    """The run table on ``err``: one row per run where every row fits the console's width
    unbroken, else one block per run (file name line, then the details and key results
    wrapped between values), so no value is ever split or cut at any width, piped too."""
    from rich.markup import escape
    from rich.text import Text

    width = max(40, err.size.width)
    rows = _list_rows(records)
    heads = ["file", "procedure", "start (UTC)", "status", "duration", "key results"]
    lines = [[*cells, ", ".join(items)] for cells, _, items in rows]
    widths = [max(len(h), *(len(ln[i]) for ln in lines)) for i, h in enumerate(heads)]
    err.print(f"runs in {escape(str(shown))}", soft_wrap=True)

    def out(text: str, style: str = "") -> None:
        err.print(Text(text, style=style), soft_wrap=True)  # soft_wrap: rich never folds it

    if sum(widths) + 2 * (len(widths) - 1) <= width:
        def row(cells: list[str]) -> str:
            return "  ".join(c.rjust(w) if i == 4 else c.ljust(w)
                             for i, (c, w) in enumerate(zip(cells, widths, strict=True))).rstrip()

        out(row(heads), "bold")
        out("-" * min(width, sum(widths) + 2 * (len(widths) - 1)))
        for (_, status, _), ln in zip(rows, lines, strict=True):
            out(row(ln), _STYLE.get(status, "") if status != "success" else "")
        return
    for cells, status, items in rows:
        out(cells[0], "bold")
        details = "  ".join(cells[1:])
        out("  " + details, _STYLE.get(status, "") if status != "success" else "")
        if status == "unreadable":  # a sentence, wrapped between words (paths kept whole)
            import textwrap

            packed = textwrap.wrap(items[0], width - 4, break_long_words=False,
                                   break_on_hyphens=False)
        else:
            packed = _pack(items, width - 4)
        for line in packed:
            out("    " + line)


@app.command("show")
@guarded
def show(
    run: Path = typer.Argument(..., help="The run file (.h5).", show_default=False),
    json_out: bool = JSON_OPTION,
) -> None:
    """Show everything about one run: provenance, parameters, results, links, datasets."""
    from labctl.cli.console import emit_json, err
    from labctl.core.store.reader import open_run

    rec = open_run(run)
    if json_out:
        emit_json({**rec.summary(), "incomplete": rec.incomplete})
        return
    if rec.status in ("incomplete", "running", "failed", "aborted"):
        err.print(f"{_status(rec.status, upper=True)}: {_esc(rec.message, 300)}")
    err.print(_kv_table("run", _provenance(rec)))
    if rec.params:
        err.print(_kv_table("parameters", [
            (k, _esc(v) + (f" {_esc(rec.param_units[k])}" if rec.param_units.get(k)
                           not in (None, "1") else ""))
            for k, v in rec.params.items()]))
    for title, mapping in (("bench", rec.bench), ("results", rec.results)):
        if mapping:
            err.print(_kv_table(title, [(k, _esc(v)) for k, v in _flatten(mapping)]))
    if rec.provides:
        err.print(_kv_table("provides (usable as --<role> RUN)",
                            [(role, _esc(value)) for role, value in rec.provides.items()]))

    def where(p: Path) -> str:
        return _esc(str(p), 300) + ("" if p.exists() else " [red](missing)[/]")

    if rec.links:
        err.print(_kv_table("used runs", [(role, where(p)) for role, p in rec.links.items()]))
    if rec.files:
        err.print(_kv_table("files", [(f.role, where(f.path)) for f in rec.files]))
    if rec.nxdata:
        err.print(_data_table(rec))
    for note in rec.notes:
        err.print(f"[yellow]note:[/] {_esc(note, 500)}")


@app.command("repair")
@guarded
def repair(
    run: Path = typer.Argument(..., help="The run file (.h5).", show_default=False),
) -> None:
    """Make a run file that a failed write (a full disk) left truncated readable again."""
    from labctl.cli.console import err
    from labctl.core.store.repair import repair_run

    fix = repair_run(run)
    rec = fix.record
    points = {name: rec.points(name) for name in rec.groups()}
    if fix.repaired:
        cut = "".join(f"; '{k}' cut to {v} points (the failed write's point was not whole)"
                      for k, v in fix.cut.items())
        err.print(f"repaired {run}: extended from {fix.size_before} to {fix.size_after} "
                  f"bytes; status {_status(rec.status)}, points {points or 'none'}{cut}")
    else:
        err.print(f"{run} opens as it is (status {_status(rec.status)}); nothing to repair")


def _provenance(rec: Any) -> list[tuple[str, str]]:
    return [
        ("file", _esc(str(rec.path), 200)),
        ("procedure", _esc(rec.procedure or "-")),
        ("status", _status(rec.status) + (f" ({_esc(rec.message, 200)})" if rec.message else "")),
        ("start (UTC)", rec.start_utc.isoformat() if rec.start_utc else "-"),
        ("end (UTC)", rec.end_utc.isoformat() if rec.end_utc else "-"),
        ("duration", _fmt_duration(rec.duration)),
        ("bench time", "-" if rec.bench_time_s is None else _fmt_duration(rec.bench_time_s)),
        ("seed", "-" if rec.seed is None else str(rec.seed)),
        ("bench id", _esc(rec.bench_id or "-")),
        ("labctl", _esc(f"{rec.labctl_version} (run file schema {rec.schema_version}, "
                        f"h5py {rec.h5py_version}, HDF5 {rec.hdf5_version})", 200)),
        ("software", _esc(", ".join(f"{k} {v}" for k, v in rec.software.items()) or "-")),
        ("FPGA", _esc(" ".join(f"{k} {v}" for k, v in rec.fpga.items()) or "-", 200)),
        ("command line", _esc(" ".join(rec.command_line) or "-", 500)),
        ("default plot", _esc(rec.default or "-")),
    ]


def _data_table(rec: Any) -> Any:
    """The run's NXdata groups and streams with their datasets."""
    from rich.table import Table

    table = Table(title="data (NXdata groups)", title_justify="left")
    table.add_column("group / dataset", overflow="fold")
    table.add_column("role")
    table.add_column("shape", no_wrap=True)
    table.add_column("dtype")
    table.add_column("units")
    table.add_column("points", justify="right")
    for g in rec.nxdata.values():
        kind = "stream" if g.stream else "NXdata"
        table.add_row(f"[bold]{_esc(g.name)}[/]", kind, "", "", "", str(g.points))
        for name, ds in g.columns.items():
            role = ("signal" if name == g.signal else "axis" if name in g.axes
                    else "auxiliary" if name in g.auxiliary else "")
            table.add_row(f"  {_esc(name)}", role, "x".join(map(str, ds.shape)) or "scalar",
                          ds.dtype, _esc(ds.units or "-"), "")
    return table
