"""``labctl sim``: the squeeze-film simulator (paper Eqs. 19-21, Fig. 4).

``solve`` one operating point; ``torque-curve`` torque against SWR^-1 (Fig. 4);
``lift-curve`` lift against gap and the levitation height of a rotor of given mass;
``table`` the HDF5 lift/torque table the emulated bench interpolates (sim/table.py).
Physics and validation: docs/simulator.md. Heavy imports stay inside the command bodies.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import typer

from labctl.cli.commands.common import (
    FIGURE_FORMAT_OPTION,
    JSON_OPTION,
    OUT_OPTION,
    progress_bar,
)
from labctl.cli.commands.guard import guarded

app = typer.Typer(no_args_is_help=True, add_completion=False,
                  help="Squeeze-film simulator: lift and torque of the stator wave.")

G = 9.80665  # m/s^2

R_IN = typer.Option(0.05, "--r-in", help="Inner radius of the annulus, m.")
R_OUT = typer.Option(0.075, "--r-out", help="Outer radius of the annulus, m.")
H0 = typer.Option(20e-6, "--h0", help="Mean gap, m.")
K = typer.Option(11, "--k", help="Nodal diameters of the wave (0 = piston motion).")
FREQ = typer.Option(28000.0, "--freq", help="Excitation frequency, Hz.")
MU = typer.Option(1.81e-5, "--mu", help="Gas viscosity, Pa s.")
PA = typer.Option(101325.0, "--pa", help="Ambient pressure, Pa.")
NR = typer.Option(None, "--nr", help="Radial intervals (edge-clustered; default 32).",
                  show_default=False)
NTH = typer.Option(None, "--nth", help="Theta nodes per wavelength (default 24).",
                   show_default=False)
NSTEPS = typer.Option(None, "--nsteps", help="Time steps per period (default 48).",
                      show_default=False)
TANG = typer.Option(False, "--tangential-velocity",
                    help="Add the traction of the stator surface's tangential bending velocity "
                    "(plate thickness --plate-thickness), which the paper neglects.")
THICK = typer.Option(5e-3, "--plate-thickness", help="Stator plate thickness, m (with "
                     "--tangential-velocity).")
WORKERS = typer.Option(0, "--workers", help="Parallel worker processes (0 = one per core, "
                       "at most 4; 1 = serial).")

SIM_BENCH = {"model": "squeeze-film simulator (sim.squeeze), stationary rotor"}


def _solve_point(kwargs: dict[str, Any]) -> dict[str, Any]:
    """One solve, as a JSON-ready summary (module level: picklable for worker processes)."""
    from sim.squeeze import solve

    return solve(**kwargs).summary()


def _map_points(points: list[dict[str, Any]], workers: int, label: str) -> list[dict[str, Any]]:
    """Solve independent points, in parallel processes, with a progress bar on stderr."""
    import os
    from concurrent.futures import ProcessPoolExecutor

    if workers <= 0:
        workers = max(1, min(4, os.cpu_count() or 1))
    workers = min(workers, len(points))
    results: list[dict[str, Any] | None] = [None] * len(points)
    bar, step = progress_bar(len(points), label)
    with bar:
        if workers == 1:
            for i, p in enumerate(points):
                results[i] = _solve_point(p)
                step("solved")
        else:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                futures = {pool.submit(_solve_point, p): i for i, p in enumerate(points)}
                from concurrent.futures import as_completed

                for fut in as_completed(futures):
                    results[futures[fut]] = fut.result()
                    step("solved")
    return [r for r in results if r is not None]


def _geometry(r_in, r_out, k, freq, mu, pa, nr, nth, nsteps, tangential, thickness) -> dict:
    return {"r_in": r_in, "r_out": r_out, "k": k, "freq": freq, "mu": mu, "pa": pa, "nr": nr,
            "nth": nth, "nsteps": nsteps, "tangential_velocity": tangential,
            "plate_thickness": thickness}


@app.command("solve")
@guarded
def solve_command(
    r_in: float = R_IN, r_out: float = R_OUT, h0: float = H0,
    af: float = typer.Option(2e-6, "--af", help="Forward-wave amplitude |A_f|, m."),
    ab: float = typer.Option(0.0, "--ab", help="Backward-wave amplitude |A_b|, m."),
    k: int = K, freq: float = FREQ, mu: float = MU, pa: float = PA,
    nr: int | None = NR, nth: int | None = NTH, nsteps: int | None = NSTEPS,
    tangential_velocity: bool = TANG, plate_thickness: float = THICK,
    error_estimate: bool = typer.Option(True, "--error-estimate/--no-error-estimate",
                                        help="Richardson error estimate from a coarser grid."),
    out: Path = OUT_OPTION,
    json_out: bool = JSON_OPTION,
) -> None:
    """Lift, torque and mean gauge pressure at one operating point (periodic steady state),
    recorded in a run file under --out.

    Torque is positive toward +theta; a forward wave (A_f) pushes the rotor along the wave.
    """
    from labctl.cli.commands.common import start_run
    from labctl.cli.console import emit_json
    from sim.squeeze import solve

    inputs = {"h0": h0, "af": af, "ab": ab,
              **_geometry(r_in, r_out, k, freq, mu, pa, nr, nth, nsteps, tangential_velocity,
                          plate_thickness)}
    res = solve(r_in, r_out, h0, af, ab, k, freq, mu=mu, pa=pa, nr=nr, nth=nth,
                nsteps=nsteps, tangential_velocity=tangential_velocity,
                plate_thickness=plate_thickness, error_estimate=error_estimate)
    run = start_run(out, "sim-solve", {**inputs, "error_estimate": error_estimate}, SIM_BENCH)
    with run:
        summary = {"procedure": "sim-solve", **res.summary(), "inputs": inputs,
                   "run_file": str(run.path)}
        run.set_results(summary, key=["lift_N", "torque_Nm", "error_estimate"])
    if json_out:
        emit_json(summary)
        return
    _print_solve(res, h0, af, ab, k, freq, tangential_velocity)


def _print_solve(res: Any, h0: float, af: float, ab: float, k: int, freq: float,
                 tangential_velocity: bool) -> None:
    from rich.table import Table

    from labctl.cli.console import err

    table = Table(title=f"squeeze film: h0 = {h0 * 1e6:g} um, |A_f| = {af * 1e6:g} um, "
                        f"|A_b| = {ab * 1e6:g} um, k = {k}, {freq:g} Hz")
    table.add_column("quantity")
    table.add_column("value", justify="right")
    table.add_row("lift", f"{res.lift_N:.5g} N")
    table.add_row("torque", f"{res.torque_Nm:.5g} N m")
    if tangential_velocity:
        table.add_row("  of which tangential velocity", f"{res.torque_tangential_Nm:.4g} N m")
    table.add_row("mean gauge pressure", f"{res.mean_gauge_Pa:.5g} Pa")
    table.add_row("squeeze number sigma", f"{res.sigma:.4g}")
    table.add_row("error estimate (relative)", f"{res.error_estimate:.2g}")
    table.add_row("grid nr x nth x nsteps",
                  f"{res.grid['nr']} x {res.grid['nth']} x {res.grid['nsteps']}")
    table.add_row("periods / residual", f"{res.periods} / {res.residual:.2g}")
    table.add_row("wall time", f"{res.wall_s:.3f} s")
    err.print(table)


def swr_amplitudes(swr_inv: float, amplitude: float, rms: bool) -> tuple[float, float]:
    """(|A_f|, |A_b|) with SWR^-1 = (|A_f| - |A_b|)/(|A_f| + |A_b|) at fixed peak or RMS."""
    if rms:
        norm = amplitude / math.sqrt(2.0 * (1.0 + swr_inv**2))
    else:
        norm = amplitude / 2.0
    return norm * (1.0 + swr_inv), norm * (1.0 - swr_inv)


@app.command("torque-curve")
@guarded
def torque_curve_command(
    r_in: float = R_IN, r_out: float = R_OUT, h0: float = H0,
    amplitude: float = typer.Option(2e-6, "--amplitude", help="Peak amplitude |A_f| + |A_b| "
                                    "(or the RMS amplitude with --rms), m."),
    rms: bool = typer.Option(False, "--rms", help="Hold sqrt(|A_f|^2 + |A_b|^2) fixed instead "
                             "of the peak |A_f| + |A_b|."),
    points: int = typer.Option(21, "--points", help="SWR^-1 samples in [-1, 1]."),
    k: int = K, freq: float = FREQ, mu: float = MU, pa: float = PA,
    nr: int | None = NR, nth: int | None = NTH, nsteps: int | None = NSTEPS,
    tangential_velocity: bool = TANG, plate_thickness: float = THICK,
    workers: int = WORKERS, out: Path = OUT_OPTION, figure_format: str = FIGURE_FORMAT_OPTION,
    json_out: bool = JSON_OPTION,
) -> None:
    """Torque against SWR^-1 from -1 to 1 at fixed gap and amplitude (paper Fig. 4).

    Only SWR^-1 >= 0 is solved: swapping A_f and A_b reverses the torque and keeps the lift
    (a mirror symmetry the discretisation keeps exactly), so the other half is mirrored.
    """
    import time

    import numpy as np

    from labctl.cli import plots
    from labctl.cli.commands.common import start_run
    from labctl.cli.console import emit_json
    from labctl.core.errors import InputError

    fmt = plots.check_format(figure_format)
    if not 2 <= points <= 401:
        raise InputError(f"--points {points}: must be between 2 and 401")
    if not (amplitude > 0 and math.isfinite(amplitude)):
        raise InputError(f"--amplitude {amplitude!r}: must be a positive number of metres")
    s = np.linspace(-1.0, 1.0, points)
    half = sorted({round(abs(v), 12) for v in s})
    geo = _geometry(r_in, r_out, k, freq, mu, pa, nr, nth, nsteps, tangential_velocity,
                    plate_thickness)
    amps = [swr_amplitudes(v, amplitude, rms) for v in half]
    jobs = [{**geo, "h0": h0, "af": a_f, "ab": a_b} for a_f, a_b in amps]
    t0 = time.perf_counter()
    solved = dict(zip(half, _map_points(jobs, workers, "torque curve"), strict=True))
    wall = time.perf_counter() - t0
    rows = _mirrored(s, solved, amplitude, rms)
    params = {"h0": h0, "amplitude": amplitude, "amplitude_measure": "rms" if rms else "peak",
              "points": points, **geo}
    run = start_run(out, "sim-torque-curve", params, SIM_BENCH)
    with run:
        title = (f"Squeeze-film torque, h0 = {h0 * 1e6:g} um, {'RMS' if rms else 'peak'} "
                 f"amplitude {amplitude * 1e6:g} um, k = {k}, {freq:g} Hz")
        files = _write_torque_curve(run, fmt, s, rows, title)
        summary = {"procedure": "sim-torque-curve", "curve": rows, "wall_s": wall,
                   "max_error_estimate": float(np.nanmax([r["error_estimate"] for r in rows])),
                   "torque_at_plus1_Nm": rows[-1]["torque_Nm"], "run_file": str(run.path),
                   "figures": [str(f) for f in files], **params}
        run.set_results(summary, key=["torque_at_plus1_Nm", "max_error_estimate"])
    if json_out:
        emit_json(summary)
    else:
        _print_torque_curve(rows, h0, amplitude, rms, len(half), wall, files)


def _mirrored(s: Any, solved: dict[float, dict[str, Any]], amplitude: float, rms: bool
              ) -> list[dict[str, Any]]:
    """The curve at every SWR^-1 in ``s`` from the solves at |SWR^-1|: swapping A_f and A_b
    reverses the torque and keeps the lift."""
    rows = []
    for v in s:
        r = solved[round(abs(v), 12)]
        sign = 1.0 if v >= 0 else -1.0
        a_f, a_b = swr_amplitudes(float(v), amplitude, rms)
        rows.append({"swr_inv": float(v), "af": a_f, "ab": a_b, "torque_Nm": sign * r["torque_Nm"],
                     "lift_N": r["lift_N"], "error_estimate": r["error_estimate"]})
    return rows


def _write_torque_curve(run: Any, fmt: str, s: Any, rows: list[dict[str, Any]], title: str
                        ) -> list[Path]:
    import numpy as np

    from labctl.cli import plots
    from labctl.cli.commands.common import add_figures, figure_stem

    torque = np.array([r["torque_Nm"] for r in rows])
    lift = np.array([r["lift_N"] for r in rows])
    run.write_nxdata("torque_curve", signal=("torque", torque, "N m"),
                     axes=[("swr_inv", s, "1")],
                     extra=[("lift", lift, "N"),
                            ("af", np.array([r["af"] for r in rows]), "m"),
                            ("ab", np.array([r["ab"] for r in rows]), "m")], default=True)
    return add_figures(run, plots.curves(figure_stem(run, "torque-curve"), fmt, s,
                                         [(torque * 1e3, "torque (mN m)")],
                                         xlabel="SWR^-1 (1)", ylabel="torque (mN m)",
                                         title=title))


def _print_torque_curve(rows: list[dict[str, Any]], h0: float, amplitude: float, rms: bool,
                        solves: int, wall: float, files: list[Path]) -> None:
    from rich.table import Table

    from labctl.cli.console import err

    table = Table(title=f"torque vs SWR^-1 (h0 = {h0 * 1e6:g} um, "
                        f"{'RMS' if rms else 'peak'} amplitude {amplitude * 1e6:g} um)")
    for col in ("SWR^-1", "|A_f| (um)", "|A_b| (um)", "torque (N m)", "lift (N)", "error"):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(f"{r['swr_inv']:+.2f}", f"{r['af'] * 1e6:.3f}", f"{r['ab'] * 1e6:.3f}",
                      f"{r['torque_Nm']:.4e}", f"{r['lift_N']:.4g}", f"{r['error_estimate']:.1e}")
    err.print(table)
    err.print(f"{solves} solves in {wall:.2f} s")
    for f in files:
        err.print(f"figure: {f}")


@app.command("lift-curve")
@guarded
def lift_curve_command(
    mass: float = typer.Option(..., "--mass", help="Rotor mass, kg (weight m g is balanced by "
                               "the lift: m h'' + c h' + m g = F_L, corrected Eq. 22)."),
    r_in: float = R_IN, r_out: float = R_OUT,
    af: float = typer.Option(2e-6, "--af", help="Forward-wave amplitude |A_f|, m."),
    ab: float = typer.Option(0.0, "--ab", help="Backward-wave amplitude |A_b|, m."),
    h_min: float = typer.Option(5e-6, "--h-min", help="Smallest gap, m."),
    h_max: float = typer.Option(200e-6, "--h-max", help="Largest gap, m."),
    points: int = typer.Option(15, "--points", help="Gaps (log-spaced)."),
    k: int = K, freq: float = FREQ, mu: float = MU, pa: float = PA,
    nr: int | None = NR, nth: int | None = NTH, nsteps: int | None = NSTEPS,
    workers: int = WORKERS, out: Path = OUT_OPTION, figure_format: str = FIGURE_FORMAT_OPTION,
    json_out: bool = JSON_OPTION,
) -> None:
    """Lift against gap at a fixed wave, and the equilibrium levitation height for --mass."""
    import numpy as np

    from labctl.cli import plots
    from labctl.cli.commands.common import start_run
    from labctl.cli.console import emit_json
    from sim.squeeze import levitation_equilibrium

    fmt = plots.check_format(figure_format)
    _check_lift_options(mass, points, af, ab, k, h_min, h_max)
    gaps = np.geomspace(h_min, h_max, points)
    common = {"r_in": r_in, "r_out": r_out, "af": af, "ab": ab, "k": k, "freq": freq, "mu": mu,
              "pa": pa, "nr": nr, "nth": nth, "nsteps": nsteps}
    res = _map_points([{**common, "h0": float(h)} for h in gaps], workers, "lift curve")
    lift = np.array([r["lift_N"] for r in res])
    weight = mass * G
    eq = levitation_equilibrium(gaps, lift, weight, **common)
    rows = [{"h0": float(h), "lift_N": r["lift_N"], "torque_Nm": r["torque_Nm"],
             "error_estimate": r["error_estimate"]} for h, r in zip(gaps, res, strict=True)]
    params = {"mass": mass, "h_min": h_min, "h_max": h_max, "points": points, **common}
    run = start_run(out, "sim-lift-curve", params, SIM_BENCH)
    with run:
        title = (f"Squeeze-film lift, |A_f| = {af * 1e6:g} um, |A_b| = {ab * 1e6:g} um, "
                 f"m = {mass:g} kg")
        files = _write_lift_curve(run, fmt, gaps, rows, weight, title, eq.h_m)
        summary = {"procedure": "sim-lift-curve", "curve": rows, "weight_N": weight,
                   "h_equilibrium_m": eq.h_m, "stiffness_N_per_m": eq.stiffness_N_per_m,
                   "note": eq.note, "run_file": str(run.path),
                   "figures": [str(f) for f in files], **params}
        run.set_results(summary, key=["h_equilibrium_m", "stiffness_N_per_m"])
    if json_out:
        emit_json(summary)
    else:
        _print_lift_curve(rows, eq, mass, weight, af, ab, files)


def _check_lift_options(mass: float, points: int, af: float, ab: float, k: int, h_min: float,
                        h_max: float) -> None:
    from labctl.core.errors import InputError

    if not (mass > 0 and math.isfinite(mass)):
        raise InputError(f"--mass {mass!r}: must be a positive number of kg")
    if not 2 <= points <= 201:
        raise InputError(f"--points {points}: must be between 2 and 201")
    peak = abs(af) + abs(ab) if k > 0 else abs(af + ab)
    if not (0 < h_min < h_max and math.isfinite(h_max)):
        raise InputError(f"--h-min {h_min:g} / --h-max {h_max:g}: need 0 < h-min < h-max")
    if h_min <= peak:
        raise InputError(f"--h-min {h_min:g} m: the gap closes at the wave's peak amplitude "
                         f"{peak:g} m", hint=f"use --h-min > {peak:g} (e.g. {1.5 * peak:g})")


def _write_lift_curve(run: Any, fmt: str, gaps: Any, rows: list[dict[str, Any]],
                      weight: float, title: str, h_eq: float) -> list[Path]:
    """The lift against the gap on log axes (linear ones hid the equilibrium: the lift
    spans decades), with the rotor's weight and the equilibrium gap marked."""
    import math

    import numpy as np

    from labctl.cli import plots
    from labctl.cli.commands.common import add_figures, figure_stem

    lift = np.array([r["lift_N"] for r in rows])
    run.write_nxdata("lift_curve", signal=("lift", lift, "N"), axes=[("h0", gaps, "m")],
                     extra=[("torque", np.array([r["torque_Nm"] for r in rows]), "N m")],
                     default=True)
    return add_figures(run, plots.curves(
        figure_stem(run, "lift-curve"), fmt, gaps * 1e6,
        [(lift, "lift (N)"), (np.full(gaps.size, weight), "weight m g (N)")],
        xlabel="gap h0 (um)", ylabel="force (N)", styles=["-o", "--"], title=title, log=True,
        marks=[(h_eq * 1e6, f"equilibrium {h_eq * 1e6:.1f} um")] if math.isfinite(h_eq)
        else []))


