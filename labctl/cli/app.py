"""The ``labctl`` command line: one Typer app, one sub-module per command group.

Start-up must stay fast (``labctl --help`` well under 0.5 s), so this module and the
command modules import only the standard library, typer and rich at top level; numpy,
scipy, h5py and matplotlib are imported inside the command bodies that need them.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import typer
import typer.rich_utils

from labctl import __version__
from labctl.cli.commands.guard import state as _state

app = typer.Typer(
    name="labctl",
    help="Lab instrument and calibration tool for a contactless rotary ultrasonic motor.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _usage_error(exc: Any) -> None:
    """A usage error (unknown option, bad type, out of a declared range) in labctl's form.

    Typer draws these in a box with the usage line above; every other labctl error is one
    ``error:`` line and a ``hint:``, which scripts and users read alike, so these are too.
    """
    from rich.markup import escape

    from labctl.cli.console import err

    err.print(f"[red]error:[/red] {escape(exc.format_message())}", highlight=False,
              soft_wrap=True)
    ctx = getattr(exc, "ctx", None)
    if ctx is not None:
        err.print(f"  hint: `{escape(ctx.command_path)} -h` lists the options",
                  highlight=False, soft_wrap=True)


# typer looks this hook up when it reports a usage error (typer.core._main)
typer.rich_utils.rich_format_error = _usage_error


def _version(value: bool) -> None:
    if value:
        typer.echo(f"labctl {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    debug: bool = typer.Option(False, "--debug", help="Show tracebacks of errors."),
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version."
    ),
    wire_log: Path | None = typer.Option(
        None, "--wire-log", help="Append every frame exchanged with the bench's devices "
        "(time, direction, hex, decoded) to this file.", show_default=False,
    ),
) -> None:
    """Lab instrument and calibration tool for a contactless rotary ultrasonic motor."""
    if debug:
        _state["debug"] = True
    _state["wire_log"] = wire_log


def _register() -> None:
    from labctl.cli.commands import (
        bench,
        calibrate,
        control,
        emulate,
        model,
        report,
        runs,
        scan,
        sim,
        sweep,
        tf,
        tune,
    )

    # top-level commands in the order of a bench session
    model.register(app)
    calibrate.register(app)
    sweep.register(app)
    tf.register(app)
    tune.register(app)
    control.register(app)
    scan.register(app)
    emulate.register(app)
    report.register(app)
    app.add_typer(runs.app, name="runs", help="List and inspect run files.")
    app.add_typer(bench.app, name="bench", help="Bench description files and devices.")
    app.add_typer(sim.app, name="sim", help="Squeeze-film simulator: lift and torque "
                  "(Eqs. 19-21).")


_register()


def main() -> None:
    """Console-script entry point."""
    app(prog_name="labctl")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
