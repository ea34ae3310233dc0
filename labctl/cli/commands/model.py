"""``labctl map`` and ``labctl path``: the analytic wave model of section 3 (Figs. 5-9)."""

from __future__ import annotations

from pathlib import Path

import typer

from labctl.cli.commands.common import (
    FIGURE_FORMAT_OPTION,
    JSON_OPTION,
    OUT_OPTION,
    figure_stem,
    parse_floats,
    start_run,
)
from labctl.cli.commands.guard import guarded

MODEL_BENCH = {
    "model": "plain modal model: equal modal receptances, (C, S) = (Q_c, Q_s) of unit forces",
}

K_OPTION = typer.Option(11, "--k", help="Wavenumber (nodal diameters) of the working mode.")
N_OPTION = typer.Option(3, "--n", help="Number of equally spaced actuators (maps need 3).")
GAINS_OPTION = typer.Option(None, "--gains", help="Actuator gains g_r, e.g. 1,0.8,0.6 "
                            "(default: all 1).", show_default=False)
LAGS_OPTION = typer.Option(None, "--phase-lags-deg", help="Actuator phase lags in degrees, "
                           "e.g. 0,10,-5 (same meaning as the emulator's phase_lags_deg).",
                           show_default=False)
LINE_OPTION = typer.Option(None, "--line", help="Control line s2,c2,s3,c3 of the Eq. 28 form "
                           "phi2 = (s2 u + c2) pi, phi3 = (-s3 u + c3) pi (default: Eq. 27).",
                           show_default=False)


def _model_inputs(k: int, n: int, gains: str | None, lags: str | None):
    import numpy as np

    from labctl.core.errors import InputError
    from labctl.core.waves import check_wavenumber

    check_wavenumber(n, k)
    if n != 3:
        raise InputError(f"--n {n}: phase maps and control lines are defined over the phases "
                         "(phi2, phi3) of exactly three actuators",
                         hint="the wave model itself (labctl.core.waves) supports any n >= 3")
    g = parse_floats(gains, "--gains", n) if gains else [1.0] * n
    if any(v <= 0 for v in g):
        raise InputError(f"--gains {gains!r}: every gain must be > 0",
                         hint="with a dead actuator the travelling-wave points become lines, "
                         "not points; model a weak one instead (e.g. 0.05)")
    lag_deg = parse_floats(lags, "--phase-lags-deg", n) if lags else [0.0] * n
    return tuple(g), tuple(float(np.deg2rad(v)) for v in lag_deg), lag_deg


def _line(text: str | None):
    from labctl.core.wavemap import EQ27, Line

    return Line.parse(text) if text else EQ27


def _line_dict(line) -> dict:
    return {"s2": line.s2, "c2": line.c2, "s3": line.s3, "c3": line.c3}


def _line_label(line) -> str:
    from labctl.core.wavemap import EQ27

    if line == EQ27:
        return "Eq. 27 path"
    return (f"line phi2 = ({line.s2:.4g} u + {line.c2:.4g}) pi, "
            f"phi3 = (-{line.s3:.4g} u + {line.c3:.4g}) pi")


def _minima_rows(minima) -> list[dict]:
    return [{"phi2": m.phi2, "phi3": m.phi3, "phi2_over_pi": m.phi2 / 3.141592653589793,
             "phi3_over_pi": m.phi3 / 3.141592653589793, "twr": m.twr,
             "direction": m.direction, "amplitude": m.amplitude, "strong": m.strong}
            for m in minima]


def map_command(
    k: int = K_OPTION,
    n: int = N_OPTION,
    gains: str | None = GAINS_OPTION,
    phase_lags_deg: str | None = LAGS_OPTION,
    resolution: int = typer.Option(181, "--resolution", help="Grid points per phase axis."),
    line: str | None = LINE_OPTION,
    out: Path = OUT_OPTION,
    figure_format: str = FIGURE_FORMAT_OPTION,
    json_out: bool = JSON_OPTION,
) -> None:
    """TWR and amplitude maps over (phi2, phi3) (Figs. 5, 6, 8) with the travelling-wave points.

    The minima (TWR = 0 points) are located exactly, not as the best grid cell.
    """
    import numpy as np

    from labctl.cli import plots
    from labctl.cli.console import emit_json
    from labctl.core.wavemap import compute_map, find_minima, path_profile

    fmt = plots.check_format(figure_format)
    g, lags, lag_deg = _model_inputs(k, n, gains, phase_lags_deg)
    ctl = _line(line)
    tmap = compute_map(k, gains=g, phase_lags=lags, resolution=resolution)
    minima = find_minima(k, gains=g, phase_lags=lags)
    prof = path_profile(k, line=ctl, gains=g, phase_lags=lags)
    params = {"k": k, "n": n, "gains": list(g), "phase_lags_rad": list(lags),
              "resolution": resolution, "line": _line_dict(ctl)}
    rows = _minima_rows(minima)
    run = start_run(out, "map", params, MODEL_BENCH)
    with run:
        files = _write_map(run, fmt, tmap, minima, prof, ctl, k, g, lag_deg)
        i_best = np.unravel_index(np.nanargmin(tmap.twr), tmap.twr.shape)
        summary = {
            "procedure": "map", "k": k, "n": n, "gains": list(g), "phase_lags_rad": list(lags),
            "resolution": resolution, "minima": rows,
            "grid_min_twr": float(tmap.twr[i_best]),
            "line": _line_dict(ctl),
            "line_twr_at": {"-1": float(prof.twr[0]), "1": float(prof.twr[-1])},
            "amplitude_measure": "peak a = |A_f| + |A_b| for unit actuator forces",
            "run_file": str(run.path), "figures": [str(f) for f in files],
        }
        run.set_results(summary, key=["grid_min_twr", "line_twr_at.-1", "line_twr_at.1"])
    if json_out:
        emit_json(summary)
    else:
        _print_map(rows, prof, ctl, k, files)


