"""``labctl tf``: sine-dwell transfer function u -> theta and its 4th-order model (Fig. 16)."""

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
    parse_floats,
    progress_bar,
)
from labctl.cli.commands.guard import guarded


def bode_figure(stem: Path, fmt: str, freqs: Any, g: Any, sigma: Any, model: Any,
                title: str, flagged: Any = None) -> list[Path]:
    """Bode plot of the data (error bars: 1 standard uncertainty) and the fitted model, plus
    a CSV of the plotted data. Magnitude in dB of rad per unit u, phase in degrees."""
    import numpy as np

    from labctl.cli import plots

    f = np.asarray(freqs, float)
    g = np.asarray(g, complex)
    sig = np.asarray(sigma, float)
    flagged = np.zeros(f.size, bool) if flagged is None else np.asarray(flagged, bool)
    dense = np.geomspace(f.min() / 1.2, f.max() * 1.2, 600)
    h = model.response(dense) if model is not None else None
    ph = np.unwrap(np.angle(g))
    if h is not None:
        ph_m = np.unwrap(np.angle(h))
        # put the model's branch on the data's at the lowest frequency
        ph_m += 2 * np.pi * np.round((ph[0] - np.interp(f[0], dense, ph_m)) / (2 * np.pi))
    mag_db = 20 * np.log10(np.abs(g))
    rel = sig / np.abs(g)
    plt = plots.pyplot()
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(5.6, 5.6), dpi=150, sharex=True)
    ok = ~flagged
    for mask, label, fmt_ in ((ok, "measured", "o"),
                              (flagged, "unresolved (short of the counts, sigma > 1 %)", "s")):
        if np.any(mask):
            ax1.errorbar(f[mask], mag_db[mask], yerr=20 / np.log(10) * rel[mask], fmt=fmt_,
                         ms=4, capsize=2, label=label)
            ax2.errorbar(f[mask], np.degrees(ph[mask]), yerr=np.degrees(rel[mask]), fmt=fmt_,
                         ms=4, capsize=2, label=label)
    if h is not None:
        ax1.plot(dense, 20 * np.log10(np.abs(h)), "k-", lw=1.2, label="fit")
        ax2.plot(dense, np.degrees(ph_m), "k-", lw=1.2, label="fit")
        # where the fit puts the pairs (a planned grid clusters its points there)
        pairs = [(model.pole_freq_hz, "C3", "pole pair")]
        if model.has_zeros:
            pairs.append((model.zero_freq_hz, "C2", "zero pair"))
        for fr, colour, name in pairs:
            for ax in (ax1, ax2):
                ax.axvline(fr, color=colour, ls=":", lw=1.0, label=f"{name} {fr:.3g} Hz")
    ax1.set_xscale("log")
    ax1.set_ylabel("|theta/u| (dB re 1 rad)")
    ax2.set_ylabel("phase (deg)")
    ax2.set_xlabel("frequency (Hz)")
    for ax in (ax1, ax2):
        ax.grid(True, which="both", alpha=0.3)
    ax1.legend(fontsize=7, loc="best")      # one legend: the phase axis shares it
    ax1.set_title(title, fontsize=9)
    model_at = model.response(f) if model is not None else np.full(f.size, np.nan)
    return plots.save(
        fig, stem, fmt,
        ["freq_Hz", "mag_rad", "mag_dB", "phase_rad", "sigma_rad", "unresolved",
         "model_mag_rad", "model_phase_rad"],
        [f, np.abs(g), mag_db, ph, sig, flagged.astype(int), np.abs(model_at),
         np.angle(model_at)], comment=title)


TF_FMAX = typer.Option(30.0, "--fmax", help="Highest frequency, Hz (at most the loop "
                       "rate / 20).")
TF_FREQS = typer.Option(None, "--freqs", help="Explicit frequencies, Hz, comma "
                        "separated (instead of --fmin/--fmax/--points).",
                        show_default=False)
TF_GRID = typer.Option("planned", "--grid", help="planned: half the points log-spaced, "
                       "the other half around the pole and zero pairs a fit of the first "
                       "half finds; log: all log-spaced.")
TF_U0 = typer.Option(0.5, "--u0", help="Bias of u: sets the bias speed that keeps the "
                     "rotor out of the bearing's stiction (open loop).")
TF_MAX_AMP = typer.Option(0.15, "--max-amp", help="Largest modulation amplitude U0 "
                          "(units of u); larger ones bend the response by the curvature of "
                          "the u -> torque map.")
TF_COUNTS = typer.Option(20.0, "--counts", help="Peak-to-peak response wanted, "
                         "encoder counts.")
