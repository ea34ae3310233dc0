"""Options every command shares, with the exact names the conventions fix.

``--bench PATH``  TOML bench description (default ``./labctl.toml``, else the built-in
                  emulated bench).
``--out DIR``     where the run's HDF5 file goes (default ``./runs``).
``--json``        one JSON summary object on stdout, nothing else there.
"""

from __future__ import annotations

from pathlib import Path

import typer

BENCH_OPTION = typer.Option(
    None,
    "--bench",
    help="Bench description (TOML). Default: ./labctl.toml if present, else the built-in "
    "emulated bench.",
    show_default=False,
)
OUT_OPTION = typer.Option(
    Path("runs"), "--out", help="Directory for run files (one new HDF5 file per run)."
)
JSON_OPTION = typer.Option(
    False, "--json", help="Print one JSON summary on stdout; everything else goes to stderr."
)
FIGURE_FORMAT_OPTION = typer.Option(
    "png", "--figure-format", help="Figure file format: png, svg or pdf."
)


def parse_floats(text: str, option: str, count: int | None = None) -> list[float]:
    """Parse ``"1,0.8,0.6"`` for ``option``; InputError names the option on bad text."""
    import math

    from labctl.core.errors import InputError

    try:
        values = [float(v) for v in text.replace(" ", "").split(",") if v != ""]
    except ValueError:
        raise InputError(f"{option} {text!r}: expected comma-separated numbers",
                         hint=f"e.g. {option} 1,0.8,0.6") from None
    if not values or not all(math.isfinite(v) for v in values):
        raise InputError(f"{option} {text!r}: expected finite comma-separated numbers")
    if count is not None and len(values) != count:
        raise InputError(f"{option} {text!r}: expected {count} values, got {len(values)}")
    return values


def start_run(out: Path, procedure: str, params: dict, bench: dict, seed: int | None = None,
              links: dict | None = None, bench_id: str | None = None):  # -> store.Run
    """Create the run's HDF5 file under ``out`` and say where it is (stderr)."""
    import sys

    from labctl.cli.commands.guard import state
    from labctl.cli.console import err
    from labctl.core.store.writer import RunStore

    run = RunStore(out).create(procedure, params=params, bench=bench,
                               command_line=list(sys.argv), seed=seed, links=links,
                               bench_id=bench_id)
    if state.get("wire_log"):  # --wire-log: the frame log belongs with the run
        run.add_file(Path(state["wire_log"]), role="wire-log")
    err.print(f"run file: {run.path}")
    return run


def figure_stem(run, name: str) -> Path:
    """Figures sit next to the run file and share its name: ``<run>-<name>.<fmt>``."""
    return Path(run.path).with_name(f"{Path(run.path).stem}-{name}")


def progress_bar(total: int, label: str, *, done: int = 0, untimed_first: bool = False):
    """A rich progress bar on stderr with elapsed time and ETA, and the callback that steps it.

    Procedures call the callback with a short message after every measured point; with
    ``untimed_first`` the first message only sets the description (a preparation step, e.g.
    the spin-up before a sine dwell, which is not one of the ``total`` points).
    """
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from labctl.cli.console import err

    bar = Progress(TextColumn(f"[bold]{label}"), BarColumn(), MofNCompleteColumn(),
                   TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
                   TextColumn("{task.description}"), console=err, transient=True)
    task = bar.add_task("", total=total, completed=done)
    first = [untimed_first]

    def step(msg: str) -> None:
        if first[0]:
            first[0] = False
            bar.update(task, description=msg)
            return
        bar.update(task, advance=1, description=msg)

    return bar, step
