"""``labctl resonance`` and ``labctl calibrate``: operating frequency, then the TWR = 0 search."""

from __future__ import annotations

from pathlib import Path

import typer

from labctl.cli.commands.common import (
    BENCH_OPTION,
    FIGURE_FORMAT_OPTION,
    JSON_OPTION,
    OUT_OPTION,
    figure_stem,
    progress_bar,
    start_run,
)
from labctl.cli.commands.guard import guarded


def resonance_command(
    bench_file: Path | None = BENCH_OPTION,
    centre_hz: float | None = typer.Option(None, "--centre", help="Centre of the band, Hz "
                                           "(default: the bench's nominal frequency)."),
    span_hz: float = typer.Option(1000.0, "--span", help="Width of the coarse band, Hz."),
    coarse_points: int = typer.Option(26, "--coarse-points", help="Frequencies, coarse pass."),
    fine_points: int = typer.Option(31, "--fine-points", help="Frequencies, fine pass."),
    drive: float = typer.Option(0.3, "--drive", help="Drive amplitude, fraction of full scale."),
    out: Path = OUT_OPTION,
    figure_format: str = FIGURE_FORMAT_OPTION,
    json_out: bool = JSON_OPTION,
) -> None:
    """Find the working doublet: modal frequencies, Q, split, and the operating frequency."""
    import numpy as np

    from labctl.cli import plots
    from labctl.cli.benchctx import open_bench
    from labctl.cli.console import emit_json, err
    from labctl.core.config import resolve_bench
    from procedures.resonance import ResonanceParams, find_resonance, summary

    fmt = plots.check_format(figure_format)
    loaded = resolve_bench(bench_file)
    st = loaded.config.stator
    params = ResonanceParams(k=st["k"], centre_hz=centre_hz or st["nominal_freq_Hz"],
                             span_hz=span_hz, coarse_points=coarse_points,
                             fine_points=fine_points, drive=drive)
    with open_bench(loaded, out=out) as (bench, _info):
        params.validate(bench.limits.max_amplitude)
        run = start_run(out, "resonance", params.__dict__, loaded.config.describe(),
                        bench_id=bench.bench_id)
        bar, step = progress_bar(2 * (params.coarse_points + params.fine_points), "resonance")
        with run, bar:
            res = find_resonance(bench, run, params, progress=step)
            fit = res.fit
            y = res.responses
            run.write_nxdata("response", signal=("magnitude", np.abs(y), "m"),
                             axes=[("freq", res.freqs_hz, "Hz")],
                             extra=[("response", y, "m")], default=True,
                             attrs={"columns": "C, S of actuator 1 alone; C, S of actuator "
                                    "2 alone; per unit drive"})
            dense = np.linspace(res.freqs_hz.min(), res.freqs_hz.max(), 400)
            model = fit.predict(dense)
            names = ["C (act. 1)", "S (act. 1)", "C (act. 2)", "S (act. 2)"]
            files = plots.response_figure(figure_stem(run, "response"), fmt, res.freqs_hz, y,
                                          dense, model, names, fit.freqs_hz,
                                          title=f"Doublet: {fit.freqs_hz[0]:.1f} / "
                                          f"{fit.freqs_hz[1]:.1f} Hz, Q {fit.q_factors[0]:.0f}"
                                          f" / {fit.q_factors[1]:.0f}")
            for f in files:
                run.add_file(f, role="figure" if f.suffix != ".csv" else "figure-data")
            out_summary = {**summary(res), "run_file": str(run.path),
                           "figures": [str(f) for f in files]}
            run.set_results(out_summary, key=["operating_hz", "split_hz", "q_factors"])
            run.provide("resonance", res.entry(), state=run_state(out, bench.bench_id))
    if json_out:
        emit_json(out_summary)
        return
    err.print(f"modal frequencies {fit.freqs_hz[0]:.2f} Hz and {fit.freqs_hz[1]:.2f} Hz "
              f"(+- {fit.freqs_sigma_hz[0]:.2f}, {fit.freqs_sigma_hz[1]:.2f}); split "
              f"{fit.split_hz:.2f} Hz; Q {fit.q_factors[0]:.0f}, {fit.q_factors[1]:.0f}; "
              f"time constant {fit.time_constant_s * 1e3:.2f} ms")
    err.print(f"[bold]operating frequency {fit.operating_hz:.2f} Hz[/bold] (stored as the "
              "bench's current resonance)")
    for f in files:
        err.print(f"figure: {f}")


def run_state(out: Path, bench_id: str):
    from labctl.core.benchstate import BenchState

    return BenchState(out, bench_id)