def _print_lift_curve(rows: list[dict[str, Any]], eq: Any, mass: float, weight: float,
                      af: float, ab: float, files: list[Path]) -> None:
    from rich.table import Table

    from labctl.cli.console import err

    table = Table(title=f"lift vs gap (|A_f| = {af * 1e6:g} um, |A_b| = {ab * 1e6:g} um)")
    for col in ("h0 (um)", "lift (N)", "torque (N m)", "error"):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(f"{r['h0'] * 1e6:.2f}", f"{r['lift_N']:.4g}", f"{r['torque_Nm']:.4e}",
                      f"{r['error_estimate']:.1e}")
    err.print(table)
    if math.isfinite(eq.h_m):
        err.print(f"equilibrium gap for m = {mass:g} kg (m g = {weight:.4g} N): "
                  f"{eq.h_m * 1e6:.3f} um, film stiffness {eq.stiffness_N_per_m:.4g} N/m")
    else:
        err.print(f"[yellow]no equilibrium in range:[/yellow] {eq.note}")
    for f in files:
        err.print(f"figure: {f}")


TABLE_OUTPUT = typer.Option(None, "-o", "--output",
                            help="HDF5 file to write (replaced atomically if it exists); "
                            "default: film_table.h5 in --out.", show_default=False)
TABLE_OUT_DIR = typer.Option(Path("."), "--out", help="Directory the table file goes to "
                             "(as every --out, a directory; the file itself is -o).")
