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
    figure_stem,
    parse_floats,
    progress_bar,
    start_run,
)
from labctl.cli.commands.guard import guarded

#: Largest rms misfit of the fit for the model to be stored as the bench's plant.
MAX_RMS_DB = 6.0
MAX_RMS_DEG = 20.0
#: The paper's Eq. 27 control line, as a calibration entry (``--nominal``).
NOMINAL_CALIBRATION = {"line": {"s2": 1 / 3, "c2": 1.0, "s3": 1 / 3, "c3": 1.0}}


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
    for mask, label, fmt_ in ((ok, "measured", "o"), (flagged, "below the count target",
                                                         "s")):
        if np.any(mask):
            ax1.errorbar(f[mask], mag_db[mask], yerr=20 / np.log(10) * rel[mask], fmt=fmt_,
                         ms=4, capsize=2, label=label)
            ax2.errorbar(f[mask], np.degrees(ph[mask]), yerr=np.degrees(rel[mask]), fmt=fmt_,
                         ms=4, capsize=2, label=label)
    if h is not None:
        ax1.plot(dense, 20 * np.log10(np.abs(h)), "k-", lw=1.2, label="fit")
        ax2.plot(dense, np.degrees(ph_m), "k-", lw=1.2, label="fit")
    ax1.set_xscale("log")
    ax1.set_ylabel("|theta/u| (dB re 1 rad)")
    ax2.set_ylabel("phase (deg)")
    ax2.set_xlabel("frequency (Hz)")
    for ax in (ax1, ax2):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    ax1.set_title(title, fontsize=9)
    model_at = model.response(f) if model is not None else np.full(f.size, np.nan)
    return plots.save(
        fig, stem, fmt,
        ["freq_Hz", "mag_rad", "mag_dB", "phase_rad", "sigma_rad", "below_target",
         "model_mag_rad", "model_phase_rad"],
        [f, np.abs(g), mag_db, ph, sig, flagged.astype(int), np.abs(model_at),
         np.angle(model_at)], comment=title)


