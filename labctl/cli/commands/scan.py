"""``labctl scan FILE...`` (process vibrometer scans) and ``labctl scan synth`` (make one).

``labctl scan FILE...`` is short for ``labctl scan process FILE...``: the group sends anything
that is not a sub-command name to ``process``. Top level imports only typer and the standard
library (CLI start-up); numpy, pyuff, h5py and matplotlib load inside the command bodies.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer
from typer.core import TyperGroup

from labctl.cli.commands.common import (
    BENCH_OPTION,
    FIGURE_FORMAT_OPTION,
    JSON_OPTION,
    OUT_OPTION,
    figure_stem,
    parse_floats,
    start_run,
)
from labctl.cli.commands.guard import guarded

_DEFAULT = "process"


class _ScanGroup(TyperGroup):
    """A group whose default sub-command is ``process``: ``scan FILE...`` == ``scan process
    FILE...`` (a file literally named like a sub-command needs a path, e.g. ``./synth``)."""

    def parse_args(self, ctx: Any, args: list[str]) -> list[str]:
        if args and args[0] not in self.commands and args[0] not in ("-h", "--help"):
            args = [_DEFAULT, *args]
        return super().parse_args(ctx, args)


app = typer.Typer(
    cls=_ScanGroup,
    no_args_is_help=True,
    add_completion=False,
    context_settings={"help_option_names": ["-h", "--help"]},
    help="Laser-vibrometer scans (section 4.2.1, Figs. 11-13): `labctl scan FILE... [OPTIONS]` "
    "processes UFF 58 / CSV exports into TWR, SWR^-1, direction and modal purity per radius "
    "(same as `labctl scan process`); `labctl scan synth -o FILE` writes a synthetic scan "
    "with planted truth.",
)


def _geometry(bench_cfg: Any, centre: str | None, theta0_deg: float | None,
              clockwise: bool) -> Any:
    import math

    from procedures.scan import Geometry

    st = bench_cfg.stator
    if centre is not None:
        c = tuple(parse_floats(centre, "--centre", 2))
    else:
        # A bench file may state the centre and angle reference (keys the bench schema may
        # grow); the default is the coordinate origin and theta0 = 0.
        c = tuple(st.get("scan_centre_m", (0.0, 0.0)))
    th0 = theta0_deg if theta0_deg is not None else float(st.get("scan_theta0_deg", 0.0))
    return Geometry(centre=(float(c[0]), float(c[1])), theta0=math.radians(th0),
                    r_in=float(st["r_in_m"]), r_out=float(st["r_out_m"]), clockwise=clockwise)


def model_text(ln: Any, gains: list[float], lags_rad: list[float]) -> str:
    """The wave model's parameters as printed by `scan` and `scan synth` alike."""
    import math

    return (f"line s2,c2,s3,c3 = {ln.s2:.4g},{ln.c2:.4g},{ln.s3:.4g},{ln.c3:.4g} (pi), "
            f"gains {','.join(f'{v:g}' for v in gains)}, phase lags "
            f"{','.join(f'{math.degrees(v):g}' for v in lags_rad)} deg")


def _significant(rf: Any) -> bool:
    import math

    return math.isfinite(rf.swr_inv_sigma) and abs(rf.swr_inv) > 3 * rf.swr_inv_sigma


def _fmt(v: Any, spec: str) -> str:
    import math

    return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else \
        format(v, spec)


PROCESS_U = typer.Option(None, "--u", help="Control value u of each setting, in file "
                         "order, e.g. -1,-0.5,0,0.5,1 (default: the u the files "
                         "state, e.g. 'u=0.5' in UFF ID line 4).", show_default=False)
PROCESS_CENTRE = typer.Option(None, "--centre", help="Ring centre X,Y in the scan's "
                              "coordinates (m). Default: origin.", show_default=False)
PROCESS_THETA0_DEG = typer.Option(None, "--theta0-deg", help="Scan-coordinate "
                                  "angle of actuator 1 (deg, counter-clockwise "
                                  "from +x about +z). Default 0.",
                                  show_default=False)
