"""``labctl resonance`` and ``labctl calibrate``: operating frequency, then the TWR = 0 search."""

from __future__ import annotations

from pathlib import Path

import typer

from labctl.cli.commands.common import (
    BENCH_OPTION,
    FIGURE_FORMAT_OPTION,
    FILM_TABLE_OPTION,
    JSON_OPTION,
    OUT_OPTION,
    TRACK_OPTION,
    progress_bar,
)
from labctl.cli.commands.guard import guarded

GAP_UM_OPTION = typer.Option(None, "--gap-um", help="Level the path's RMS drive so that, by "
                             "the film model, the rotor floats at this gap, um.")


def resonance_command(
    bench_file: Path | None = BENCH_OPTION,
    centre_hz: float | None = typer.Option(None, "--centre", help="Centre of the band, Hz "
                                           "(default: the bench's nominal frequency)."),
    span_hz: float = typer.Option(1000.0, "--span", help="Width of the coarse band, Hz."),
    coarse_points: int = typer.Option(16, "--coarse-points", help="Frequencies, coarse pass."),
    fine_points: int = typer.Option(15, "--fine-points", help="Frequencies, fine pass."),
    drive: float = typer.Option(0.3, "--drive", help="Drive amplitude, fraction of full scale."),
    out: Path = OUT_OPTION,
    figure_format: str = FIGURE_FORMAT_OPTION,
    json_out: bool = JSON_OPTION,
) -> None:
    """Find the working doublet: modal frequencies, Q, split, and the operating frequency."""
    from labctl.cli import plots
    from labctl.cli.commands.common import bench_run
    from labctl.cli.console import emit_json
    from labctl.core.config import check_drive_band, check_options, resolve_bench
    from procedures.resonance import ResonanceParams, find_resonance, summary

    fmt = plots.check_format(figure_format)
    check_options({"--centre": centre_hz})
    loaded = resolve_bench(bench_file)
    st = loaded.config.stator
    params = ResonanceParams(k=st["k"], centre_hz=centre_hz or st["nominal_freq_Hz"],
                             span_hz=span_hz, coarse_points=coarse_points,
                             fine_points=fine_points, drive=drive)
    check_drive_band(f"--centre {params.centre_hz:g} --span {span_hz:g}",
                     params.centre_hz - abs(span_hz) / 2, params.centre_hz + abs(span_hz) / 2)

    def run_params(bench, state) -> dict:
        params.validate(bench.limits.max_amplitude)
        return params.__dict__

    # the fit's optimiser and the figure's plotting, loaded before the bench is opened: a
    # second of imports is not bench time (the run file's bench_time; docs/benchmarks.md)
    import scipy.optimize  # noqa: F401

    plots.pyplot()
    with bench_run(loaded, out, "resonance", run_params) as s:
        bar, step = progress_bar(2 * (params.coarse_points + params.fine_points), "resonance")
        with bar:
            res = find_resonance(s.bench, s.run, params, progress=step)
        files = _write_resonance(s, fmt, res)
        out_summary = {**summary(res), "run_file": str(s.run.path),
                       "figures": [str(f) for f in files]}
        s.run.set_results(out_summary, key=["operating_hz", "split_hz", "q_factors"])
        s.run.provide("resonance", res.entry(), state=s.state)
    if json_out:
        emit_json(out_summary)
    else:
        _print_resonance(res.fit, files)


