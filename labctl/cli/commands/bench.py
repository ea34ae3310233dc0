"""``labctl bench ...``: bench description files (and, with the drivers, the devices)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from labctl.cli.commands.common import BENCH_OPTION, FILM_TABLE_OPTION, JSON_OPTION, OUT_OPTION
from labctl.cli.commands.guard import guarded

app = typer.Typer(no_args_is_help=True)


@app.command("check")
@guarded
def check(
    file: Path = typer.Argument(..., help="Bench description (TOML) to validate."),
    json_out: bool = JSON_OPTION,
) -> None:
    """Validate a bench file and explain every key: value, where it came from, unit, meaning."""
    from rich.table import Table

    from labctl.cli.console import emit_json, err
    from labctl.core.config import explain, load_bench_file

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


@app.command("info")
@guarded
def info(
    bench: Path | None = BENCH_OPTION,
    out: Path = OUT_OPTION,
    film_table: Path | None = FILM_TABLE_OPTION,
    json_out: bool = JSON_OPTION,
) -> None:
    """Identify every device of the bench: FPGA (serial number = bench id), protocol,
    amplifier channels and faults, encoder position, the bench's current calibration and
    whether the FPGA holds its control path.

    Read-only: it only identifies and reads the devices (nothing is switched, loaded or
    ramped). A device that does not answer is named with its port (exit code 3). The
    levitation gap is the film model's for the calibration's stored verified waves.
    """
    from labctl.cli.benchctx import open_bench
    from labctl.cli.console import emit_json, err
    from labctl.cli.gapmodel import stored_gap
    from labctl.core.config import resolve_bench

    loaded = resolve_bench(bench)
    with open_bench(loaded, out=out, read_only=True) as (b, how):
        data = b.info()
        entry = how["calibration_entry"]
        data["calibration"] = b.describe_calibration(entry) if entry is not None else None
    data["ports"] = how["ports"]
    data["gap"] = stored_gap(loaded, entry, film_table)
    data["gap_at"] = data["gap"]["gap_at"]
    if json_out:
        emit_json(data)
        return
    _print_info(data, err)


def _print_info(data: dict, err: Any) -> None:
    from rich.table import Table

    f, a, e = data["fpga"], data["amplifiers"], data["encoder"]
    kind = "emulated" if data["emulated"] else "real"
    err.print(f"[bold]{data['bench'] or data['source']}[/bold] ({kind} bench), "
              f"bench id [bold]{data['bench_id']}[/bold]")
    err.print(f"FPGA on {f['port']}: {f['model']} serial {f['serial']}, firmware "
              f"{f['firmware']}, protocol {f['protocol']}; {f['n_channels']} channels, "
              f"{f['n_sensors']} sensors, encoder {f['encoder_cpr']} counts/rev; "
              f"capabilities: {', '.join(f['capabilities'])}")
    st = f["status"]
    err.print(f"  outputs {'ON' if st['outputs_enabled'] else 'off'}, drive "
              f"{st['freq_hz']:g} Hz, watchdog {st['watchdog_s']:g} s"
              + (" (tripped)" if st["watchdog_tripped"] else ""))
    where = "on the FPGA board" if a["shared_with_fpga"] else f"on {a['port']}"
    err.print(f"Amplifier rack {where}: {'enabled' if a['enabled'] else 'disabled'}, "
              f"{a['gain_v']:g} V at full scale, rated {a['v_max']:g} V")
    table = Table(show_lines=False)
    for col in ("channel", "enabled", "faults", "voltage V", "current A"):
        table.add_column(col)
    for c in a["channels"]:
        table.add_row(str(c["channel"]), "yes" if c["enabled"] else "no",
                      ", ".join(c["faults"]) or "-", f"{c['voltage_v']:.4g}",
                      f"{c['current_a']:.4g}")
    err.print(table)
    if e.get("present"):
        err.print(f"Encoder: {e['counts']} counts = {e['angle_rad']:.5f} rad, signal "
                  + ("ok" if e["encoder_ok"] else "[red]LOST[/red]"))
    cal = data["calibration"]
    held = f["status"]["path_crc"]
    held_text = f"a control path with CRC {held:08x}" if held else "no control path"
    if cal and cal["line"]:
        ln = cal["line"]
        err.print(f"Current calibration: {cal['source']} (line s2={ln['s2']:.4g} "
                  f"c2={ln['c2']:.4g} s3={ln['s3']:.4g} c3={ln['c3']:.4g}; path CRC "
                  f"{cal['path_crc']})")
        err.print("  the FPGA holds its control path" if cal["loaded"] else
                  f"  the FPGA holds {held_text}, not this one (a command that drives the "
                  "bench loads it, or: labctl bench load-calibration)")
    elif cal:
        err.print(f"Current calibration: {cal['source']} (no control line); the FPGA "
                  f"holds {held_text}")
    else:
        err.print(f"Current calibration: none; the FPGA holds {held_text}")
    if cal:
        from labctl.cli.gapmodel import print_gap
        print_gap(data["gap"], err)
    for note in data["notes"]:
        err.print(f"  note: {note}")


@app.command("load-calibration")
@guarded
def load_calibration(
    bench: Path | None = BENCH_OPTION,
    out: Path = OUT_OPTION,
    calibration: Path | None = typer.Option(
        None, "--calibration", help="Load this calibration run's control path instead of "
        "the bench's current one (the bench state under --out).", show_default=False),
    json_out: bool = JSON_OPTION,
) -> None:
    """Load a calibration's control path into the FPGA: the bench's current one (the bench
    state under --out), or the run given with --calibration. The bench state is not changed;
    `labctl bench info` then shows whether the FPGA holds it.
    """
    from labctl.cli.benchctx import open_bench
    from labctl.cli.console import emit_json, err
    from labctl.core.config import resolve_bench
    from labctl.core.errors import HardwareError, InputError
    from labctl.core.store.reader import entry_from_run

    loaded = resolve_bench(bench)
    # a named run is read (and refused) before any device is touched
    entry = entry_from_run(calibration, "calibration") if calibration is not None else None
    # with --calibration the bench state's calibration is not loaded first (out=None)
    with open_bench(loaded, out=None if entry else out) as (b, how):
        if entry is None:
            entry = how["calibration_entry"]
            if entry is None:
                raise InputError(
                    f"bench {b.bench_id} has no calibration in the bench state under --out "
                    f"{out}", hint="calibrate first (labctl calibrate --out DIR), pass the "
                    "--out directory you calibrated into, or --calibration RUN")
        else:
            b.load_calibration(entry)
        if b.calibration is None:
            raise InputError(f"the calibration {entry.get('source')} has no control line: "
                             "nothing to load", hint="pass a run of `labctl calibrate`")
        data = b.describe_calibration(entry)
        if not data["loaded"]:
            raise HardwareError(f"the FPGA of bench {b.bench_id} reports path CRC "
                                f"{data['fpga_path_crc']} after loading {data['path_crc']}",
                                hint="run labctl bench info; power-cycle the FPGA board")
    if json_out:
        emit_json({"bench_id": how["bench_id"], "calibration": data})
        return
    err.print(f"loaded {data['source']} into the FPGA of bench {how['bench_id']}: path CRC "
              f"{data['path_crc']}, {data['path_points']} points; the FPGA reports "
              f"{data['fpga_path_crc']} ("
              + ("[green]match[/green])" if data["loaded"] else "[red]no match[/red])"))


@app.command("off")
@guarded
def off(bench: Path | None = BENCH_OPTION, json_out: bool = JSON_OPTION) -> None:
    """Emergency stop: drive outputs off and amplifiers disabled at once (no ramp), verified.

    While another labctl process holds the port (a sweep, a `move --hold`), that process is
    stopped first: SIGTERM (it ramps down and closes its run file as aborted), SIGKILL if it
    still holds the port after 1 s; only a process that really holds the port's lock and
    runs labctl is signalled. Exit 0 once the devices confirm off, 3 otherwise: then press
    the bench's hardware emergency stop.
    """
    from drivers import emergency_off
    from labctl.cli.benchctx import emulated_or_real, wire_log_option
    from labctl.cli.console import emit_json, err
    from labctl.core.config import resolve_bench

    loaded = resolve_bench(bench)
    if loaded.emulator is not None:
        err.print(f"{loaded.config.source} is an emulated bench: `bench off` starts an "
                  "emulator of its own and switches that off; another command's emulator "
                  "stops with that command (Ctrl-C it). For an emulator served by `labctl "
                  "emulate`, give a bench file whose \\[ports] name it.", soft_wrap=True)
    with emulated_or_real(loaded) as (fpga_url, amp_url, _handle):
        result = emergency_off(fpga_url, amp_url, wire_log=wire_log_option(),
                               take_over=loaded.emulator is None)
    fo, ao = result.get("fpga", {}), result.get("amplifiers", {})
    for what in result["stopped"]:
        err.print(f"[yellow]{what}[/yellow]")
    if json_out:
        emit_json({"off": True, **result})
        return
    err.print(f"[green]bench off[/green]: FPGA outputs off ({fo.get('port')}), amplifiers "
              f"disabled ({ao.get('port')})")