PROCESS_CLOCKWISE = typer.Option(False, "--clockwise", help="The scan's +z points away "
                                 "from the rotor side: theta runs clockwise in its "
                                 "coordinates (mirrors every direction).")
PROCESS_FREQ = typer.Option(None, "--freq", help="Drive frequency (Hz). Default: "
                            "from the file or estimated from the data.",
                            show_default=False)
PROCESS_K = typer.Option(None, "--k", help="Working wavenumber (default: the "
                         "bench's stator.k).", show_default=False)
PROCESS_WINDOW = typer.Option(None, "--window", help="Window of spectrum data if the "
                              "file does not name it: hann, flattop or rect.",
                              show_default=False)
PROCESS_RADIUS_TOL = typer.Option(0.5e-3, "--radius-tol", help="Radius jump (m) that "
                                  "starts a new scan radius.")
PROCESS_DROP_OFF_ANNULUS = typer.Option(False, "--drop-off-annulus", help="Ignore points "
                                        "off the annulus (warning) instead of refusing.")
PROCESS_LINE = typer.Option(None, "--line", help="Control line s2,c2,s3,c3 (units "
                            "of pi) for the model comparison (default Eq. 27).",
                            show_default=False)
PROCESS_GAINS = typer.Option(None, "--gains", help="Actuator gains for the model "
                             "comparison (default: the emulated bench's, as `scan synth` "
                             "uses, else 1,1,1).", show_default=False)
PROCESS_LAGS = typer.Option(None, "--phase-lags-deg", help="Actuator phase lags in deg for "
                            "the model comparison (default: the emulated bench's, else 0).",
                            show_default=False)


def process_command(
    files: list[Path] = typer.Argument(..., help="Scan files (UFF 58 or CSV), one per "
                                       "actuator-phase setting, or one holding several.",
                                       show_default=False),
    u: str | None = PROCESS_U,
    centre: str | None = PROCESS_CENTRE,
    theta0_deg: float | None = PROCESS_THETA0_DEG,
    clockwise: bool = PROCESS_CLOCKWISE,
    freq: float | None = PROCESS_FREQ,
    k: int | None = PROCESS_K,
    window: str | None = PROCESS_WINDOW,
    radius_tol: float = PROCESS_RADIUS_TOL,
    drop_off_annulus: bool = PROCESS_DROP_OFF_ANNULUS,
    line: str | None = PROCESS_LINE,
    gains: str | None = PROCESS_GAINS,
    phase_lags_deg: str | None = PROCESS_LAGS,
    bench: Path | None = BENCH_OPTION,
    out: Path = OUT_OPTION,
    figure_format: str = FIGURE_FORMAT_OPTION,
    json_out: bool = JSON_OPTION,
) -> None:
    """Process vibrometer scans: per radius the wavenumber spectrum, A_f, A_b, TWR, SWR^-1,
    direction and contamination; across settings TWR(u) against the model (Fig. 13).

    `labctl scan FILE...` is the same command.
    """
    from labctl.cli import plots
    from labctl.cli.console import emit_json, warn
    from labctl.core.config import resolve_bench
    from procedures.scan import data_unit, process_paths, summary

    fmt = plots.check_format(figure_format)
    loaded = resolve_bench(bench)
    cfg = loaded.config
    kk = _check_process_options(cfg, k, window, freq, radius_tol)
    geom = _geometry(cfg, centre, theta0_deg, clockwise)
    uu = parse_floats(u, "--u") if u else None
    ln, g, lags = _model(loaded, line, gains, phase_lags_deg)
    res = process_paths(files, k=kk, geometry=geom, u=uu, freq_hz=freq,
                        nominal_hz=float(cfg.stator["nominal_freq_Hz"]), radius_tol=radius_tol,
                        drop_off_annulus=drop_off_annulus, window=window, line=ln, gains=g,
                        phase_lags=lags)
    summ = summary(res)
    params = {"files": [str(f) for f in files], "u": uu, "k": kk,
              "centre_m": list(geom.centre), "theta0_rad": geom.theta0, "freq_Hz": freq,
              "radius_tol_m": radius_tol, "line": {"s2": ln.s2, "c2": ln.c2, "s3": ln.s3,
                                                   "c3": ln.c3}, "gains": g, "phase_lags_rad": lags}
    unit = data_unit(res)
    run = start_run(out, "scan", params, cfg.describe())
    with run:
        files_out = _write(run, fmt, res, unit, kk, ln, g)
        summ["run_file"] = str(run.path)
        summ["figures"] = [str(f) for f in files_out]
        run.set_results(summ)
    for w in res.warnings:
        warn(w)
    if json_out:
        emit_json(summ)
    else:
        _print_process(res, summ, unit, kk, ln, g, files_out)


