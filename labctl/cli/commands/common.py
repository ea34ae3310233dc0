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
TRACK_OPTION = typer.Option(
    None, "--track/--no-track", help="Hold the calibrated operating point while the ring's "
    "resonance drifts, with the FPGA's frequency tracker (default: on when the calibration "
    "has a tracking reference and the FPGA a tracker; docs/tracking.md).", show_default=False,
)


def resolve_track(requested: bool | None, bench: Any, cal: dict[str, Any] | None = None
                  ) -> bool:
    """``--track/--no-track`` on this bench: whether the run tracks; the reason it does
    not (a calibration without a reference, a firmware without a tracker) on stderr."""
    from labctl.cli.console import err
    from procedures.tracking import track_choice

    choice = track_choice(requested, bench.calibration if cal is None else cal, bench)
    if choice.note:
        err.print(f"[yellow]note[/yellow]: {choice.note}")
    return choice.on


#: A valid value of each comma-list option, for the hint of a bad one (an option not listed
#: gets ``count`` ones, or two numbers).
LIST_EXAMPLES = {
    "--gains": "1,0.8,0.6", "--phase-lags-deg": "0,5,-5", "--step-deg": "90,-45,-45",
    "--baseline": "2,0.5,1.5", "--freqs": "0.5,1,2,5", "--centre": "0,0", "--u": "-1,0,1",
    "--radii": "0.055,0.0625,0.07", "--phases": "1.333,0.667", "--line": "0.3,1.033,0.3,1.033",
}


def list_example(option: str, count: int | None = None) -> str:
    """A valid value of comma-list ``option`` (with ``count`` numbers if given)."""
    example = LIST_EXAMPLES.get(option)
    if example is None or (count is not None and example.count(",") + 1 != count):
        example = ",".join(["1"] * (count or 2))
    return example


def parse_floats(text: str, option: str, count: int | None = None) -> list[float]:
    """Parse ``"1,0.8,0.6"`` for ``option``; InputError names the option on bad text and
    hints a valid value of that option."""
    import math

    from labctl.core.errors import InputError

    hint = f"e.g. {option} {list_example(option, count)}"
    try:
        values = [float(v) for v in text.replace(" ", "").split(",") if v != ""]
    except ValueError:
        raise InputError(f"{option} {text!r}: expected comma-separated numbers",
                         hint=hint) from None
    if not values or not all(math.isfinite(v) for v in values):
        raise InputError(f"{option} {text!r}: expected finite comma-separated numbers",
                         hint=hint)
    if count is not None and len(values) != count:
        raise InputError(f"{option} {text!r}: expected {count} values, got {len(values)}",
                         hint=hint)
    return values


#: SI units of options whose name does not end in its unit (``span_hz``, ``hold_s`` do);
#: "deg" and "%" values are stored converted (rad, fraction) under ``<name>_rad`` /
#: ``<name>_fraction`` (see :func:`option_params`).
FILM_TABLE_OPTION = typer.Option(None, "--film-table", help="Lift/torque table of this "
                                 "stator for the levitation gap (`labctl sim table -o "
                                 "FILE`; default: the shipped one, default stator only).")

OPTION_UNITS = {
    "drive": "1", "kp": "1/rad", "ki": "1/(rad s)", "kd": "s/rad", "d_filter": "Hz",
    "rate": "Hz", "af": "m", "ab": "m", "amplitude": "m", "h0": "m", "h_min": "m",
    "h_max": "m", "h0_min": "m", "h0_max": "m", "r_in": "m", "r_out": "m", "freq": "Hz",
    "mu": "Pa s", "pa": "Pa", "mass": "kg", "fmin": "Hz", "fmax": "Hz", "freqs": "Hz",
    "crossover": "Hz", "pole_freq": "Hz", "phase_margin": "deg", "min_gain_margin": "dB",
    "window": "s", "drift_tol": "rad/s", "stop_speed": "rad/s", "timeout": "s",
    "radius_tol": "m", "plate_thickness": "m", "radii": "m", "centre": "m",
    "check_amplitude": "%", "max_overshoot": "%", "max_error": "1", "noise": "m",
    "drop_off_annulus": "m", "phases": "rad",
}


