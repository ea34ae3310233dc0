"""Options every command shares, with the exact names the conventions fix.

``--bench PATH``  TOML bench description (default ``./labctl.toml``, else the built-in
                  emulated bench).
``--out DIR``     where the run's HDF5 file goes (default ``./runs``).
``--json``        one JSON summary object on stdout, nothing else there.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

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


def add_figures(run: Any, files: Iterable[Path]) -> list[Path]:
    """Record figure files in the run (a CSV is the data of a figure); returns them."""
    files = list(files)
    for f in files:
        run.add_file(f, role="figure" if f.suffix != ".csv" else "figure-data")
    return files


@dataclass
class Session:
    """A command's open bench and the run recording what is done on it."""

    loaded: Any   # labctl.core.config.LoadedBench
    bench: Any    # drivers.bench.SerialBench
    info: dict[str, Any]
    state: Any    # labctl.core.store.BenchState of this bench
    run: Any      # the open run

    def stem(self, name: str) -> Path:
        """Where the run's figure ``name`` goes (without the format's suffix)."""
        return figure_stem(self.run, name)

    def figures(self, files: Iterable[Path]) -> list[Path]:
        """Record figure files in the run; returns them."""
        return add_figures(self.run, files)


@contextlib.contextmanager
def bench_run(loaded: Any, out: Path, procedure: str,
              params: dict[str, Any] | Callable[[Any, Any], dict[str, Any]],
              **run_options: Any) -> Iterator[Session]:
    """Open the bench of ``loaded``, its bench state under ``out``, and a new run in it.

    Parameters
    ----------
    loaded : LoadedBench
        From :func:`labctl.core.config.resolve_bench`.
    out : Path
        The run directory (and the bench state's).
    procedure : str
        The run's procedure name.
    params : dict or callable
        The run's parameters, or a function of the open bench and its bench state returning
        them: what it refuses (raises) leaves no run file.
    **run_options
        ``seed``, ``links`` of :func:`start_run`.

    The run is closed (its status written) before the bench ramps down and closes.
    """
    from labctl.cli.benchctx import open_bench
    from labctl.core.benchstate import BenchState

    with open_bench(loaded, out=out) as (bench, info):
        state = BenchState(out, bench.bench_id)
        values = params(bench, state) if callable(params) else params
        run = start_run(out, procedure, values, loaded.config.describe(),
                        bench_id=bench.bench_id, **run_options)
        with run:
            yield Session(loaded, bench, info, state, run)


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