def _model(loaded: Any, line: str | None, gains: str | None, lags_deg: str | None
           ) -> tuple[Any, list[float], list[float]]:
    """The model comparison's line, gains and lags (rad): the options, else the defaults
    `scan synth` plants (Eq. 27, the emulated bench's actuators)."""
    import math

    from labctl.core.wavemap import EQ27, Line

    g, lag = _actuators(loaded, gains, lags_deg)
    return (Line.parse(line) if line else EQ27), g, [math.radians(v) for v in lag]


def _check_process_options(cfg: Any, k: int | None, window: str | None, freq: float | None,
                           radius_tol: float) -> int:
    """Refuse bad options (InputError); returns the working wavenumber."""
    import math

    from labctl.core.errors import InputError
    from labctl.core.waves import check_wavenumber

    kk = int(cfg.stator["k"]) if k is None else k
    check_wavenumber(int(cfg.stator["n"]), kk)
    if window is not None and window not in ("hann", "flattop", "rect"):
        raise InputError(f"--window {window!r}: use hann, flattop or rect")
    if freq is not None and not (math.isfinite(freq) and freq > 0):
        raise InputError(f"--freq {freq}: must be a positive frequency in Hz")
    if not radius_tol > 0:
        raise InputError(f"--radius-tol {radius_tol}: must be > 0 (m)")
    return kk


def _write(run: Any, fmt: str, res: Any, unit: str, kk: int, ln: Any, g: list[float]
           ) -> list[Path]:
    """The run's data and figures (surface, circumference, complex plane, TWR(u) for several
    u)."""
    from labctl.cli import scanplots
    from labctl.cli.commands.common import add_figures
    from procedures.scan import write_result

    write_result(run, res, unit)
    files_out = scanplots.surface_figure(figure_stem(run, "surface"), fmt, res.settings,
                                         unit)
    files_out += scanplots.circumference_figure(figure_stem(run, "circumference"), fmt,
                                                res.settings, unit)
    files_out += scanplots.complex_plane_figure(figure_stem(run, "complex-plane"), fmt,
                                                res.settings, unit)
    if len(res.settings) > 1 and all(s.u is not None for s in res.settings):
        files_out += scanplots.twr_u_figure(
            figure_stem(run, "twr-u"), fmt, res.settings, res.model,
            title=f"TWR(u), SWR$^{{-1}}$(u), k = {kk}; model on line "
            f"{ln.s2:.3g},{ln.c2:.3g},{ln.s3:.3g},{ln.c3:.3g}, gains "
            f"{','.join(f'{v:g}' for v in g)}")
    return add_figures(run, files_out)