def _write_resonance(s, fmt: str, res) -> list[Path]:
    """The responses as the run's default NXdata, and the figure of them with the fit."""
    import numpy as np

    from labctl.cli import plots

    fit, y = res.fit, res.responses
    s.run.write_nxdata("response", signal=("magnitude", np.abs(y), "m"),
                       axes=[("freq", res.freqs_hz, "Hz")],
                       extra=[("response", y, "m")], default=True,
                       attrs={"columns": "C, S of actuator 1 alone; C, S of actuator "
                              "2 alone; per unit drive"})
    dense = np.linspace(res.freqs_hz.min(), res.freqs_hz.max(), 400)
    names = ["C (act. 1)", "S (act. 1)", "C (act. 2)", "S (act. 2)"]
    return s.figures(plots.response_figure(
        s.stem("response"), fmt, res.freqs_hz, y, dense, fit.predict(dense), names,
        fit.freqs_hz, title=f"Doublet: {fit.freqs_hz[0]:.1f} / {fit.freqs_hz[1]:.1f} Hz, "
        f"Q {fit.q_factors[0]:.0f} / {fit.q_factors[1]:.0f}"))


def _print_resonance(fit, files: list[Path]) -> None:
    from labctl.cli.console import err

    q, dq = fit.q_factors, fit.q_factors_sigma
    err.print(f"modal frequencies {fit.freqs_hz[0]:.2f} Hz and {fit.freqs_hz[1]:.2f} Hz "
              f"(+- {fit.freqs_sigma_hz[0]:.2f}, {fit.freqs_sigma_hz[1]:.2f}); split "
              f"{fit.split_hz:.2f} +- {fit.split_sigma_hz:.2f} Hz; Q {q[0]:.0f} +- {dq[0]:.0f}, "
              f"{q[1]:.0f} +- {dq[1]:.0f}; time constant {fit.time_constant_s * 1e3:.2f} ms "
              "(+- one standard error)")
    if not fit.split_sigma_hz < abs(fit.split_hz):
        err.print("[yellow]the split is not resolved: it is smaller than its uncertainty[/]")
    err.print(f"[bold]operating frequency {fit.operating_hz:.2f} +- {fit.operating_sigma_hz:.2f}"
              " Hz[/bold] (stored as the bench's current resonance)")
    for f in files:
        err.print(f"figure: {f}")


CHECK_TWR_OPTION = typer.Option(0.03, "--check-twr", help="With --check: largest TWR "
                                "accepted at u = +-1.")
CHECK_AMPLITUDE_OPTION = typer.Option(10.0, "--check-amplitude", help="With --check: largest "
                                      "change of the wave amplitude since the calibration, "
                                      "%.")
HOLD_AT_OPTION = typer.Option(None, "--hold-at", help="Hold the calibrated path at this u "
                              "(+1 or -1) for a vibrometer scan, recording sensor captures, "
                              "until Ctrl-C (exit 0).", show_default=False)
HOLD_S_OPTION = typer.Option(None, "--hold-s", help="With --hold-at: end the hold after this "
                             "bench time, s (default: at Ctrl-C).", show_default=False)
REFINE_WITH_OPTION = typer.Option(None, "--refine-with", help="Refine the calibration from "
                                  "vibrometer scans (UFF or CSV) at u = +1 and u = -1: "
                                  "repeat the option or separate files by commas.",
                                  show_default=False)