def calibrate_command(
    bench_file: Path | None = BENCH_OPTION,
    drive: float = typer.Option(0.5, "--drive", help="Drive amplitude per actuator at the "
                                "travelling-wave points, fraction of full scale."),
    freq_hz: float | None = typer.Option(None, "--freq", help="Drive frequency, Hz (default: "
                                         "the current resonance, else the nominal one)."),
    resonance: Path | None = typer.Option(None, "--resonance", help="Use this resonance run "
                                          "instead of the bench's current one."),
    verify_points: int = typer.Option(21, "--verify-points", help="u values of each "
                                      "verification sweep (counted apart)."),
    level: bool = typer.Option(True, "--level/--no-level", help="Scale the drive along the "
                               "path so the RMS amplitude (the lift) stays constant."),
    check: bool = typer.Option(False, "--check", help="Only verify the current calibration "
                               "(TWR at u = +-1, amplitude) and report its drift."),
    calibration: Path | None = typer.Option(None, "--calibration", help="With --check: the "
                                            "calibration run to verify."),
    check_twr: float = typer.Option(0.03, "--check-twr", help="With --check: largest TWR "
                                    "accepted at u = +-1."),
    check_amplitude: float = typer.Option(10.0, "--check-amplitude", help="With --check: "
                                          "largest change of the wave amplitude since the "
                                          "calibration, %."),
    out: Path = OUT_OPTION,
    figure_format: str = FIGURE_FORMAT_OPTION,
    json_out: bool = JSON_OPTION,
) -> None:
    """Online TWR = 0 search: the travelling-wave points, the Eq. 28 line, the remap of u."""
    import numpy as np

    from labctl.cli import plots
    from labctl.cli.benchctx import open_bench
    from labctl.cli.console import emit_json, err
    from labctl.core.config import resolve_bench
    from labctl.core.errors import CriterionNotMet
    from labctl.core.wavemap import ideal_twr
    from procedures.calibrate import CalibrateParams, calibrate, check_targets, summary
    from procedures.resonance import settle_time

    if check:
        return _check(bench_file, calibration, out, json_out, check_twr, check_amplitude)
    fmt = plots.check_format(figure_format)
    loaded = resolve_bench(bench_file)
    st = loaded.config.stator
    with open_bench(loaded, out=out) as (bench, _info):
        state = run_state(out, bench.bench_id)
        run = start_run(out, "calibrate", {}, loaded.config.describe(),
                        bench_id=bench.bench_id)
        with run:
            res_entry = run.use("resonance", state, resonance)
            freq = freq_hz or (res_entry or {}).get("operating_hz") or st["nominal_freq_Hz"]
            if res_entry is None and freq_hz is None:
                err.print("[yellow]no resonance measured for this bench[/yellow]: using the "
                          f"nominal {freq:g} Hz and a 0.1 s settle (run `labctl resonance`)")
            params = CalibrateParams(k=st["k"], freq_hz=float(freq), drive=drive,
                                     settle_s=settle_time(res_entry),
                                     verify_points=verify_points, level_amplitude=level)
            params.validate(bench.limits.max_amplitude)
            run.set_results({"params": params.__dict__})
            bar, step = progress_bar(14 + 2 * params.verify_points, "calibrate")
            with bar:
                result = calibrate(bench, run, params, progress=step)
            summ = summary(result)
            uu = result.after["u"]
            run.write_nxdata("verification", signal=("twr_after", result.after["twr"], "1"),
                             axes=[("u", uu, "1")],
                             extra=[("twr_before", result.before["twr"], "1"),
                                    ("twr_ideal", ideal_twr(uu), "1"),
                                    ("swr_inv_after", result.after["swr_inv"], "1"),
                                    ("swr_inv_before", result.before["swr_inv"], "1"),
                                    ("rms_after", result.after["rms"], "m"),
                                    ("rms_before", result.before["rms"], "m")], default=True)
            run.write_nxdata("control_path", signal=("v", result.remap_v, "1"),
                             axes=[("u", result.remap_u, "1")],
                             extra=[("amplitude", result.amplitudes, "1")])
            files = plots.curves(
                figure_stem(run, "twr-u"), fmt, uu,
                [(result.before["twr"], "measured, Eq. 27"),
                 (result.after["twr"], "calibrated"),
                 (ideal_twr(uu), "simulated (ideal bench, Eq. 27)"),
                 (result.before["swr_inv"], "measured, Eq. 27"),
                 (result.after["swr_inv"], "calibrated"),
                 (np.sign(uu) * (1 - ideal_twr(uu)) / (1 + ideal_twr(uu)), "simulated")],
                xlabel="u (1)", ylabel="ratio (1)", panels=[0, 0, 0, 1, 1, 1],
                styles=["o-", "s-", "k--", "o-", "s-", "k--"],
                panel_labels=["TWR (1)", "SWR$^{-1}$ (1)"],
                title="TWR and SWR$^{-1}$ along u: simulated, measured, calibrated (Fig. 13)")
            for f in files:
                run.add_file(f, role="figure" if f.suffix != ".csv" else "figure-data")
            missed = check_targets(result, params)
            summ.update({"run_file": str(run.path), "figures": [str(f) for f in files],
                         "calibration": str(run.path), "targets_met": not missed,
                         "freq_hz": params.freq_hz})
            run.set_results(summ, key=["line.s2", "line.c2", "line.s3", "line.c3",
                                       "twr_at.-1", "twr_at.1", "measurements"])
            if missed:
                summ["calibration"] = None
                if json_out:
                    emit_json(summ)
                raise CriterionNotMet("calibration missed its targets: " + "; ".join(missed),
                                      hint="nothing was stored as the bench's calibration; "
                                      "see the run file's verification data")
            after = result.after
            ends = {"-1": float(after["rms"][0]), "1": float(after["rms"][-1])}
            run.provide("calibration", {**result.calibration_entry(),
                                        "freq_hz": params.freq_hz,
                                        "settle_s": params.settle_s,
                                        # what --check compares against
                                        "twr_at": result.twr_at(), "rms_at_m": ends},
                        state=state)
    if json_out:
        emit_json(summ)
        return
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
    err.print(f"captures: {summ['measurements']} for the calibration, "
              f"{summ['verification_captures']} for verification")
    for f in files:
        err.print(f"figure: {f}")