def _print_process(res: Any, summ: dict, unit: str, kk: int, ln: Any, g: list[float],
                   files_out: list[Path]) -> None:
    from labctl.cli.console import err

    for i, s in enumerate(res.settings):
        err.print(f"setting {i}: {s.file}" + (f" [{s.label}]" if s.label else "")
                  + f", {s.kind} data, f = {_fmt(s.freq_hz, '.2f')} Hz ({s.freq_source})")
    err.print(_ring_table(res, unit, kk))
    err.print("k* = dominant wavenumber; dir in () = not significant (standing within 3 "
              "sigma); cont% = RMS share of the response outside |m| = k (noise floor in the "
              "JSON); ellTWR = direct ellipse fit (cross-check only)")
    if res.model is not None:
        from rich.table import Table

        m = summ["model"]
        err.print("model: " + model_text(ln, m["gains"], m["phase_lags_rad"]))
        mt = Table(title="Measured against the model")
        for col in ("u", "TWR meas.", "TWR model", "SWR^-1 meas.", "SWR^-1 model"):
            mt.add_column(col, justify="right")
        for row in summ["model"]["comparison"]:
            mt.add_row(f"{row['u']:+.3g}", _fmt(row["twr_measured"], ".4f"),
                       _fmt(row["twr_model"], ".4f"), _fmt(row["swr_inv_measured"], "+.4f"),
                       _fmt(row["swr_inv_model"], "+.4f"))
        err.print(mt)
    for f in files_out:
        err.print(f"figure: {f}")


def _ring_table(res: Any, unit: str, kk: int) -> Any:
    """Per setting and radius: k*, |A_f|, |A_b|, TWR, SWR^-1, direction, contamination."""
    from rich import box
    from rich.table import Table

    scale, alab = (1e6, "um") if unit == "m" else (1.0, unit)
    table = Table(title=f"Per radius, k = {kk} (TWR 0 = travelling, 1 = standing)",
                  box=box.SIMPLE_HEAD, padding=(0, 1), pad_edge=False,
                  collapse_padding=True)
    for col in ("u/set", "r mm", "k*", f"|Af| {alab}", f"|Ab| {alab}", "TWR", "+-",
                "SWR^-1", "dir", "cont%", "ellTWR"):
        table.add_column(col, justify="right")
    for i, s in enumerate(res.settings):
        tag = _fmt(s.u, "+.3g") if s.u is not None else f"#{i}"
        for rf in s.rings:
            table.add_row(tag, f"{1e3 * rf.radius:.1f}",
                          str(rf.k_dominant), f"{scale * abs(rf.A_f):.3g}",
                          f"{scale * abs(rf.A_b):.3g}", f"{rf.twr:.4f}",
                          _fmt(rf.twr_sigma, ".4f"), f"{rf.swr_inv:+.3f}",
                          f"{rf.direction:+d}" if _significant(rf) else f"({rf.direction:+d})",
                          f"{rf.contamination_pct:.2f}",
                          _fmt(rf.ellipse.twr if rf.ellipse else None, ".3f"))
        table.add_row(tag, "all", "", "", "", f"{s.twr:.4f}",
                      _fmt(s.twr_sigma, ".4f"), f"{s.swr_inv:+.3f}",
                      f"{s.direction:+d}" if _significant(s) else f"({s.direction:+d})",
                      "", "", style="bold", end_section=True)
    return table


SYNTH_OUTPUT = typer.Option(..., "-o", "--output", help="Output file (.uff, or .csv for "
                            "the CSV format).", show_default=False)
SYNTH_U = typer.Option("0", "--u", help="Control values, one setting each, e.g. "
                       "-1,-0.5,0,0.5,1 (phases from --line).")
SYNTH_PHASES = typer.Option(None, "--phases", help="Drive phases phi2,phi3 in "
                            "units of pi per setting, ';'-separated, instead of "
                            "--u, e.g. '1.333,0.667;0.667,1.333'.",
                            show_default=False)
SYNTH_LINE = typer.Option(None, "--line", help="Control line s2,c2,s3,c3 (units "
                          "of pi; default Eq. 27).", show_default=False)
SYNTH_GAINS = typer.Option(None, "--gains", help="Actuator gains (default: the "
                           "emulated bench's, else 1,1,1).", show_default=False)