def calibrate_command(
    bench_file: Path | None = BENCH_OPTION,
    drive: float = typer.Option(0.5, "--drive", help="Drive amplitude per actuator at the "
                                "travelling-wave points, fraction of full scale."),
    freq_hz: float | None = typer.Option(None, "--freq", help="Drive frequency, Hz (default: "
                                         "the current resonance, else the nominal one)."),
    resonance: Path | None = typer.Option(None, "--resonance", help="Use this resonance run "
                                          "instead of the bench's current one."),
    verify_points: int = typer.Option(11, "--verify-points", help="u values of each "
                                      "verification sweep (counted apart)."),
    level: bool = typer.Option(True, "--level/--no-level", help="Scale the drive along the "
                               "path so the RMS amplitude (the lift) stays constant."),
    target_bound: float = typer.Option(0.05, "--target-bound", help="Largest accepted 99 % "
                                       "bound of the true TWR at u = +-1."),
    check: bool = typer.Option(False, "--check", help="Only verify the current calibration "
                               "(TWR at u = +-1, amplitude) and report its drift."),
    calibration: Path | None = typer.Option(None, "--calibration", help="With --check: the "
                                            "calibration run to verify."),
    check_twr: float = CHECK_TWR_OPTION,
    check_amplitude: float = CHECK_AMPLITUDE_OPTION,
    hold_at: float | None = HOLD_AT_OPTION,
    hold_s: float | None = HOLD_S_OPTION,
    refine_with: list[str] | None = REFINE_WITH_OPTION,
    gap_um: float | None = GAP_UM_OPTION,
    film_table: Path | None = FILM_TABLE_OPTION,
    track: bool | None = TRACK_OPTION,
    out: Path = OUT_OPTION,
    figure_format: str = FIGURE_FORMAT_OPTION,
    json_out: bool = JSON_OPTION,
) -> None:
    """Online TWR = 0 search: the travelling-wave points, the Eq. 28 line, the remap of u."""
    from labctl.cli import plots
    from labctl.cli.commands import calrefine
    from labctl.cli.commands.common import bench_run
    from labctl.cli.console import emit_json
    from labctl.core.config import resolve_bench

    _no_track(track, hold_at)
    if check:
        return _check(bench_file, calibration, out, json_out, check_twr, check_amplitude)
    if hold_at is not None:
        return calrefine.hold(bench_file, out, hold_at, hold_s, calibration, json_out, track)
    if refine_with:
        return calrefine.refine(bench_file, out, calrefine.scan_files(refine_with),
                                calibration, json_out)
    from labctl.cli.gapmodel import table_or_note
    from labctl.core.config import check_options

    fmt = plots.check_format(figure_format)
    check_options({"--freq": freq_hz})
    loaded = resolve_bench(bench_file)
    table = table_or_note(loaded, film_table, gap_um)   # refused before the bench opens
    with bench_run(loaded, out, "calibrate", {}) as s:
        params = _calibrate_params(s, resonance, freq_hz, drive, verify_points, level,
                                   target_bound, gap_um)
        result, summ = _calibrate(s, fmt, params, json_out, table)
    if json_out:
        emit_json(summ)
    else:
        _print_calibration(result, summ)


def _calibrate_params(s, resonance: Path | None, freq_hz: float | None, drive: float,
                      verify_points: int, level: bool, target_bound: float,
                      gap_um: float | None = None):  # -> CalibrateParams
    """The search's parameters at the resonance's operating frequency (else the nominal)."""
    from labctl.cli.console import err
    from procedures.calibrate import CalibrateParams
    from procedures.resonance import settle_time

    st = s.loaded.config.stator
    res_entry = s.run.use("resonance", s.state, resonance)
    freq = freq_hz or (res_entry or {}).get("operating_hz") or st["nominal_freq_Hz"]
    if res_entry is None and freq_hz is None:
        err.print("[yellow]no resonance measured for this bench[/yellow]: using the "
                  f"nominal {freq:g} Hz and a 0.1 s settle (run `labctl resonance`)")
    doublet = None
    if res_entry and len(res_entry.get("modal_freqs_hz", [])) == 2:
        doublet = tuple((float(f), float(q)) for f, q in zip(
            res_entry["modal_freqs_hz"], res_entry["q_factors"], strict=True))
    orient = (res_entry or {}).get("orientation_rad")
    params = CalibrateParams(k=st["k"], freq_hz=float(freq), drive=drive,
                             orientation=tuple(orient) if orient else None,
                             settle_s=settle_time(res_entry),
                             verify_points=verify_points, level_amplitude=level,
                             gain_tolerance=s.loaded.config.sensors["gain_tolerance"],
                             contamination_tolerance=st["contamination_tolerance"],
                             target_twr_bound=target_bound, doublet=doublet,
                             gap_m=None if gap_um is None else gap_um * 1e-6)
    params.validate(s.bench.limits.max_amplitude)
    s.run.add_params(params.__dict__)   # the resolved frequency and settle time
    s.run.set_results({"params": params.__dict__})
    return params