def _write_map(run, fmt: str, tmap, minima, prof, ctl, k: int, g, lag_deg) -> list[Path]:
    """The TWR map and the path as NXdata; TWR and amplitude map figures (Figs. 5, 6, 8)."""
    from labctl.cli import plots
    from labctl.cli.commands.common import add_figures

    run.write_nxdata("twr_map", signal=("twr", tmap.twr, "1"),
                     axes=[("phi2", tmap.phi2, "rad"), ("phi3", tmap.phi3, "rad")],
                     extra=[("amplitude", tmap.amplitude, "1"),
                            ("swr_inv", tmap.swr_inv, "1"), ("rms", tmap.rms, "1")],
                     default=True, attrs={"index_order": "[i_phi2, i_phi3]"})
    run.write_nxdata("path", signal=("twr", prof.twr, "1"), axes=[("u", prof.u, "1")],
                     extra=[("phi2", prof.phi2, "rad"), ("phi3", prof.phi3, "rad"),
                            ("amplitude", prof.peak, "1")])
    pts = [(m.phi2, m.phi3, f"{m.direction:+d} {'strong' if m.strong else 'weak'}")
           for m in minima]
    dashed = [(prof.phi2, prof.phi3, _line_label(ctl))]
    files = plots.phase_map(figure_stem(run, "twr-map"), fmt, tmap.phi2, tmap.phi3,
                            tmap.twr, label="TWR (1)", vmin=0, vmax=1, paths=dashed,
                            points=pts, title=f"TWR, k = {k}, gains {list(g)}, lags "
                            f"{lag_deg} deg")
    files += plots.phase_map(figure_stem(run, "amplitude-map"), fmt, tmap.phi2, tmap.phi3,
                             tmap.amplitude, label="peak amplitude a (normalised)",
                             paths=dashed, points=pts, cmap="magma",
                             title=f"Peak amplitude |A_f|+|A_b|, k = {k}, unit forces")
    return add_figures(run, files)


def _print_map(rows: list[dict], prof, ctl, k: int, files: list[Path]) -> None:
    from rich.table import Table

    from labctl.cli.console import err

    table = Table(title=f"Travelling-wave points (TWR minima), k = {k}")
    for col in ("phi2/pi", "phi3/pi", "TWR", "direction", "amplitude", ""):
        table.add_column(col, justify="right")
    for m in rows:
        table.add_row(f"{m['phi2_over_pi']:.4f}", f"{m['phi3_over_pi']:.4f}", f"{m['twr']:.2e}",
                      f"{m['direction']:+d}", f"{m['amplitude']:.3f}",
                      "strong" if m["strong"] else "weak")
    err.print(table)
    err.print(f"{_line_label(ctl)}: TWR at u = -1: {prof.twr[0]:.3f}, "
              f"at u = +1: {prof.twr[-1]:.3f}")
    for f in files:
        err.print(f"figure: {f}")