TF_CLOSED_LOOP = typer.Option(False, "--closed-loop/--open-loop", help="Measure inside "
                              "a low-gain position loop (indirect estimate theta/u).")
TF_POLE_FREQ = typer.Option(3.7, "--pole-freq", help="Prior torsional pole "
                            "frequency, Hz (sets the discarded transient).")
TF_POLE_DAMPING = typer.Option(0.03, "--pole-damping", help="Prior torsional damping "
                               "ratio (sets the discarded transient).")
TF_SETTLE = typer.Option(6.0, "--settle", help="Time constants of the torsional pair "
                         "discarded at each frequency.")
TF_LAG = typer.Option(True, "--lag/--no-lag", help="Fit a first-order drive lag (the "
                      "ring's envelope).")
TF_NOMINAL = typer.Option(False, "--nominal", help="No calibration: drive the paper's "
                          "Eq. 27 path, knowingly.")
TF_CALIBRATION = typer.Option(None, "--calibration", help="Use this calibration "
                              "run instead of the bench's current one.")


def tf_command(
    bench_file: Path | None = BENCH_OPTION,
    fmin: float = typer.Option(0.3, "--fmin", help="Lowest frequency, Hz."),
    fmax: float = TF_FMAX,
    points: int = typer.Option(20, "--points", help="Frequencies (see --grid)."),
    grid: str = TF_GRID,
    freqs: str | None = TF_FREQS,
    u0: float = TF_U0,
    max_amp: float = TF_MAX_AMP,
    counts: float = TF_COUNTS,
    closed_loop: bool = TF_CLOSED_LOOP,
    kp: float = typer.Option(0.5, "--kp", help="Closed loop: proportional gain, 1/rad."),
    kd: float = typer.Option(0.05, "--kd", help="Closed loop: derivative gain, s/rad."),
    pole_freq: float = TF_POLE_FREQ,
    pole_damping: float = TF_POLE_DAMPING,
    settle: float = TF_SETTLE,
    delay: bool = typer.Option(True, "--delay/--no-delay", help="Fit a pure delay."),
    lag: bool = TF_LAG,
    nominal: bool = TF_NOMINAL,
    calibration: Path | None = TF_CALIBRATION,
    track: bool | None = TRACK_OPTION,
    out: Path = OUT_OPTION,
    figure_format: str = FIGURE_FORMAT_OPTION,
    json_out: bool = JSON_OPTION,
) -> None:
    """Transfer function u -> theta by sine dwell; 4th-order fit; stored as the bench's plant."""
    from labctl.cli import plots
    from labctl.cli.commands.common import bench_run
    from labctl.cli.console import emit_json
    from labctl.core.config import check_options, resolve_bench
    from labctl.core.errors import InputError
    from procedures.tf import TfParams

    fmt = plots.check_format(figure_format)
    check_options({"--kp": kp, "--kd": kd})
    loaded = resolve_bench(bench_file)
    fl = tuple(parse_floats(freqs, "--freqs")) if freqs else None
    params = TfParams(f_min_hz=fmin, f_max_hz=fmax, points=points, grid=grid, freqs_hz=fl,
                      u0=u0,
                      closed_loop=closed_loop, kp=kp, kd=kd, max_amp=max_amp,
                      target_counts=counts, pole_freq_hz=pole_freq, pole_damping=pole_damping,
                      settle_tc=settle, delay=delay, lag=lag)
    # refused before anything is driven (exit 2)
    params.validate(float(loaded.config.controller.get("loop_rate_Hz", 1000.0)))
    if nominal and calibration is not None:
        raise InputError("--nominal and --calibration exclude each other")

    held = [params]
    with bench_run(loaded, out, "tf", _run_params(held, nominal, calibration, track)) as s:
        ident, files, summ = _identify(s, fmt, held[0], nominal, calibration, json_out)
    if json_out:
        emit_json(summ)
    else:
        _print(ident, files)


def _run_params(held: list, nominal: bool, calibration: Path | None, track: bool | None):
    """The run's parameters once the bench is open (``held[0]``: the dwell's parameters
    with ``--track`` resolved on this bench)."""
    from dataclasses import replace

    from labctl.cli.commands.common import resolve_track
    from procedures.identify import require_calibration

    params = held[0]

    def run_params(bench, state) -> dict:
        require_calibration(state, nominal, calibration)
        held[0] = replace(params, track=not nominal and resolve_track(track, bench))
        return dict(held[0].__dict__)

    return run_params