def _no_track(track: bool | None, hold_at: float | None) -> None:
    """``--track`` outside ``--hold-at``: refused (the identification and the check hold the
    frequency they set)."""
    from labctl.core.errors import InputError

    if track and hold_at is None:
        raise InputError("--track applies to `labctl calibrate --hold-at` only: the "
                         "identification and --check run at the calibration's own fixed "
                         "frequency", hint="drop --track")


def _calibrate(s, fmt: str, params, json_out: bool, table=(None, "")):
    """Search, write, judge; the calibration stored if it meets its targets."""
    from labctl.cli import gapmodel
    from labctl.cli.console import emit_json
    from labctl.core.errors import CriterionNotMet
    from procedures.calibrate import (
        calibrate,
        check_bound,
        check_targets,
        stored_entry,
        summary,
    )
    from procedures.gap import summary as gap_summary

    gm = None if table[0] is None else gapmodel.gap_model(
        table[0], s.loaded.config.rotor["mass_kg"], params.freq_hz)
    bar, step = progress_bar(10 + 2 * params.verify_points, "calibrate")
    with bar:
        result = calibrate(s.bench, s.run, params, progress=step, gap_model=gm,
                           gap_tolerances=gapmodel.tolerances(s.loaded, params.freq_hz,
                                                              params.doublet))
    summ = {**summary(result, params), **gap_summary(result.gap, result.level_rms_m,
                                                      params.gap_m, gm, table[1])}
    files = _write_calibration(s, fmt, result)
    missed, over = check_targets(result, params), check_bound(result, params)
    summ.update({"run_file": str(s.run.path), "figures": [str(f) for f in files],
                 "calibration": str(s.run.path), "targets_met": not missed,
                 "bound_met": None if over is None else not over,
                 "freq_hz": params.freq_hz})
    missed += over or []
    s.run.set_results(summ, key=["line.s2", "line.c2", "line.s3", "line.c3",
                                 "twr_at.-1", "twr_at.1", "measurements"])
    if missed:
        summ["calibration"] = None
        if json_out:
            emit_json(summ)
        raise CriterionNotMet("calibration missed its targets: " + "; ".join(missed),
                              hint="nothing was stored as the bench's calibration; "
                              "see the run file's verification data")
    s.run.provide("calibration", stored_entry(result, params), state=s.state)
    return result, summ


def _write_calibration(s, fmt: str, result) -> list[Path]:
    """Verification and control path as NXdata; the TWR / SWR^-1 figure (Fig. 13)."""
    import numpy as np

    from labctl.cli import plots
    from labctl.core.wavemap import ideal_twr

    uu = result.after["u"]
    s.run.write_nxdata("verification", signal=("twr_after", result.after["twr"], "1"),
                       axes=[("u", uu, "1")],
                       extra=[("twr_before", result.before["twr"], "1"),
                              ("twr_ideal", ideal_twr(uu), "1"),
                              ("swr_inv_after", result.after["swr_inv"], "1"),
                              ("swr_inv_before", result.before["swr_inv"], "1"),
                              ("rms_after", result.after["rms"], "m"),
                              ("rms_before", result.before["rms"], "m")]
                       + ([("gap_model", result.gap.gap_m, "m"),
                           ("gap_low", result.gap.low_m, "m"),
                           ("gap_high", result.gap.high_m, "m")] if result.gap else []),
                       default=True)
    s.run.write_nxdata("control_path", signal=("v", result.remap_v, "1"),
                       axes=[("u", result.remap_u, "1")],
                       extra=[("amplitude", result.amplitudes, "1")])
    return s.figures(plots.curves(
        s.stem("twr-u"), fmt, uu,
        [(result.before["twr"], "measured, Eq. 27"),
         (result.after["twr"], "calibrated"),
         (ideal_twr(uu), "simulated (ideal bench, Eq. 27)"),
         (result.before["swr_inv"], "measured, Eq. 27"),
         (result.after["swr_inv"], "calibrated"),
         (np.sign(uu) * (1 - ideal_twr(uu)) / (1 + ideal_twr(uu)), "simulated")],
        xlabel="u (1)", ylabel="ratio (1)", panels=[0, 0, 0, 1, 1, 1],
        styles=["o-", "s-", "k--", "o-", "s-", "k--"],
        panel_labels=["TWR (1)", "SWR$^{-1}$ (1)"],
        title="TWR and SWR$^{-1}$ along u: simulated, measured, calibrated (Fig. 13)"))


