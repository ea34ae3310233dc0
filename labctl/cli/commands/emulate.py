"""``labctl emulate``: serve the emulated bench on a pty or a local TCP port until Ctrl-C."""

from __future__ import annotations

from pathlib import Path

import typer

from labctl.cli.commands.common import BENCH_OPTION
from labctl.cli.commands.guard import guarded


def register(app: typer.Typer) -> None:
    """Add the ``emulate`` command to the labctl app."""
    app.command("emulate")(emulate)


@guarded
def emulate(
    bench: Path = BENCH_OPTION,
    port: str = typer.Option("pty", "--port", help="pty: a pseudo-terminal (prints its "
                             "/dev/pts path); tcp: 127.0.0.1 only (prints a socket:// URL)."),
    realtime: bool = typer.Option(False, "--realtime", help="Pace long operations to the wall "
                                  "clock (default: emulated time, as fast as possible)."),
    tcp_port: int = typer.Option(0, "--tcp-port", help="TCP port for --port tcp (0: any free "
                                 "port)."),
) -> None:
    """Serve the bench's emulator (the planted physics of its emulator section) until Ctrl-C.

    The port's URL is the one line on stdout; everything else goes to stderr. Give the URL
    to any command as the FPGA port of a bench file. Exit code 130 after Ctrl-C (SIGINT),
    143 after SIGTERM.
    """
    from labctl.core.config import resolve_bench
    from labctl.core.errors import InputError

    if port not in ("pty", "tcp"):
        raise InputError(f"--port {port!r}: expected pty or tcp",
                         hint="labctl emulate --port tcp")
    if not 0 <= tcp_port <= 65535:
        raise InputError(f"--tcp-port {tcp_port}: expected 0..65535")
    loaded = resolve_bench(bench)
    if loaded.emulator is None:
        raise InputError(f"{loaded.config.source} describes a real bench ([ports]); it has no "
                         "[emulator] section to emulate",
                         hint="give an emulated bench file, or leave --bench out for the "
                         "built-in one")
    from sim.emulator import start_emulator

    try:
        handle = start_emulator(loaded.emulator, loaded.config.stator, port=port,
                                realtime=realtime, tcp_port=tcp_port)
    except OSError as exc:
        raise InputError(f"cannot open the emulator's {port} port: {exc}",
                         hint="pick another --tcp-port, or leave it at 0") from None

    _serve(handle, loaded.config.source, realtime)


def _serve(handle, source: str, realtime: bool) -> None:
    """Print the URL, serve until Ctrl-C (exit 130), SIGTERM (143) or the port hangs up (3)."""
    import signal
    import sys
    import time

    from labctl.cli.console import err
    from labctl.core.errors import EXIT_INTERRUPTED, Terminated

    def _interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    def _terminate(signum: int, frame: object) -> None:
        raise Terminated(signum)

    # A server stops on Ctrl-C however it was started: a background job of a script
    # inherits SIGINT ignored, and Python then leaves it so.
    signal.signal(signal.SIGINT, _interrupt)
    signal.signal(signal.SIGTERM, _terminate)
    try:
        # a client may connect (and a signal come) as soon as the URL is out: the banner
        # is inside the try, so a signal during it still stops the server cleanly
        sys.stdout.write(handle.url + "\n")
        sys.stdout.flush()
        mode = "real time" if realtime else "emulated time (as fast as possible)"
        err.print(f"emulating {source} (bench id {handle.serial_number}) on "
                  f"{handle.url}, {mode}; Ctrl-C stops")
        while handle.running:
            time.sleep(0.1)
    except Terminated:
        handle.stop()
        err.print("emulator stopped")
        raise                      # guarded: one line, exit 143
    except KeyboardInterrupt:
        handle.stop()
        err.print("emulator stopped")
        raise typer.Exit(EXIT_INTERRUPTED) from None
    finally:
        handle.stop()
    err.print("[red]emulator stopped serving[/red] (its port hung up)")
    raise typer.Exit(3)