def _identify(s, fmt: str, params, nominal: bool, calibration: Path | None, json_out: bool):
    """Inside the run: dwell, fit, data, figure, results; the plant stored if it fits."""
    from labctl.cli.console import emit_json, err
    from labctl.core.errors import CriterionNotMet
    from procedures.identify import identify_plant

    if nominal:
        err.print("[yellow]--nominal[/yellow]: driving the paper's Eq. 27 path "
                  "(uncalibrated)")
    bar, step = progress_bar(params.total_points(), "tf", untimed_first=True)
    with bar:
        ident = identify_plant(s.bench, s.run, s.state, params, nominal=nominal,
                               calibration=calibration, progress=step)
    files = _write(s, fmt, ident)
    summ = ident.summary(str(s.run.path), [str(x) for x in files])
    s.run.set_results(summ, key=["fit.pole_freq_hz", "fit.zero_freq_hz",
                                 "fit.pole_damping", "bias_speed_rad_s"])
    if (missed := ident.misfit()) is not None:
        if json_out:
            emit_json(summ)
        raise CriterionNotMet(
            missed, hint="see the Bode figure and the points' h2/h3 (nonlinearity) and "
                         "resolved flags; in closed loop at rest the bearing sticks")
    s.run.provide("plant", ident.result.plant_entry(), state=s.state)
    return ident, files, summ


def _write(s, fmt: str, ident) -> list[Path]:
    """The response (and model) as the run's default NXdata, and the Bode figure."""
    import numpy as np

    result, m = ident.result, ident.model
    f, g = result.freqs_hz, result.g
    extra = [("phase", np.angle(g), "rad"), ("G_real", g.real, "rad"),
             ("G_imag", g.imag, "rad"), ("sigma", result.sigma_g, "rad")]
    if m is not None:
        h = m.response(f)
        extra += [("model_magnitude", np.abs(h), "rad"),
                  ("model_phase", np.angle(h), "rad")]
    s.run.write_nxdata("frf", signal=("magnitude", np.abs(g), "rad"),
                       axes=[("freq", f, "Hz")], extra=extra, default=True,
                       attrs={"convention": "theta/u, x(t) = Re(X exp(i 2 pi f t))"})
    title = "theta/u (Fig. 16)"
    if m is not None:
        title = (f"theta/u: poles {m.pole_freq_hz:.3f} Hz (zeta {m.pole_damping:.3f}), "
                 f"zeros {m.zero_freq_hz:.3f} Hz (zeta {m.zero_damping:.3f})")
    return s.figures(bode_figure(s.stem("bode"), fmt, f, g, result.sigma_g, m, title,
                                 flagged=[not p.resolved for p in result.points]))


def _print(ident, files: list[Path]) -> None:
    import math

    from labctl.cli.console import err

    result, m, fit = ident.result, ident.model, ident.result.fit
    err.print(f"bias u0 = {result.u0:g}, speed {result.bias_speed_rad_s:.4g} rad/s; "
              f"{len(result.points)} frequencies, {result.discard_s:.3g} s discarded each")
    if m is not None and fit is not None:
        s = fit.sigma
        err.print(f"[bold]poles {m.pole_freq_hz:.4f} +- {s['pole_freq_hz']:.2g} Hz, zeta "
                  f"{m.pole_damping:.4f} +- {s['pole_damping']:.2g}[/bold]")
        if m.has_zeros:
            err.print(f"[bold]zeros {m.zero_freq_hz:.4f} +- {s['zero_freq_hz']:.2g} Hz, zeta "
                      f"{m.zero_damping:.4f} +- {s['zero_damping']:.2g}[/bold]")
        err.print(f"gain K {m.gain:.4g} rad/s^2 per unit u; drag pole {m.real_pole_rad_s:.4g} "
                  f"rad/s; delay {m.delay_s * 1e3:.3f} ms; lag {m.lag_rad_s:.4g} rad/s; "
                  f"chi2_red {fit.chi2_red:.3g}, rms {fit.rms_mag_db:.2f} dB / "
                  f"{math.degrees(fit.rms_phase_rad):.2f} deg")
        num, den = m.coefficients()
        tf_text = (f"G(s) = [{', '.join(f'{v:.5g}' for v in num)}] / "
                   f"[{', '.join(f'{v:.5g}' for v in den)}]")
        if m.delay_s > 1e-9:
            tf_text += f" exp(-{m.delay_s:.4g} s)"
        err.print(tf_text + " (stored as the bench's plant)")
    for note in result.notes:
        err.print(f"[yellow]note:[/yellow] {note}")
    for fp in files:
        err.print(f"figure: {fp}")


def register(app: typer.Typer) -> None:
    app.command("tf")(guarded(tf_command))