def _print_calibration(result, summ: dict) -> None:
    import numpy as np

    from labctl.cli.console import err
    from labctl.cli.gapmodel import print_gap

    ln = result.line
    err.print(f"travelling-wave points (rad/pi): +1 at ({result.points['+1']['phi2'] / np.pi:.4f},"
              f" {result.points['+1']['phi3'] / np.pi:.4f}), -1 at "
              f"({result.points['-1']['phi2'] / np.pi:.4f}, "
              f"{result.points['-1']['phi3'] / np.pi:.4f})")
    sym = summ["symmetric"]
    err.print(f"[bold]Eq. 28 (calibrated): {eq28(ln.s2, ln.c2, ln.s3, ln.c3)}[/bold]")
    err.print(f"symmetric fit: {eq28(sym['s'], sym['c'], sym['s'], sym['c'])} (residual "
              f"{sym['rms_rad']:.3f} rad; the paper's: s = 3/10, c = 31/30)")
    err.print(f"TWR at u = -1: {summ['twr_at']['-1']:.4f}, u = +1: {summ['twr_at']['1']:.4f} "
              f"(Eq. 27 before: {summ['twr_before_at']['-1']:.4f}, "
              f"{summ['twr_before_at']['1']:.4f}); max |TWR - ideal| "
              f"{summ['max_twr_error']:.4f}; RMS amplitude within {summ['rms_change_pct']:.1f}%")
    _print_bound(summ)
    print_gap(summ, err)
    err.print(f"captures: {summ['measurements']} for the calibration, "
              f"{summ['verification_captures']} for verification")
    for f in summ["figures"]:
        err.print(f"figure: {f}")


def _print_bound(summ: dict) -> None:
    """Estimate and bound of the true TWR side by side, and the source that dominates."""
    from labctl.cli.console import err

    bound, terms = summ.get("twr_bound_at"), summ.get("bound_terms") or {}
    if bound is None:
        why = (summ.get("bound") or {}).get("why_none") or "not computed"
        err.print(f"[yellow]no bound[/yellow] of the true TWR: {why}")
        return
    conf = (summ.get("bound") or {}).get("confidence", 0.99)
    for end in ("-1", "1"):
        t = terms.get(end, {})
        err.print(f"u = {end:>2}: TWR estimate {summ['twr_at'][end]:.4f}, {conf:.0%} bound of "
                  f"the truth {bound[end]:.4f} (noise {t.get('noise', 0):.4f}, sensor gains "
                  f"{t.get('sensor_gains', 0):.4f}, k-1 contamination "
                  f"{t.get('contamination', 0):.4f}: {t.get('dominant', '?')} dominates)")
    b = summ["bound"]
    err.print(f"bound from gain tolerance {b['gain_tolerance']:g}, contamination tolerance "
              f"{b['contamination_tolerance']:g} (bench file); max |TWR - ideal| "
              f"<= {summ['twr_error_bound']:.4f}")


def eq28(s2: float, c2: float, s3: float, c3: float) -> str:
    """The line in the paper's Eq. 28 form, signs written out."""
    def term(s: float, c: float) -> str:
        return f"({s:+.4f} u {'+' if c >= 0 else '-'} {abs(c):.4f}) pi"
    return f"phi2(u) = {term(s2, c2)}, phi3(u) = {term(-s3, c3)}"