def _option_value(value: Any) -> Any:
    """An option's value as JSON: paths as text, a comma list of numbers as numbers."""
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, tuple):
        return [_option_value(v) for v in value]
    if isinstance(value, str) and "," in value and ";" not in value:
        try:
            return [float(v) for v in value.split(",")]
        except ValueError:
            return value
    return value


def option_params(options: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Every option of the command line, resolved (defaults included), as run parameters
    ``{"name": {"value": ..., "units": ...}}`` in SI units: degrees become radians,
    percentages fractions and micrometres metres, under a name saying so (``step_deg`` ->
    ``step_rad``, ``gap_um`` -> ``gap_m``)."""
    import math

    from labctl.core.store.hdf5 import units_from_name

    out: dict[str, dict[str, Any]] = {}
    for name, raw in options.items():
        value = _option_value(raw)
        if isinstance(value, str) and (name.endswith(("_deg", "_pct")) or name in OPTION_UNITS):
            try:  # one number given to a list option (--step-deg 90)
                value = float(value)
            except ValueError:
                pass
        if name.endswith("_um") and isinstance(value, (int, float)) \
                and not isinstance(value, bool):  # micrometres at the CLI, metres on disk
            out[name[:-3] + "_m"] = {"value": value * 1e-6, "units": "m"}
            continue
        if name.endswith("_um"):
            out[name[:-3] + "_m"] = {"value": value, "units": "m"}
            continue
        stem = name[:-4] if name.endswith(("_deg", "_pct")) else name
        units = ("deg" if name.endswith("_deg") else "%" if name.endswith("_pct")
                 else OPTION_UNITS.get(name) or units_from_name(name, value))
        if isinstance(value, (int, float)) and not isinstance(value, bool) or (
                isinstance(value, list) and value and all(isinstance(v, float) for v in value)):
            factor = {"deg": math.pi / 180, "%": 0.01}.get(str(units))
            if factor is not None:
                value = ([v * factor for v in value] if isinstance(value, list)
                         else value * factor)
                name, units = (f"{stem}_rad", "rad") if units == "deg" else (
                    f"{stem}_fraction", "1")
        elif units_from_name(name, value) is None:
            units = None  # text, flags, paths: no units
        out[name] = {"value": value, "units": units}
    return out


def _command_options() -> dict[str, Any]:
    """The running command's options as the command line resolved them (kept by
    :func:`labctl.cli.commands.guard.guarded`; {} outside a command)."""
    from labctl.cli.commands.guard import state

    return dict(state.get("options") or {})


def start_run(out: Path, procedure: str, params: dict, bench: dict, seed: int | None = None,
              links: dict | None = None, bench_id: str | None = None,
              fpga: dict | None = None):  # -> store.Run
    """Create the run's HDF5 file under ``out`` and say where it is (stderr).

    Its parameters are ``params`` (the procedure's, SI) plus every option of the command
    line (:func:`option_params`) that ``params`` does not name already."""
    import sys

    from labctl.cli.commands.guard import state
    from labctl.cli.console import err
    from labctl.core.store.hdf5 import is_param_entry, units_from_name
    from labctl.core.store.writer import RunStore

    def entry(name: str, value: Any) -> Any:
        """A procedure's plain value with the units of its name (table, then suffix)."""
        if is_param_entry(value) or units_from_name(name, value) is None:
            return value
        return {"value": value, "units": OPTION_UNITS.get(name) or units_from_name(name, value)}

    merged = {**option_params(_command_options()),
              **{k: entry(k, v) for k, v in params.items()}}
    run = RunStore(out).create(procedure, params=merged, bench=bench,
                               command_line=list(sys.argv), seed=seed, links=links,
                               bench_id=bench_id, fpga=fpga)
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
        ident = bench.fpga.identity
        run = start_run(out, procedure, values, loaded.config.describe(),
                        bench_id=bench.bench_id, fpga={
                            "model": ident.model, "serial": ident.serial,
                            "firmware": ident.firmware, "protocol": ident.protocol},
                        **run_options)
        run.time_bench(lambda: bench.fpga.status().clock_s)
        with run:
            yield Session(loaded, bench, info, state, run)


def require_calibration(bench: Any, out: Path) -> None:
    """Refuse (before a run file exists) a closed-loop command on a bench whose FPGA holds
    no calibrated control path: say where the calibration was looked for and which run
    directories nearby have one for this bench."""
    from labctl.core.benchstate import BenchState, dirs_with
    from labctl.core.errors import InputError

    if bench.fpga.path is not None:
        return
    state = BenchState(out, bench.bench_id)
    found = [d for d in dirs_with("calibration", bench.bench_id, out)
             if d.resolve() != Path(out).resolve()]
    hint = (f"pass --out {found[0]}" + (f" (also: {', '.join(map(str, found[1:]))})"
                                        if found[1:] else "")
            + " where this bench was calibrated, or run `labctl calibrate --out "
            f"{out}`" if found else f"run `labctl calibrate --out {out}` first")
    raise InputError(f"no calibration for bench {bench.bench_id} under --out {out} (looked "
                     f"in {state.path}): the loop drives u through the calibrated control "
                     "path", hint=hint)


#: Longest silence of a long step when stderr is not a terminal (a log file, CI), s.
PLAIN_PROGRESS_EVERY_S = 5.0


class PlainProgress:
    """Progress as plain lines for a stderr that is not a terminal (where rich's live bar
    draws nothing): a line at the start, then at least one every ``every_s`` seconds while
    it runs (from a timer thread, so one long step is not silent either), and at the end.
    """

    def __init__(self, total: int, label: str, done: int = 0,
                 every_s: float = PLAIN_PROGRESS_EVERY_S) -> None:
        import threading

        self.total, self.label, self.done, self.every_s = total, label, done, every_s
        self.message = ""
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._tick, daemon=True)
        self._t0 = 0.0

    def line(self) -> str:
        import time

        elapsed = time.monotonic() - self._t0
        eta = ""
        if 0 < self.done < self.total:
            eta = f", ETA {elapsed / self.done * (self.total - self.done):.0f} s"
        return (f"{self.label}: {self.done}/{self.total} after {elapsed:.0f} s{eta}"
                + (f" ({self.message})" if self.message else ""))

    def _say(self) -> None:
        from labctl.cli.console import err

        with self._lock:
            err.print(self.line(), markup=False, highlight=False, soft_wrap=True)

    def _tick(self) -> None:
        while not self._stop.wait(self.every_s):
            self._say()

    def __enter__(self) -> PlainProgress:
        import time

        self._t0 = time.monotonic()
        self._say()
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._thread.join(timeout=self.every_s + 1)
        self._say()

    def step(self, message: str, advance: int = 1) -> None:
        with self._lock:
            self.done += advance
            self.message = message


def progress_bar(total: int, label: str, *, done: int = 0, untimed_first: bool = False):
    """A progress display on stderr with elapsed time and ETA, and the callback that steps it.

    Procedures call the callback with a short message after every measured point
    (``advance`` points at once if given); with ``untimed_first`` the first message only
    sets the description (a preparation step, e.g. the spin-up before a sine dwell, which is
    not one of the ``total`` points). On a terminal it is a rich bar; elsewhere (a log) a
    :class:`PlainProgress` line at least every 5 s.
    """
    from labctl.cli.console import err

    first = [untimed_first]
    if not err.is_terminal:
        plain = PlainProgress(total, label, done)

        def plain_step(msg: str, advance: int = 1) -> None:
            if first[0]:
                first[0] = False
                advance = 0
            plain.step(msg, advance)

        return plain, plain_step
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    bar = Progress(TextColumn(f"[bold]{label}"), BarColumn(), MofNCompleteColumn(),
                   TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
                   TextColumn("{task.description}"), console=err, transient=True)
    task = bar.add_task("", total=total, completed=done)

    def step(msg: str, advance: int = 1) -> None:
        if first[0]:
            first[0] = False
            bar.update(task, description=msg)
            return
        bar.update(task, advance=advance, description=msg)

    return bar, step
