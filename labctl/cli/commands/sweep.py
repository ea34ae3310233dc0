"""``labctl sweep``: steady-speed sweep over u, the dead zone and the Eq. 29 fits (Figs. 14-15).

The procedure is :mod:`procedures.friction_sweep` (control path, sweep and fits, on
:mod:`procedures.sweep` and :mod:`procedures.friction`). This module adds what only the CLI
layer may: the bench, the squeeze-film model ``sim.film.film_forces`` handed to the physical
fit as a callable (nominal air constants, the bench file's rotor mass), figures, the run's
results and the bench state's ``friction`` entry. Top level
imports only typer and the standard library (CLI start-up).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from labctl.cli.commands.common import (
    BENCH_OPTION,
    FIGURE_FORMAT_OPTION,
    JSON_OPTION,
    OUT_OPTION,
    TRACK_OPTION,
    progress_bar,
)
from labctl.cli.commands.guard import guarded

SWEEP_ORDER = typer.Option("up", "--order", help="Order of the first pass: up, down or "
                           "random (--seed).")
SWEEP_UP_DOWN = typer.Option(False, "--up-down", help="Add the reverse pass (hysteresis "
                             "of the dead zone).")
SWEEP_WINDOW_S = typer.Option(1.0, "--window", help="Encoder window, s (device time); "
                              "steady state compares consecutive windows.")
SWEEP_DRIFT_TOL = typer.Option(0.0005, "--drift-tol", help="Steady when the speed change "
                               "still expected is below this, rad/s ...")
SWEEP_DRIFT_REL = typer.Option(0.001, "--drift-rel", help="... or below this fraction "
                               "of the speed.")
SWEEP_TIMEOUT_S = typer.Option(60.0, "--timeout", help="Give up waiting at one u after "
                               "this device time, s (the point is kept, flagged).")
SWEEP_STOP_SPEED = typer.Option(0.002, "--stop-speed", help="|speed| at or below this "
                                "is 'not rotating' (the dead zone), rad/s.")
SWEEP_CALIBRATION = typer.Option(None, "--calibration", help="Sweep the control "
                                 "path of this calibration run instead of the "
                                 "bench's current one.")
SWEEP_NOMINAL = typer.Option(False, "--nominal", help="Sweep the uncalibrated Eq. 27 "
                             "path (no calibration needed).")
SWEEP_RESUME = typer.Option(None, "--resume", help="Continue this interrupted "
                            "sweep run from its last completed point (its grid "
                            "and settings; the grid options are ignored).")


def sweep_command(
    bench_file: Path | None = BENCH_OPTION,
    u_min: float = typer.Option(-1.0, "--u-min", help="First u of the grid (>= -1)."),
    u_max: float = typer.Option(1.0, "--u-max", help="Last u of the grid (<= 1)."),
    points: int = typer.Option(41, "--points", help="u values per pass."),
    order: str = SWEEP_ORDER,
    up_down: bool = SWEEP_UP_DOWN,
    seed: int = typer.Option(0, "--seed", help="Seed of --order random."),
    window_s: float = SWEEP_WINDOW_S,
    rate_hz: float = typer.Option(200.0, "--rate", help="Encoder sample rate, Hz."),
    drift_tol: float = SWEEP_DRIFT_TOL,
    drift_rel: float = SWEEP_DRIFT_REL,
    timeout_s: float = SWEEP_TIMEOUT_S,
    stop_speed: float = SWEEP_STOP_SPEED,
    calibration: Path | None = SWEEP_CALIBRATION,
    nominal: bool = SWEEP_NOMINAL,
    resume: Path | None = SWEEP_RESUME,
    track: bool | None = TRACK_OPTION,
    out: Path = OUT_OPTION,
    figure_format: str = FIGURE_FORMAT_OPTION,
    json_out: bool = JSON_OPTION,
) -> None:
    """Steady speed over a u grid: dead zone, Eq. 29 fits (proxy and N m), Figs. 14-15."""
    from labctl.cli import plots
    from labctl.cli.commands.common import bench_run
    from labctl.cli.console import emit_json
    from labctl.core.config import resolve_bench
    from labctl.core.errors import InputError
    from procedures.sweep import SweepParams

    fmt = plots.check_format(figure_format)
    if calibration is not None and nominal:
        raise InputError("--calibration and --nominal exclude each other",
                         hint="--nominal sweeps the uncalibrated Eq. 27 path")
    if resume is not None:
        record, params, nominal, calibration = _resumed(resume, nominal, calibration)
    else:
        record, params = None, SweepParams(
            u_min=u_min, u_max=u_max, points=points, order=order, up_down=up_down, seed=seed,
            window_s=window_s, rate_hz=rate_hz, drift_abs_rad_s=drift_tol, drift_rel=drift_rel,
            timeout_s=timeout_s, stop_speed_rad_s=stop_speed)
        params.validate()                      # u beyond [-1, 1] etc.: exit 2, no bench opened
    loaded = resolve_bench(bench_file)
    mass = float(loaded.config.rotor["mass_kg"])
    prepared: list = []
    run_params = _run_params(prepared, params, record, nominal, calibration, track, mass,
                             resume)
    with bench_run(loaded, out, "sweep", run_params) as s:
        if resume is not None:
            s.run.link("resumed_from", resume)
        summ = _interruptible(s, *prepared, calibration, nominal, mass, fmt)
    if json_out:
        emit_json(summ)
    else:
        _print(summ)


def _run_params(prepared: list, params: Any, record: Any, nominal: bool,
                calibration: Path | None, track: bool | None, mass: float,
                resume: Path | None) -> Any:
    """The run's parameters once the bench is open: the sweep prepared on it (into
    ``prepared``: its parameters, tracking resolved, and the points already done)."""
    from dataclasses import replace

    from labctl.cli.commands.common import resolve_track
    from procedures.friction_sweep import prepare_sweep

    def run_params(bench, state) -> dict:
        p, done = prepare_sweep(bench, state, params, record, nominal=nominal,
                                calibration=calibration)
        prepared[:] = (replace(p, track=False if nominal else resolve_track(track, bench)),
                       done)
        return {**prepared[0].as_dict(), "nominal": nominal, "rotor_mass_kg": mass,
                "resumed_from": str(resume) if resume else None}

    return run_params


def _interruptible(s: Any, *args: Any) -> dict[str, Any]:
    """:func:`_run`, saying how to continue the sweep on Ctrl-C or a full disk."""
    from labctl.cli.console import err
    from labctl.core.errors import StorageError

    try:
        return _run(s, *args)
    except KeyboardInterrupt:
        err.print(f"[yellow]sweep interrupted[/yellow]: {s.run.path} keeps the completed "
                  f"points; continue with `labctl sweep --resume {s.run.path}`")
        raise
    except StorageError as exc:
        first = exc.hint if "repair" in (exc.hint or "") else \
            "free disk space (or raise the limit)"
        raise StorageError(exc.message, hint=f"{first}; then `labctl sweep --resume "
                           f"{s.run.path}` continues the sweep") from None


def _resumed(resume: Path, nominal: bool, calibration: Path | None) -> tuple[Any, Any, bool,
                                                                         Path | None]:
    """The run to resume, its parameters, whether it swept --nominal, its calibration."""
    from labctl.core.store.reader import open_run
    from procedures.sweep import resume_state

    record = open_run(resume)
    params, _ = resume_state(record)       # refuse a bad --resume before the bench opens
    nominal = bool(record.params.get("nominal", False))
    if calibration is None and not nominal and "calibration" in record.links:
        calibration = record.links["calibration"]
    return record, params, nominal, calibration


def _run(s: Any, params: Any, completed: dict[str, Any], calibration: Path | None,
         nominal: bool, mass: float, fmt: str) -> dict[str, Any]:
    """Inside the run: path, sweep, fits, figures, results, bench state."""
    import functools

    import numpy as np

    from labctl.cli.console import err
    from procedures.friction_sweep import measure_friction
    from sim.film import film_forces

    if nominal:
        err.print("[yellow]--nominal[/yellow]: sweeping the uncalibrated Eq. 27 path")
    # the squeeze-film model with nominal air constants, at the drive frequency swept
    film = functools.partial(film_forces, stator=dict(s.loaded.config.stator),
                             freq_hz=params.freq_hz)
    bar, step = progress_bar(len(params.schedule()), "sweep",
                             done=len(completed.get("u", ())))
    with bar:
        fs = measure_friction(s.bench, s.run, s.state, params, completed, nominal=nominal,
                              calibration=calibration, film=film, mass_kg=mass,
                              progress=step)
    data, res, model = fs.data, fs.fit, fs.speed_model
    lev = res.levitation
    s.run.write_nxdata(
        "speed_curve", signal=("speed", data["speed"], "rad/s"),
        axes=[("u", data["u"], "1")],
        extra=[("spread", data["spread"], "rad/s"), ("swr_inv", data["swr_inv"], "1"),
               ("pass_index", data["pass_index"], "1"), ("steady", data["steady"], "1"),
               ("torque_model", lev.torque_nm if lev else np.full(model.shape, np.nan),
                "N m"),
               ("gap_model", lev.gap_m if lev else np.full(model.shape, np.nan), "m"),
               ("speed_fit", model, "rad/s"), ("used_in_fit", res.used, "1")],
        default=True, attrs={"figure": "Fig. 14"})
    files = s.figures(_figures(s, fmt, data, res, model))
    summ = fs.summary(str(s.run.path), [str(f) for f in files])
    s.run.set_results(summ, key=["physical.c0_Nm", "physical.c1_Nms", "physical.c2_Nms2",
                                 "points"])
    entry = fs.entry()
    if entry is not None:
        s.run.provide("friction", entry, state=s.state)
    summ["friction_stored"] = entry is not None
    return summ


def _figures(s: Any, fmt: str, data: dict[str, Any], res: Any, model: Any) -> list[Path]:
    """Fig. 14 (speed against u), Fig. 15 (speed against SWR^-1, proxy fits, drag only) and
    the physical Eq. 29 fit (torque against speed), each with the CSV of what it plots."""
    files = _speed_u(s.stem("speed-u"), fmt, data, res, model)
    files += _speed_swr(s.stem("speed-swr"), fmt, data, res)
    if res.levitation is not None and res.physical is not None:
        files += _torque_speed(s.stem("torque-speed"), fmt, data, res)
    return files


def _speed_u(stem: Path, fmt: str, data: dict[str, Any], res: Any, model: Any) -> list[Path]:
    """Fig. 14: steady speed against u, the dead zone, the Eq. 29 fit."""
    import numpy as np

    from labctl.cli import plots

    plt = plots.pyplot()
    u, w, sp = data["u"], data["speed"], data["spread"]
    passes = data["pass_index"]
    dz = res.dead_zone
    fig, ax = plt.subplots(figsize=(5.6, 4.0), dpi=150)
    if dz.u is not None:
        ax.axvspan(dz.u[0], dz.u[1], color="0.85", label="dead zone")
    for p, (mk, name) in enumerate((("o", "first pass"), ("s", "return pass"))):
        sel = passes == p
        if np.any(sel):
            ax.errorbar(u[sel], w[sel], yerr=sp[sel], fmt=mk, ms=4, capsize=2, mfc="none",
                        label=f"measured, {name}")
    if np.any(np.isfinite(model)):
        order = np.argsort(u[passes == 0])
        ax.plot(u[passes == 0][order], model[passes == 0][order], "k-", lw=1,
                label="Eq. 29 fit (film torque)")
    ax.set_xlabel("u (1)")
    ax.set_ylabel(r"steady speed $\dot\theta$ (rad/s)")
    ax.set_title("Steady rotation speed against u (Fig. 14)", fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    return plots.save(fig, stem, fmt,
                      ["u", "pass", "speed_rad_s", "spread_rad_s", "steady",
                       "fit_speed_rad_s"],
                      [u, passes, w, sp, data["steady"].astype(int), model],
                      comment="Fig. 14: steady speed against u")


def _proxy_curves(d: int, fit: Any, diag: Any, smax: float) -> list[tuple[str, Any, Any]]:
    """One direction's curves of Fig. 15 as (kind, speed, SWR^-1), each clipped to its
    range: the constrained fit to |SWR^-1| <= 1, the drag-only line to the measured
    ``smax``, the unconstrained fit (only where it is unphysical) to |SWR^-1| <= 1."""
    import numpy as np

    from procedures.friction import drag_only

    ws = d * np.linspace(0.0, fit.speed_range[1], 60)
    curves = [("fit", ws, fit(ws), 1.0)]
    a2 = fit.alpha[2]
    wd = ws if a2 <= 0 else d * np.linspace(
        0.0, min(fit.speed_range[1], float(np.sqrt(smax / a2))), 60)
    curves.append(("drag_only", wd, drag_only(fit, wd), smax))
    if diag is not None and diag.unphysical:
        wu = d * np.linspace(diag.speed_range[0], diag.speed_range[1], 60)
        curves.append(("unconstrained", wu, diag(wu), 1.0))
    out = []
    for kind, wk, xk, lim in curves:
        keep = np.abs(xk) <= lim + 1e-12
        out.append((kind, wk[keep], xk[keep]))
    return out


#: Fig. 15's curve styles: line, colour, width, legend label
_PROXY_STYLE = {
    "fit": ("-", "C1", 1.2, "fit " + r"$\alpha_0 + \alpha_1\dot\theta + \alpha_2$ sign "
            r"$\dot\theta^2$ ($\alpha_1, \alpha_2, d\,\alpha_0 \geq 0$)"),
    "drag_only": ("--", "C2", 1.2, r"drag only, $\alpha_2$ sign $\dot\theta^2$"),
    "unconstrained": (":", "0.45", 1.0, "unconstrained fit (diagnostic)"),
}


def _speed_swr(stem: Path, fmt: str, data: dict[str, Any], res: Any) -> list[Path]:
    """Fig. 15: speed against SWR^-1, the constrained proxy fits per direction, drag-only
    dashed (within the measured |SWR^-1| of that direction), and where the unconstrained
    fit is unphysical, that one dotted as a diagnostic."""
    import numpy as np

    from labctl.cli import plots

    plt = plots.pyplot()
    w = data["speed"]
    fig, ax = plt.subplots(figsize=(5.6, 4.0), dpi=150)
    used = res.used
    s = data["swr_inv"]
    ax.plot(s[used], w[used], "o", ms=4, mfc="none", label="measured (rotating)")
    if np.any(~used):
        ax.plot(s[~used], w[~used], "x", ms=4, color="0.5", label="not rotating / not steady")
    kinds, xs, ys = ["point"] * int(used.sum()), list(s[used]), list(w[used])
    free = res.proxy_unconstrained
    labelled: set[str] = set()
    for d, fit in res.proxy.items():
        if fit is None:
            continue
        mine = used & (np.sign(w) == d) & np.isfinite(s)
        # SWR^-1 is at most 1 in magnitude; the drag-only line stops at the measured range
        smax = min(1.0, float(np.max(np.abs(s[mine])))) if np.any(mine) else 1.0
        for kind, wk, xk in _proxy_curves(d, fit, free.get(d), smax):
            line, colour, lw, text = _PROXY_STYLE[kind]
            ax.plot(xk, wk, line, color=colour, lw=lw,
                    label=None if kind in labelled else text)
            labelled.add(kind)
            kinds += [f"{kind}{'+' if d > 0 else '-'}"] * wk.size
            xs += list(xk)
            ys += list(wk)
    ax.set_xlabel(r"SWR$^{-1}$ (1)")
    ax.set_ylabel(r"steady speed $\dot\theta$ (rad/s)")
    ax.set_title(r"Steady speed against SWR$^{-1}$, Eq. 29 proxy per direction (Fig. 15)",
                 fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    return plots.save(fig, stem, fmt, ["kind", "swr_inv", "speed_rad_s"],
                      [np.array(kinds), np.array(xs), np.array(ys)],
                      comment="Fig. 15: measured points, constrained proxy fits, drag-only "
                              "curves, unconstrained fits (diagnostic, where unphysical)")


def _torque_speed(stem: Path, fmt: str, data: dict[str, Any], res: Any) -> list[Path]:
    """Eq. 29 in physical units: film torque against steady speed, and the fit."""
    import numpy as np

    from labctl.cli import plots

    plt = plots.pyplot()
    w = data["speed"]
    lev, phys = res.levitation, res.physical
    fig, ax = plt.subplots(figsize=(5.6, 4.0), dpi=150)
    ok = res.used & np.isfinite(lev.torque_nm)
    # the torques are micro-newton-metres: plotted in uN m so the ticks read 75, not 0.000075
    # (the CSV keeps N m)
    ax.plot(w[ok], 1e6 * lev.torque_nm[ok], "o", ms=4, mfc="none",
            label="film torque at the levitation gap")
    wmax = float(np.max(np.abs(w[ok]))) if np.any(ok) else 1.0
    grid = np.linspace(-wmax, wmax, 201)
    grid = grid[grid != 0]
    ax.plot(grid, 1e6 * phys.torque(grid), "k-", lw=1,
            label=f"c0 = {phys.c0:.3g} N m, c1 = {phys.c1:.3g} N m s, "
                  f"c2 = {phys.c2:.3g} N m s$^2$")
    ax.set_xlabel(r"steady speed $\dot\theta$ (rad/s)")
    ax.set_ylabel(r"torque M ($\mu$N m)")
    ax.set_title("Eq. 29 in physical units", fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    return plots.save(fig, stem, fmt,
                      ["speed_rad_s", "torque_Nm", "gap_m", "fit_torque_Nm"],
                      [w[ok], lev.torque_nm[ok], lev.gap_m[ok], phys.torque(w[ok])],
                      comment="Eq. 29: film torque against steady speed")


def _print(summ: dict[str, Any]) -> None:
    from labctl.cli.console import err

    dz = summ.get("dead_zone_u")
    err.print("dead zone: " + (f"u in [{dz[0]:+.3f}, {dz[1]:+.3f}] (+- "
                               f"{summ['dead_zone']['resolution_u']:.3f})" if dz else "none "
                               "found on this grid"))
    def coefs(f: dict[str, Any]) -> str:
        bound = set(f.get("at_bound") or ())
        return ", ".join(f"{n} = {f[n]:.4g}" + (f"{unit} (at the bound)" if n in bound else
                                                 f" +- {f[n + '_sigma']:.2g}{unit}")
                         for n, unit in (("alpha0", ""), ("alpha1", " s"),
                                         ("alpha2", " s^2")))

    free = summ.get("proxy_unconstrained") or {}
    for d, f in summ["proxy"].items():
        if f:
            err.print(f"SWR^-1 fit, direction {d}: {coefs(f)} ({f['points']} points)")
        u = free.get(d)
        if u and u.get("sign_differs"):
            err.print(f"  [yellow]unconstrained (diagnostic)[/yellow]: {coefs(u)}")
    p = summ.get("physical")
    if p:
        err.print(f"[bold]Eq. 29: c0 = {p['c0_Nm']:.4g} +- {p['c0_sigma_Nm']:.2g} N m, "
                  f"c1 = {p['c1_Nms']:.4g} +- {p['c1_sigma_Nms']:.2g} N m s, "
                  f"c2 = {p['c2_Nms2']:.4g} +- {p['c2_sigma_Nms2']:.2g} N m s^2[/bold]"
                  + (" (stored as the bench's friction)" if summ.get("friction_stored")
                     else ""))
    span = summ.get("gap_range_m")
    if span:
        err.print(f"levitation gap (film model, rotor {summ.get('rotor_mass_kg')} kg): "
                  f"{span[0] * 1e6:.1f}..{span[1] * 1e6:.1f} um along the swept u")
    for note in summ.get("notes", []):
        err.print(f"[yellow]note[/yellow]: {note}")
    for f in summ.get("figures", []):
        err.print(f"figure: {f}")


def register(app: typer.Typer) -> None:
    app.command("sweep")(guarded(sweep_command))