def _check(bench_file: Path | None, calibration: Path | None, out: Path,
           json_out: bool, twr_tol: float, amp_tol: float) -> None:
    """A few captures verifying the current calibration; exit 4 when it has drifted."""
    from labctl.cli.commands.common import bench_run
    from labctl.cli.console import emit_json, err
    from labctl.core.config import resolve_bench
    from labctl.core.errors import CriterionNotMet, InputError
    from procedures.drift import check_calibration

    for option, value in (("--check-twr", twr_tol), ("--check-amplitude", amp_tol)):
        if not (value > 0 and value < float("inf")):   # NaN fails too
            raise InputError(f"{option} {value:g}: must be a tolerance > 0")
    with bench_run(resolve_bench(bench_file), out, "calibrate-check", {}) as s:
        res = check_calibration(s.bench, s.run, s.state, calibration, twr_tol=twr_tol,
                                amp_tol=amp_tol)
        summ = res.summary(str(s.run.path))
        _write_check(s.run, res)
        s.run.set_results(summ, key=["twr_at.-1", "twr_at.1", "drifted", "drift_hz",
                                     "recalibrate_advised"])
    if json_out:
        emit_json(summ)
    else:
        for end, d in res.drift.items():
            then = f"{d['twr_then']:.4f}" if d["twr_then"] is not None else "?"
            amp_txt = (f", amplitude {d['amplitude_change_pct']:+.1f}%"
                       if "amplitude_change_pct" in d else "")
            bound = (f"bound {d['bound_then']:.4f}" if d.get("bound_then") is not None
                     else "no bound")
            err.print(f"u = {end}: TWR {d['twr_now']:.4f} (at calibration {then}, {bound})"
                      f"{amp_txt}")
        _print_check(res)
    if res.recalibrate_advised:
        what = ("re-calibration advised: " + "; ".join(res.advice) if res.advice
                else "the calibration has drifted: " + "; ".join(res.missed))
        raise CriterionNotMet(what,
                              hint="run `labctl resonance` and `labctl calibrate` again")


def _print_check(res) -> None:
    """The check's verdict lines (stderr)."""
    from labctl.cli.console import err

    verdict = "DRIFTED: " + "; ".join(res.missed) if res.missed else "ok"
    err.print(f"calibration {res.source}: {verdict}"
              f" (RMS amplitude {res.mean_rms_m * 1e6:.3f} um)")
    if res.drift_hz is None:
        err.print("drift of the resonance: unknown (the calibration has no tracking "
                  "reference)")
        return
    twr = ", ".join(f"u = {e}: {t:.4f}" for e, t in (res.tracked_twr or {}).items())
    err.print(f"drift of the resonance since the calibration {res.drift_hz:+.2f} Hz "
              f"(tracking covers +-{res.range_hz:.1f} Hz)"
              + (f"; TWR at the tracked frequency {twr}" if twr else ""))
    err.print("re-calibration advised: " + "; ".join(res.advice) if res.advice
              else "re-calibration not needed: tracking holds the calibrated operating point")


def _write_check(run, res) -> None:
    """The check's default plot: TWR now (and at the calibration) against u at the ends."""
    import numpy as np

    ends = sorted(res.rows, key=float)
    then = [res.drift[e]["twr_then"] for e in ends]
    run.write_nxdata(
        "twr_check", signal=("twr", np.array([res.rows[e]["twr"] for e in ends]), "1"),
        axes=[("u", np.array([float(e) for e in ends]), "1")],
        extra=[("twr_at_calibration", np.array([np.nan if t is None else t for t in then],
                                               dtype=float), "1"),
               ("rms", np.array([res.rows[e]["rms_m"] for e in ends]), "m")],
        default=True)


def register(app: typer.Typer) -> None:
    app.command("resonance")(guarded(resonance_command))
    app.command("calibrate")(guarded(calibrate_command))
