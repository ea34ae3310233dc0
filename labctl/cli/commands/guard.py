"""The one wrapper every command body runs in: errors become a message and an exit code."""

from __future__ import annotations

import functools
import os
from collections.abc import Callable
from typing import Any, TypeVar

import typer

from labctl.core.errors import EXIT_HARDWARE, EXIT_INTERRUPTED, STORAGE_ERRNOS, LabctlError

F = TypeVar("F", bound=Callable[..., Any])

state: dict[str, Any] = {"debug": bool(os.environ.get("LABCTL_DEBUG"))}


def guarded(func: F) -> F:
    """Run a command body, turning labctl errors into a message and an exit code.

    No traceback reaches the user unless ``--debug`` (or ``LABCTL_DEBUG=1``) is given.
    """

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        from rich.markup import escape

        from labctl.cli.console import err

        # the command's resolved options, for the run file's parameters (start_run): the
        # outermost command's, kept for the call and restored after it
        before = state.get("options")
        if before is None:
            state["options"] = dict(kwargs)
        try:
            return func(*args, **kwargs)
        except LabctlError as exc:
            if state["debug"]:
                err.print_exception()
            # messages name keys like [emulator.ring]: never let rich read them as markup
            err.print(f"[red]error:[/red] {escape(str(exc))}", highlight=False, soft_wrap=True)
            raise typer.Exit(exc.exit_code) from None
        except KeyboardInterrupt:
            err.print("[yellow]interrupted[/yellow]: outputs off, completed points kept.")
            raise typer.Exit(EXIT_INTERRUPTED) from None
        except (typer.Exit, typer.Abort, SystemExit):
            raise
        except OSError as exc:
            if exc.errno not in STORAGE_ERRNOS:
                return _internal(exc)
            # a full disk anywhere (a figure, a table): a storage fault, not a bug
            where = f" {exc.filename}" if exc.filename else ""
            err.print(f"[red]error:[/red] cannot write{escape(where)}: "
                      f"{escape(exc.strerror or str(exc))}", highlight=False, soft_wrap=True)
            raise typer.Exit(EXIT_HARDWARE) from None
        except Exception as exc:
            return _internal(exc)
        finally:
            if before is None:
                state.pop("options", None)

    return wrapper  # type: ignore[return-value]


def _internal(exc: Exception) -> None:
    """An internal error: say so plainly, keep the trace on demand; exit 1."""
    from rich.markup import escape

    from labctl.cli.console import err

    if state["debug"]:
        err.print_exception()
    err.print(
        f"[red]internal error:[/red] {type(exc).__name__}: {escape(str(exc))}\n"
        "  This is a bug in labctl; run again with --debug for the traceback.",
        soft_wrap=True,
    )
    raise typer.Exit(1) from None