def eq28(s2: float, c2: float, s3: float, c3: float) -> str:
    """The line in the paper's Eq. 28 form, signs written out."""
    def term(s: float, c: float) -> str:
        return f"({s:+.4f} u {'+' if c >= 0 else '-'} {abs(c):.4f}) pi"
    return f"phi2(u) = {term(s2, c2)}, phi3(u) = {term(-s3, c3)}"


def _check(bench_file: Path | None, calibration: Path | None, out: Path,
           json_out: bool, twr_tol: float, amp_tol: float) -> None:
    """A few captures verifying the current calibration; exit 4 when it has drifted."""
    import numpy as np

    from labctl.cli.benchctx import open_bench
    from labctl.cli.console import emit_json, err
    from labctl.core.config import resolve_bench
    from labctl.core.errors import CriterionNotMet
    from procedures.capture import capture_current, energise

    loaded = resolve_bench(bench_file)
    with open_bench(loaded, out=out) as (bench, _info):
        state = run_state(out, bench.bench_id)
        run = start_run(out, "calibrate-check", {}, loaded.config.describe(),
                        bench_id=bench.bench_id)
        with run:
            cal = run.use("calibration", state, calibration, required=True)
            if calibration is not None:
                bench.fpga.load_calibration(cal, source=str(calibration))
            bench.fpga.frequency_hz = float(cal.get("freq_hz", loaded.config.stator[
                "nominal_freq_Hz"]))
            energise(bench)
            rows = {}
            for u in (-1.0, 1.0):
                bench.fpga.ramp_to_u(u)
                cap = capture_current(bench, loaded.config.stator["k"],
                                      settle_s=float(cal.get("settle_s", 0.1)))
                rows[f"{u:+.0f}".replace("+", "")] = {"twr": cap.twr, "swr_inv": cap.swr_inv,
                                                      "rms_m": cap.rms}
            then_twr = cal.get("twr_at") or {}
            then_rms = cal.get("rms_at_m") or {}
            drift = {}
            for end, r in rows.items():
                d = {"twr_then": then_twr.get(end), "twr_now": r["twr"]}
                if then_rms.get(end):
                    d["amplitude_change_pct"] = 100 * (r["rms_m"] / then_rms[end] - 1)
                drift[end] = d
            worst = max(r["twr"] for r in rows.values())
            amp = [abs(d["amplitude_change_pct"]) for d in drift.values()
                   if "amplitude_change_pct" in d]
            missed = []
            if not worst <= twr_tol:
                missed.append(f"TWR {worst:.4f} at the travelling-wave ends exceeds {twr_tol}")
            if amp and not max(amp) <= amp_tol:
                missed.append(f"the wave amplitude changed by {max(amp):.1f}% since the "
                              f"calibration (tolerance {amp_tol:g}%)")
            source = str(Path(cal.get("source", "")).resolve()) if cal.get("source") else None
            summ = {"calibration": source, "twr_at": {k: v["twr"] for k, v in rows.items()},
                    "rms_m": {k: v["rms_m"] for k, v in rows.items()}, "drift": drift,
                    "twr_tolerance": twr_tol, "amplitude_tolerance_pct": amp_tol,
                    "drifted": bool(missed), "run_file": str(run.path), "captures": 2}
            run.set_results(summ, key=["twr_at.-1", "twr_at.1", "drifted"])
    if json_out:
        emit_json(summ)
    else:
        for end, d in drift.items():
            then = f"{d['twr_then']:.4f}" if d["twr_then"] is not None else "?"
            amp_txt = (f", amplitude {d['amplitude_change_pct']:+.1f}%"
                       if "amplitude_change_pct" in d else "")
            err.print(f"u = {end}: TWR {d['twr_now']:.4f} (at calibration {then}){amp_txt}")
        err.print(f"calibration {source}: {'DRIFTED: ' + '; '.join(missed) if missed else 'ok'}"
                  f" (RMS amplitude {np.mean([r['rms_m'] for r in rows.values()]) * 1e6:.3f} um)")
    if missed:
        raise CriterionNotMet("the calibration has drifted: " + "; ".join(missed),
                              hint="run `labctl calibrate` again")


def register(app: typer.Typer) -> None:
    app.command("resonance")(guarded(resonance_command))
    app.command("calibrate")(guarded(calibrate_command))
