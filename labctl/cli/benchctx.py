"""How a command gets its bench: start the emulator for an emulated bench, then the drivers.

This is the only place (with ``labctl emulate``) where the CLI layer touches ``sim``: for an
emulated bench it starts the emulator on a pseudo-terminal and hands its URL to the
:class:`drivers.bench.SerialBench` exactly as a real port, so a procedure runs through the
same driver path on both. It is also where the bench's current calibration is looked up in
the run store's bench state and handed to the drivers (which never read the store). ``sim``,
the drivers and numpy are imported inside the functions, so importing this module is cheap.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover
    from drivers import SerialBench
    from labctl.core.config import LoadedBench

_FROM_CLI: Any = object()


def wire_log_option() -> Path | None:
    """The global ``--wire-log PATH`` of the command line (None if not given)."""
    from labctl.cli.commands.guard import state

    value = state.get("wire_log")
    return Path(value) if value else None


@contextlib.contextmanager
def emulated_or_real(loaded: LoadedBench, *, quiet: bool = False
                     ) -> Iterator[tuple[str, str | None, Any]]:
    """Yield ``(fpga_url, amplifiers_url, emulator_handle_or_None)`` for a bench.

    For an emulated bench the emulator is started on a pty (and said so on stderr) and
    stopped afterwards; for a real bench the URLs are the ``[ports]`` of its TOML.
    """
    if loaded.emulator is None:
        ports = loaded.config.ports
        yield ports["fpga"], ports.get("amplifiers"), None
        return
    from labctl.cli.console import err
    from sim.emulator import start_emulator

    handle = start_emulator(loaded.emulator, loaded.config.stator, port="pty")
    try:
        if not quiet:
            err.print(f"[cyan]emulated bench[/cyan] ({loaded.config.source}): emulator on "
                      f"{handle.url}, bench id {handle.serial_number}; no hardware is driven")
        yield handle.url, None, handle
    finally:
        handle.stop()


def current_calibration(bench: SerialBench, out: Path | None) -> dict[str, Any] | None:
    """The open bench's current calibration from the bench state of run directory ``out``
    (keyed by the bench id the FPGA reported), or None with a note in ``bench.notes``."""
    from labctl.core.benchstate import BenchState

    if out is None:
        bench.notes.append("no run directory given: no calibration loaded")
        return None
    state = BenchState(out, bench.bench_id)
    entry = state.get("calibration")
    if entry is None:
        bench.notes.append(f"bench {bench.bench_id} has no calibration in {state.path}: "
                           "no control path loaded")
    return entry


@contextlib.contextmanager
def open_bench(loaded: LoadedBench, *, out: Path | None, wire_log: Path | None = _FROM_CLI,
               read_only: bool = False, **bench_options: Any
               ) -> Iterator[tuple[SerialBench, dict[str, Any]]]:
    """Open the bench a command runs on, as a context manager yielding ``(bench, info)``.

    Parameters
    ----------
    loaded : LoadedBench
        From :func:`labctl.core.config.resolve_bench`.
    out : Path or None
        The run directory: the bench's current calibration is read from its bench state
        and loaded into the FPGA.
    wire_log : Path or None
        Frame log file; default: the global ``--wire-log`` option.
    read_only : bool
        Only identify and read the devices (``labctl bench info``): the calibration is
        looked up but not loaded, and nothing is switched on leaving.
    **bench_options
        Passed to :class:`drivers.SerialBench` (timeout, retries, watchdog_s, ...).

    Yields
    ------
    (SerialBench, dict)
        The open bench, and how it was opened: ``emulated``, ``ports``, ``bench_id``,
        ``calibration`` (the loaded one's source run file or None), ``calibration_entry``
        (the bench state's entry, loaded or not, or None), ``notes``.

    On leaving (also by an exception or Ctrl-C) the bench ramps its outputs to zero and
    disables the amplifiers (not when read-only), then the emulator (if any) stops.
    """
    from drivers import SerialBench
    from labctl.core.config import check_against_device
    from labctl.core.paths import check_appendable

    if wire_log is _FROM_CLI:
        wire_log = wire_log_option()
        if wire_log is not None:  # refused here with the option's name, not mid-frame
            check_appendable("--wire-log", wire_log)
    with emulated_or_real(loaded) as (fpga_url, amp_url, handle):
        bench = SerialBench(loaded.config, fpga_url=fpga_url, amplifiers_url=amp_url,
                            read_only=read_only, wire_log=wire_log, **bench_options)
        with bench:
            check_against_device(loaded, bench.fpga.n_channels)
            entry = current_calibration(bench, out)
            if entry is not None and not read_only:
                bench.load_calibration(entry)
            info = {
                "emulated": handle is not None,
                "ports": {"fpga": fpga_url, "amplifiers": amp_url or fpga_url},
                "bench_id": bench.bench_id,
                "calibration": (bench.calibration or {}).get("source"),
                "calibration_entry": entry,
                "notes": list(bench.notes),
            }
            yield bench, info