def path_command(
    k: int = K_OPTION,
    n: int = N_OPTION,
    gains: str | None = GAINS_OPTION,
    phase_lags_deg: str | None = LAGS_OPTION,
    line: str | None = LINE_OPTION,
    points: int = typer.Option(201, "--points", help="Samples of u in [-1, 1]."),
    out: Path = OUT_OPTION,
    figure_format: str = FIGURE_FORMAT_OPTION,
    json_out: bool = JSON_OPTION,
) -> None:
    """TWR(u), SWR^-1(u) and amplitude change along Eq. 27 or an Eq. 28 line (Figs. 7, 9).

    Amplitudes: peak a = |A_f| + |A_b| (the ellipse's semi-major axis) and RMS
    sqrt(|A_f|^2 + |A_b|^2); changes are in % of their value at u = 0.
    """
    from labctl.cli import plots
    from labctl.cli.console import emit_json
    from labctl.core.errors import InputError
    from labctl.core.wavemap import path_profile, path_summary

    fmt = plots.check_format(figure_format)
    if not 3 <= points <= 100001:
        raise InputError(f"--points {points}: must be between 3 and 100001")
    g, lags, lag_deg = _model_inputs(k, n, gains, phase_lags_deg)
    ctl = _line(line)
    prof = path_profile(k, line=ctl, gains=g, phase_lags=lags, points=points)
    params = {"k": k, "n": n, "gains": list(g), "phase_lags_rad": list(lags), "points": points,
              "line": _line_dict(ctl)}
    run = start_run(out, "path", params, MODEL_BENCH)
    with run:
        title = f"{_line_label(ctl)}, k = {k}, gains {list(g)}, lags {lag_deg} deg"
        files = _write_path(run, fmt, prof, k, title)
        summary = {
            "procedure": "path", "k": k, "n": n, "gains": list(g),
            "phase_lags_rad": list(lags), "line": _line_dict(ctl), **path_summary(prof),
            "amplitude_measures": "peak a = |A_f|+|A_b|; rms = sqrt(|A_f|^2+|A_b|^2); "
                                  "change in % of the value at u = 0",
            "run_file": str(run.path), "figures": [str(f) for f in files],
        }
        run.set_results(summary, key=["twr_at.-1", "twr_at.1", "min_twr"])
    if json_out:
        emit_json(summary)
    else:
        _print_path(prof, summary, ctl, k, files)


def _write_path(run, fmt: str, prof, k: int, title: str) -> list[Path]:
    """The path as the run's default NXdata; TWR / SWR^-1 and amplitude figures (Figs. 7, 9)."""
    from labctl.cli import plots
    from labctl.cli.commands.common import add_figures
    from labctl.core.wavemap import EQ27, path_profile

    run.write_nxdata("path", signal=("twr", prof.twr, "1"), axes=[("u", prof.u, "1")],
                     extra=[("swr_inv", prof.swr_inv, "1"), ("phi2", prof.phi2, "rad"),
                            ("phi3", prof.phi3, "rad"), ("peak", prof.peak, "1"),
                            ("rms", prof.rms, "1"),
                            # stored as fractions: SI has no percent
                            ("peak_change", prof.peak_change_pct / 100, "1"),
                            ("rms_change", prof.rms_change_pct / 100, "1")],
                     default=True)
    ideal = path_profile(k, line=EQ27, u=prof.u)  # Fig. 7a, the ideal bench, to compare
    files = plots.curves(figure_stem(run, "twr-swr"), fmt, prof.u,
                         [(prof.twr, "TWR"), (ideal.twr, "TWR, ideal bench on Eq. 27"),
                          (prof.swr_inv, "SWR^-1"),
                          (ideal.swr_inv, "SWR^-1, ideal bench on Eq. 27")],
                         xlabel="u (1)", ylabel="ratio (1)", title=title,
                         panels=[0, 0, 1, 1], styles=["-", "--", "-", "--"],
                         panel_labels=["TWR (1)", "SWR$^{-1}$ (1)"])
    files += plots.curves(figure_stem(run, "amplitude"), fmt, prof.u,
                          [(prof.peak_change_pct, "peak a"), (prof.rms_change_pct, "RMS")],
                          xlabel="u (1)", ylabel="amplitude change vs u = 0 (%)",
                          title=title, styles=["-", "--"])
    return add_figures(run, files)


def _print_path(prof, summary: dict, ctl, k: int, files: list[Path]) -> None:
    import numpy as np
    from rich.table import Table

    from labctl.cli.console import err

    table = Table(title=f"Along {_line_label(ctl)}, k = {k}")
    for col in ("u", "phi2/pi", "phi3/pi", "TWR", "SWR^-1", "peak a", "rms"):
        table.add_column(col, justify="right")
    for u in (-1.0, -0.5, 0.0, 0.5, 1.0):
        i = int(np.argmin(np.abs(prof.u - u)))
        table.add_row(f"{prof.u[i]:+.2f}", f"{prof.phi2[i] / np.pi:.4f}",
                      f"{prof.phi3[i] / np.pi:.4f}", f"{prof.twr[i]:.4f}",
                      f"{prof.swr_inv[i]:+.4f}", f"{prof.peak[i]:.4f}", f"{prof.rms[i]:.4f}")
    err.print(table)
    err.print(f"peak amplitude change: {summary['peak_change_pct']['min']:+.1f}% .. "
              f"{summary['peak_change_pct']['max']:+.1f}%; RMS: "
              f"{summary['rms_change_pct']['min']:+.1f}% .. "
              f"{summary['rms_change_pct']['max']:+.1f}% (vs u = 0)")
    for f in files:
        err.print(f"figure: {f}")


def register(app: typer.Typer) -> None:
    app.command("map")(guarded(map_command))
    app.command("path")(guarded(path_command))