SYNTH_PHASE_LAGS_DEG = typer.Option(None, "--phase-lags-deg", help="Actuator phase "
                                    "lags in deg (default: the emulated bench's).",
                                    show_default=False)
SYNTH_K = typer.Option(None, "--k", help="Wavenumber (default: the bench's).",
                       show_default=False)
SYNTH_NOISE = typer.Option(0.01, "--noise", help="Standard error of each point's "
                           "complex amplitude relative to the peak amplitude.")
SYNTH_CONTAMINATION = typer.Option(None, "--contamination", help="Other "
                                   "wavenumbers m:relative amplitude, e.g. "
                                   "'10:0.05,-12:0.03' (m > 0 toward +theta).",
                                   show_default=False)
SYNTH_KIND = typer.Option("time", "--kind", help="time, frf, cross, spectrum, auto or "
                          "phasor (CSV).")
SYNTH_QUANTITY = typer.Option("velocity", "--quantity", help="velocity, displacement or "
                              "acceleration.")
SYNTH_AMPLITUDE = typer.Option(1e-6, "--amplitude", help="Modal amplitude (m) per unit "
                               "normalised force.")
SYNTH_FREQ = typer.Option(None, "--freq", help="Drive frequency (Hz; default: "
                          "the bench's nominal).", show_default=False)
SYNTH_CENTRE = typer.Option("0,0", "--centre", help="Ring centre X,Y in scan coordinates "
                            "(m).")
SYNTH_SPLIT = typer.Option(False, "--split", help="One file per setting "
                           "(<stem>-<i><ext>) instead of one holding all.")
SYNTH_CALIBRATED = typer.Option(False, "--calibrated", help="Scan the emulator's true "
                                "surface driven along the bench's current calibration (the "
                                "bench state under --out) at each --u, instead of the wave "
                                "model on --line (emulated benches only).")
SYNTH_NODE_DATASET = typer.Option(15, "--node-dataset", help="UFF node dataset: 15 or "
                                  "2411.")


def synth_command(
    output: Path = SYNTH_OUTPUT,
    u: str = SYNTH_U,
    phases: str | None = SYNTH_PHASES,
    line: str | None = SYNTH_LINE,
    gains: str | None = SYNTH_GAINS,
    phase_lags_deg: str | None = SYNTH_PHASE_LAGS_DEG,
    k: int | None = SYNTH_K,
    radii: str = typer.Option("0.055,0.0625,0.07", "--radii", help="Scan radii (m)."),
    points: int = typer.Option(48, "--points", help="Points per radius before dropping."),
    dropped: int = typer.Option(3, "--dropped", help="Points dropped at random per radius."),
    arc_deg: float = typer.Option(360.0, "--arc-deg", help="Angular extent of the scan."),
    noise: float = SYNTH_NOISE,
    contamination: str | None = SYNTH_CONTAMINATION,
    kind: str = SYNTH_KIND,
    quantity: str = SYNTH_QUANTITY,
    amplitude: float = SYNTH_AMPLITUDE,
    freq: float | None = SYNTH_FREQ,
    centre: str = SYNTH_CENTRE,
    theta0_deg: float = typer.Option(0.0, "--theta0-deg", help="Scan angle of actuator 1."),
    split: bool = SYNTH_SPLIT,
    node_dataset: int = SYNTH_NODE_DATASET,
    seed: int = typer.Option(0, "--seed", help="Random seed."),
    calibrated: bool = SYNTH_CALIBRATED,
    bench: Path | None = BENCH_OPTION,
    out: Path = OUT_OPTION,
    json_out: bool = JSON_OPTION,
) -> None:
    """Write a synthetic scan of the modelled ring with planted truth (UFF 58 or CSV)."""
    import math

    from labctl.cli.calscan import calibrated_scan
    from labctl.cli.console import emit_json
    from labctl.core.config import resolve_bench
    from labctl.core.errors import InputError
    from labctl.core.wavemap import EQ27, Line
    from sim.scan_synth import SynthSpec, synth_summary, synthesize, write_scan

    loaded = resolve_bench(bench)
    st, (g, lag) = loaded.config.stator, _actuators(loaded, gains, phase_lags_deg)
    ph = _phases(phases) if phases else None
    if node_dataset not in (15, 2411):
        raise InputError(f"--node-dataset {node_dataset}: use 15 or 2411")
    c = parse_floats(centre, "--centre", 2)
    spec = SynthSpec(
        k=int(st["k"]) if k is None else k, u=tuple(parse_floats(u, "--u")), phases=ph,
        line=Line.parse(line) if line else EQ27, gains=tuple(g),
        phase_lags=tuple(math.radians(v) for v in lag), amplitude_m=amplitude,
        radii=tuple(parse_floats(radii, "--radii")), points_per_ring=points, dropped=dropped,
        arc=math.radians(arc_deg), centre=(c[0], c[1]), theta0=math.radians(theta0_deg),
        noise=noise, contamination=_contamination(contamination) if contamination else {},
        kind=kind, quantity=quantity,
        freq_hz=float(st["nominal_freq_Hz"]) if freq is None else freq, seed=seed)
    scan = calibrated_scan(loaded, out, list(spec.u), spec) if calibrated else synthesize(spec)
    written = write_scan(scan, output, split=split, node_dataset=node_dataset)
    summ = synth_summary(scan, written, g, lag)
    if json_out:
        emit_json(summ)
    else:
        _print_synth(summ, None if calibrated else model_text(spec.line, g, list(spec.phase_lags)))