def tf_command(
    bench_file: Path | None = BENCH_OPTION,
    fmin: float = typer.Option(0.3, "--fmin", help="Lowest frequency, Hz."),
    fmax: float = typer.Option(30.0, "--fmax", help="Highest frequency, Hz (at most the loop "
                               "rate / 20)."),
    points: int = typer.Option(20, "--points", help="Log-spaced frequencies."),
    freqs: str | None = typer.Option(None, "--freqs", help="Explicit frequencies, Hz, comma "
                                     "separated (instead of --fmin/--fmax/--points).",
                                     show_default=False),
    u0: float = typer.Option(0.5, "--u0", help="Bias of u: sets the bias speed that keeps the "
                             "rotor out of the bearing's stiction (open loop)."),
    max_amp: float = typer.Option(0.3, "--max-amp", help="Largest modulation amplitude U0 "
                                  "(units of u)."),
    counts: float = typer.Option(20.0, "--counts", help="Peak-to-peak response wanted, "
                                 "encoder counts."),
    closed_loop: bool = typer.Option(False, "--closed-loop/--open-loop", help="Measure inside "
                                     "a low-gain position loop (indirect estimate theta/u)."),
    kp: float = typer.Option(0.5, "--kp", help="Closed loop: proportional gain, 1/rad."),
    kd: float = typer.Option(0.05, "--kd", help="Closed loop: derivative gain, s/rad."),
    pole_freq: float = typer.Option(3.7, "--pole-freq", help="Prior torsional pole "
                                    "frequency, Hz (sets the discarded transient)."),
    pole_damping: float = typer.Option(0.03, "--pole-damping", help="Prior torsional damping "
                                       "ratio (sets the discarded transient)."),
    settle: float = typer.Option(6.0, "--settle", help="Time constants of the torsional pair "
                                 "discarded at each frequency."),
    delay: bool = typer.Option(True, "--delay/--no-delay", help="Fit a pure delay."),
    lag: bool = typer.Option(True, "--lag/--no-lag", help="Fit a first-order drive lag (the "
                             "ring's envelope)."),
    nominal: bool = typer.Option(False, "--nominal", help="No calibration: drive the paper's "
                                 "Eq. 27 path, knowingly."),
    calibration: Path | None = typer.Option(None, "--calibration", help="Use this calibration "
                                            "run instead of the bench's current one."),
    out: Path = OUT_OPTION,
    figure_format: str = FIGURE_FORMAT_OPTION,
    json_out: bool = JSON_OPTION,
) -> None:
    """Transfer function u -> theta by sine dwell; 4th-order fit; stored as the bench's plant."""
    import math

    import numpy as np

    from labctl.cli import plots
    from labctl.cli.benchctx import open_bench
    from labctl.cli.console import emit_json, err
    from labctl.core.benchstate import BenchState
    from labctl.core.config import resolve_bench
    from labctl.core.errors import CriterionNotMet, InputError
    from procedures.tf import TfParams, measure_tf

    fmt = plots.check_format(figure_format)
    loaded = resolve_bench(bench_file)
    fl = tuple(parse_floats(freqs, "--freqs")) if freqs else None
    params = TfParams(f_min_hz=fmin, f_max_hz=fmax, points=points, freqs_hz=fl, u0=u0,
                      closed_loop=closed_loop, kp=kp, kd=kd, max_amp=max_amp,
                      target_counts=counts, pole_freq_hz=pole_freq, pole_damping=pole_damping,
                      settle_tc=settle, delay=delay, lag=lag)
    # refused before anything is driven (exit 2)
    params.validate(float(loaded.config.controller.get("loop_rate_Hz", 1000.0)))
    if nominal and calibration is not None:
        raise InputError("--nominal and --calibration exclude each other")
    st = loaded.config.stator
    with open_bench(loaded, out=out) as (bench, _info):
        state = BenchState(out, bench.bench_id)
        if not nominal and calibration is None and state.get("calibration") is None:
            raise InputError(f"bench {bench.bench_id} has no calibration in {out}",
                             hint="run `labctl calibrate` first, or pass --nominal to drive "
                                  "the paper's Eq. 27 path knowingly")
        run = start_run(out, "tf", {k: v for k, v in params.__dict__.items()},
                        loaded.config.describe(), bench_id=bench.bench_id)
        with run:
            if nominal:
                bench.fpga.load_calibration(NOMINAL_CALIBRATION, source="Eq. 27 (--nominal)")
                res_entry = state.get("resonance")
                drive_hz = (res_entry or {}).get("operating_hz") or st["nominal_freq_Hz"]
                err.print("[yellow]--nominal[/yellow]: driving the paper's Eq. 27 path "
                          "(uncalibrated)")
            else:
                cal = run.use("calibration", state, calibration, required=True)
                if calibration is not None:
                    bench.fpga.load_calibration(cal, source=str(calibration))
                drive_hz = cal.get("freq_hz") or st["nominal_freq_Hz"]
            bench.fpga.frequency_hz = float(drive_hz)
            bar, step = progress_bar(len(params.frequencies()), "tf", untimed_first=True)
            with bar:
                result = measure_tf(bench, run, params, progress=step)
            fit = result.fit
            f = result.freqs_hz
            g = result.g
            extra = [("phase", np.angle(g), "rad"), ("G_real", g.real, "rad"),
                     ("G_imag", g.imag, "rad"), ("sigma", result.sigma_g, "rad")]
            if fit is not None:
                h = fit.model.response(f)
                extra += [("model_magnitude", np.abs(h), "rad"),
                          ("model_phase", np.angle(h), "rad")]
            run.write_nxdata("frf", signal=("magnitude", np.abs(g), "rad"),
                             axes=[("freq", f, "Hz")], extra=extra, default=True,
                             attrs={"convention": "theta/u, x(t) = Re(X exp(i 2 pi f t))"})
            m = fit.model if fit is not None else None
            title = "theta/u (Fig. 16)"
            if m is not None:
                title = (f"theta/u: poles {m.pole_freq_hz:.3f} Hz (zeta {m.pole_damping:.3f}), "
                         f"zeros {m.zero_freq_hz:.3f} Hz (zeta {m.zero_damping:.3f})")
            files = bode_figure(figure_stem(run, "bode"), fmt, f, g, result.sigma_g, m, title,
                                flagged=[not p.resolved for p in result.points])
            for fp in files:
                run.add_file(fp, role="figure" if fp.suffix != ".csv" else "figure-data")
            summ = {**result.summary(), "run_file": str(run.path),
                    "figures": [str(x) for x in files], "drive_hz": float(drive_hz),
                    "calibration": "Eq. 27 (--nominal)" if nominal else
                    (bench.calibration or {}).get("source", str(calibration))}
            if fit is not None:
                summ["transfer_function"] = {"num": fit.summary()["num"],
                                             "den": fit.summary()["den"],
                                             "delay_s": m.delay_s, "lag_rad_s": m.lag_rad_s}
            bad = fit is None or not (fit.rms_mag_db <= MAX_RMS_DB
                                      and math.degrees(fit.rms_phase_rad) <= MAX_RMS_DEG)
            summ["plant_stored"] = not bad
            run.set_results(summ, key=["fit.pole_freq_hz", "fit.zero_freq_hz",
                                       "fit.pole_damping", "bias_speed_rad_s"])
            if bad:
                if json_out:
                    emit_json(summ)
                raise CriterionNotMet(
                    "the 4th-order model does not fit the measured response (rms misfit "
                    f"{fit.rms_mag_db:.3g} dB / {math.degrees(fit.rms_phase_rad):.3g} deg, "
                    f"limits {MAX_RMS_DB:g} dB / {MAX_RMS_DEG:g} deg): no plant stored"
                    if fit is not None else "no model fitted: no plant stored",
                    hint="see the Bode figure and the points' h2/h3 (nonlinearity) and "
                         "resolved flags; in closed loop at rest the bearing sticks")
            run.provide("plant", result.plant_entry(), state=state)
    if json_out:
        emit_json(summ)
        return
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