TABLE_H0_POINTS = typer.Option(15, "--h0-points", help="Gaps, log-spaced from --h0-min to "
                               "--h0-max.")
TABLE_AMP_POINTS = typer.Option(8, "--amp-points", help="Nodes in the peak gap closure "
                                "(|A_f| + |A_b|)/h0, up to --closure-max.")
TABLE_SWR_POINTS = typer.Option(6, "--swr-points", help="Nodes in SWR^-1 = (|A_f| - |A_b|)/"
                                "(|A_f| + |A_b|) in (0, 1] (negative by symmetry).")
TABLE_CLOSURE_MAX = typer.Option(0.9, "--closure-max", help="Largest peak closure "
                                 "(|A_f| + |A_b|)/h0 (< 1: the gap must not close).")
TABLE_WORKERS = typer.Option(0, "--workers", help="Local worker processes (0 = one per "
                             "core, 1 = serial); ignored with --scheduler.")
TABLE_SCHEDULER = typer.Option(None, "--scheduler", help="Run the points on a Dask "
                               "cluster: scheduler address tcp://HOST:PORT (needs "
                               "dask[distributed], and labctl on the workers).",
                               show_default=False)


@app.command("table")
@guarded
def table_command(
    output: Path | None = TABLE_OUTPUT,
    out: Path = TABLE_OUT_DIR,
    h0_points: int = TABLE_H0_POINTS,
    amp_points: int = TABLE_AMP_POINTS,
    swr_points: int = TABLE_SWR_POINTS,
    h0_min: float = typer.Option(5e-6, "--h0-min", help="Smallest gap, m."),
    h0_max: float = typer.Option(200e-6, "--h0-max", help="Largest gap, m."),
    closure_max: float = TABLE_CLOSURE_MAX,
    workers: int = TABLE_WORKERS,
    scheduler: str | None = TABLE_SCHEDULER,
    r_in: float = R_IN, r_out: float = R_OUT, k: int = K, freq: float = FREQ,
    mu: float = MU, pa: float = PA,
    nr: int = typer.Option(32, "--nr", help="Solver radial intervals (edge-clustered)."),
    nth: int = typer.Option(32, "--nth", help="Solver theta nodes per wavelength."),
    nsteps: int = typer.Option(64, "--nsteps", help="Solver time steps per period."),
    json_out: bool = JSON_OPTION,
) -> None:
    """Lift/torque table on (h0, peak closure, SWR^-1) in HDF5: the emulated bench's film.

    Every node is one solver call (with its error estimate); the nodes are independent and
    run in parallel on local cores, or on a Dask cluster with --scheduler. The file records
    the geometry, fluid, solver grid and version and its own axes (docs/simulator.md).
    """
    import sys
    import time

    from labctl.cli.console import emit_json, err
    from sim import table as film_table

    out = _table_path(output, out)
    _check_table_options(scheduler, out)
    spec = film_table.TableSpec(
        r_in=r_in, r_out=r_out, k=k, freq=freq, mu=mu, pa=pa, nr=nr, nth=nth, nsteps=nsteps,
        h0_min=h0_min, h0_max=h0_max, h0_points=h0_points, amp_points=amp_points,
        swr_points=swr_points, closure_max=closure_max)
    spec.validate()
    total = h0_points * amp_points * swr_points
    where = f"Dask cluster {scheduler}" if scheduler else "local processes"
    err.print(f"film table: {total} solves ({h0_points} gaps x {amp_points} closures x "
              f"{swr_points} SWR^-1) on {where}")
    t0 = time.perf_counter()
    bar, step = progress_bar(total, "film table")
    with bar:
        data = film_table.compute_table(spec, workers=workers, scheduler=scheduler,
                                        progress=lambda n: step("solved", advance=n))
    command = " ".join(["labctl", *sys.argv[1:]])
    path = film_table.write_table(data, out, command=command)
    table = film_table.FilmTable.load(path)
    summary = {"procedure": "sim-table", **table.summary(), "solves": total,
               "wall_s": time.perf_counter() - t0, "file_bytes": path.stat().st_size}
    if json_out:
        emit_json(summary)
    else:
        err.print(f"wrote {path} ({summary['file_bytes'] / 1024:.0f} KiB) in "
                  f"{summary['wall_s']:.1f} s; solver error estimates <= "
                  f"{summary['max_error_lift']:.2%} (lift), "
                  f"{summary['max_error_torque']:.2%} (torque)")


