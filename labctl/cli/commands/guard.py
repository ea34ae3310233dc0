"""The one wrapper every command body runs in: errors become a message and an exit code."""

from __future__ import annotations

import contextlib
import functools
import os
import signal
import threading
from collections.abc import Callable
from typing import Any, TypeVar

import typer

from labctl.core.errors import (
    EXIT_HARDWARE,
    EXIT_INTERRUPTED,
    EXIT_TERMINATED,
    STORAGE_ERRNOS,
    LabctlError,
    Terminated,
)

F = TypeVar("F", bound=Callable[..., Any])

state: dict[str, Any] = {"debug": bool(os.environ.get("LABCTL_DEBUG"))}


def guarded(func: F) -> F:
    """Run a command body, turning labctl errors into a message and an exit code.

    No traceback reaches the user unless ``--debug`` (or ``LABCTL_DEBUG=1``) is given.
    Ctrl-C exits 130, SIGTERM 143 (a run open then is closed ``aborted``), each with one
    line on stderr.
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
            with _sigterm_raises():
                return func(*args, **kwargs)
        except LabctlError as exc:
            if state["debug"]:
                err.print_exception()
            # messages name keys like [emulator.ring]: never let rich read them as markup
            err.print(f"[red]error:[/red] {escape(str(exc))}", highlight=False, soft_wrap=True)
            raise typer.Exit(exc.exit_code) from None
        except Terminated as exc:
            err.print(f"[yellow]terminated[/yellow] by signal "
                      f"{signal.Signals(exc.signum).name}: outputs off, completed points kept.")
            raise typer.Exit(EXIT_TERMINATED) from None
        except KeyboardInterrupt:
            err.print("[yellow]interrupted[/yellow]: outputs off, completed points kept.")
            raise typer.Exit(EXIT_INTERRUPTED) from None
        except SystemExit as exc:
            if exc.code == EXIT_TERMINATED:      # the Bench's own SIGTERM handler
                err.print("[yellow]terminated[/yellow] by signal SIGTERM: outputs off, "
                          "completed points kept.")
                raise typer.Exit(EXIT_TERMINATED) from None
            raise
        except (typer.Exit, typer.Abort):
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


def _raise_terminated(signum: int, frame: Any) -> None:
    raise Terminated(signum)


@contextlib.contextmanager
def _sigterm_raises() -> Any:
    """SIGTERM raises :class:`Terminated` in the main thread while a command runs (where
    nothing else handles it: the Bench and the run install their own)."""
    if threading.current_thread() is not threading.main_thread() \
            or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
        yield
        return
    signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
