"""The ``labctl`` command line: one Typer app, one sub-module per command group.

Start-up must stay fast (``labctl --help`` well under 0.5 s), so this module and the
command modules import only the standard library, typer and rich at top level; numpy,
scipy, h5py and matplotlib are imported inside the command bodies that need them.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import typer

from labctl import __version__
from labctl.cli.commands.guard import state as _state

#: The whole app (every command), built on first use: ``from labctl.cli.app import app``.
app: typer.Typer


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


def _rich_utils_lazily() -> ModuleType:
    """``typer.rich_utils``, loaded on its first use (help, errors): its import (rich's
    markdown and more) cost ~0.1-0.2 s of every command, which uses neither."""
    name = "typer.rich_utils"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.find_spec(name)
    assert spec is not None and spec.loader is not None
    spec.loader = importlib.util.LazyLoader(spec.loader)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    typer.rich_utils = module   # type: ignore[attr-defined]  # `from . import rich_utils`
    return module


# typer looks this hook up when it reports a usage error (typer.core._main); set on the lazy
# module, it outlives the module's load (importlib.util.LazyLoader keeps what was set)
_rich_utils_lazily().rich_format_error = _usage_error


def _version(value: bool) -> None:
    if value:
        typer.echo(f"labctl {__version__}")
        raise typer.Exit()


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


#: Each command (top-level name) and the module that registers it, in the order of a bench
#: session (the order of ``labctl --help``); groups are added as sub-apps.
COMMANDS = {"map": "model", "path": "model", "resonance": "calibrate",
            "calibrate": "calibrate", "sweep": "sweep", "tf": "tf", "tune": "tune",
            "step-test": "control", "move": "control", "scan": "scan", "emulate": "emulate",
            "report": "report", "runs": "runs", "bench": "bench", "sim": "sim"}
_GROUPS = {"runs": "List and inspect run files.",
           "bench": "Bench description files and devices.",
           "sim": "Squeeze-film simulator: lift and torque (Eqs. 19-21)."}


def build(modules: list[str] | None = None) -> typer.Typer:
    """The labctl app with the commands of ``modules`` (all if None)."""
    import importlib

    root = typer.Typer(
        name="labctl",
        help="Lab instrument and calibration tool for a contactless rotary ultrasonic motor.",
        no_args_is_help=True,
        add_completion=False,
        pretty_exceptions_enable=False,
        context_settings={"help_option_names": ["-h", "--help"]},
    )
    root.callback()(_root)
    for name in dict.fromkeys(COMMANDS.values()):
        if modules is not None and name not in modules:
            continue
        module = importlib.import_module(f"labctl.cli.commands.{name}")
        if name in _GROUPS:
            root.add_typer(module.app, name=name, help=_GROUPS[name])
        else:
            module.register(root)
    return root


def __getattr__(name: str) -> Any:
    if name == "app":
        globals()["app"] = whole = build()
        return whole
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def command_of(argv: list[str]) -> str | None:
    """The top-level command ``argv`` runs (after the root options), or None (help,
    version, no command, an unknown word: the whole app answers those)."""
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg == "--wire-log":
            i += 2
        elif arg == "--debug" or arg.startswith("--wire-log="):
            i += 1
        elif arg.startswith("-"):
            return None
        else:
            return arg if arg in COMMANDS else None
    return None


def main() -> None:
    """Console-script entry point: only the module of the command run is imported (the
    others' options cost ~0.1 s of every command)."""
    command = command_of(sys.argv[1:])
    build([COMMANDS[command]] if command else None)(prog_name="labctl")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