def _table_path(output: Path | None, out: Path) -> Path:
    """The table file: ``-o FILE`` (relative to --out), else ``--out/film_table.h5``.
    ``--out FILE.h5`` (the option's meaning before issue 15) is refused with the new
    spelling."""
    from labctl.core.errors import InputError

    if out.suffix.lower() in (".h5", ".hdf5") or out.is_file():
        raise InputError(f"--out {out}: --out is the directory the table goes to (as for "
                         "every command); the table file is given with -o/--output",
                         hint=f"labctl sim table -o {out}")
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: not a directory", hint="give a directory to --out")
    return out / (output if output is not None else Path("film_table.h5"))


def _check_table_options(scheduler: str | None, out: Path) -> None:
    """Refuse a malformed --scheduler (or one without dask) and a directory as --out."""
    from labctl.core.errors import InputError
    from sim import table as film_table

    if scheduler is not None:
        if "://" not in scheduler or scheduler.split("://", 1)[1] in ("", ":"):
            raise InputError(f"--scheduler {scheduler!r}: expected a Dask scheduler address "
                             "like tcp://HOST:PORT", hint="e.g. --scheduler tcp://10.0.0.5:8786")
        try:
            import dask.distributed  # noqa: F401
        except ImportError:
            raise film_table.dask_missing_error() from None
    if out.exists() and out.is_dir():
        raise InputError(f"-o {out}: is a directory; give the HDF5 file to write",
                         hint="e.g. -o film_table.h5")
