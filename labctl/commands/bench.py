"""``labctl bench ...``: bench description files (and, with the drivers, the devices)."""

from __future__ import annotations

from pathlib import Path

import typer

from labctl.commands.common import JSON_OPTION
from labctl.commands.guard import guarded

app = typer.Typer(no_args_is_help=True)


@app.command("check")
@guarded
def check(
    file: Path = typer.Argument(..., help="Bench description (TOML) to validate."),
    json_out: bool = JSON_OPTION,
) -> None:
    """Validate a bench file and explain every key: value, where it came from, unit, meaning."""
    from rich.table import Table

    from labctl.config import explain, load_bench_file
    from labctl.console import emit_json, err

    loaded = load_bench_file(file)
    rows = explain(loaded)
    kind = "emulated" if loaded.config.emulated else "real"
    summary = {
        "file": str(file),
        "valid": True,
        "kind": kind,
        "bench_id": loaded.emulator.bench_id if loaded.emulator else None,
        "keys": rows,
    }
    if json_out:
        emit_json(summary)
        return
    err.print(f"[green]{file}: valid[/green] ({kind} bench"
              + (f", bench id {summary['bench_id']}" if summary["bench_id"] else "") + ")")
    if loaded.emulator is not None:
        err.print("The \\[emulator] section is planted physics: it goes to the emulator only; "
                  "procedures never see it.")
    table = Table(show_lines=False)
    for col in ("key", "value", "from", "units", "meaning"):
        table.add_column(col, overflow="fold")
    for r in rows:
        table.add_row(r["key"], str(r["value"]), r["origin"], r["units"], r["meaning"])
    err.print(table)