def _print_synth(summ: dict, model: str | None) -> None:
    from labctl.cli.console import err

    for p in summ["files"]:
        err.print(f"wrote {p}")
    err.print(f"planted model: {model}" if model else "planted: the emulator's true surface "
              "along the bench's calibration")
    for t in summ["truth"]:
        err.print(f"  u = {t['u']}: TWR {t['twr']:.4f}, SWR^-1 {t['swr_inv']:+.4f}, "
                  f"direction {t['direction']:+d}")


def _actuators(loaded: Any, gains: str | None, lags: str | None
               ) -> tuple[list[float], list[float]]:
    """Actuator gains and lags (deg): the options, else the emulated bench's, else ideal."""
    from sim.scan_synth import bench_actuators

    emu_gains, emu_lags = bench_actuators(loaded.emulator.params if loaded.emulator else None)
    g = parse_floats(gains, "--gains", 3) if gains else emu_gains
    lag = parse_floats(lags, "--phase-lags-deg", 3) if lags else emu_lags
    return g, lag


def _phases(text: str) -> list[tuple[float, float]]:
    """``--phases 'p2,p3;p2,p3'`` (units of pi) as (phi2, phi3) pairs in rad."""
    import math

    out = []
    for part in text.split(";"):
        p2, p3 = parse_floats(part, "--phases", 2)
        out.append((p2 * math.pi, p3 * math.pi))
    return out


def _contamination(text: str) -> dict[int, float]:
    """``--contamination '10:0.05,-12:0.03'`` as {m: relative amplitude}."""
    from labctl.core.errors import InputError

    cont: dict[int, float] = {}
    for item in text.split(","):
        try:
            m_s, a_s = item.split(":")
            cont[int(m_s)] = float(a_s)
        except ValueError:
            raise InputError(f"--contamination {text!r}: expected m:amplitude "
                             "pairs", hint="e.g. --contamination 10:0.05,-12:0.03") from None
    return cont


app.command(_DEFAULT)(guarded(process_command))
app.command("synth")(guarded(synth_command))


def register(root: typer.Typer) -> None:
    """Add the ``scan`` group to the root app."""
    root.add_typer(app, name="scan", help="Laser-vibrometer scans: `labctl scan FILE...` "
                   "(= `scan process`) gives TWR, SWR^-1, direction and modal purity per "
                   "radius (Figs. 11-13); `labctl scan synth -o FILE` writes a synthetic scan.")
