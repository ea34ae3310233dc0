"""``labctl tune``: design the position controller from the measured plant and friction."""

from __future__ import annotations

from pathlib import Path

import typer

from labctl.cli.commands.common import (
    BENCH_OPTION,
    FIGURE_FORMAT_OPTION,
    JSON_OPTION,
    OUT_OPTION,
)
from labctl.cli.commands.guard import guarded


def tune_command(
    bench_file: Path | None = BENCH_OPTION,
    plant_run: Path | None = typer.Option(None, "--plant", help="Take the plant from this "
                                          "`labctl tf` run (default: the bench's current)."),
    friction_run: Path | None = typer.Option(None, "--friction", help="Take the friction "
                                             "from this `labctl sweep` run (default: the "
                                             "bench's current)."),
    crossover: float | None = typer.Option(None, "--crossover", help="Crossover frequency, "
                                           "Hz (default: chosen by predicted settling)."),
    phase_margin: float = typer.Option(60.0, "--phase-margin", help="Phase margin at the "
                                       "crossover, degrees."),
    min_gain_margin: float = typer.Option(6.0, "--min-gain-margin", help="Least gain margin "
                                          "over the robustness set, dB."),
    compensation: str = typer.Option("auto", "--compensation", help="Friction compensation: "
                                     "auto, none, deadzone or integral."),
    choose: str = typer.Option("predicted", "--choose", help="Pick the compensation by the "
                               "predicted responses, or `measured`: step-test each on the "
                               "bench and keep the best."),
    step_deg: float = typer.Option(90.0, "--step-deg", help="Design / verification step, deg."),
    hold_s: float = typer.Option(15.0, "--hold", help="Time the step is held, s."),
    verify: bool = typer.Option(False, "--verify", help="Run the step on the bench with the "
                                "design and with the hand-tuned baseline; plot predicted and "
                                "measured together."),
    baseline: str = typer.Option("2,0.5,1.5", "--baseline", help="Hand-tuned kp,ki,kd "
                                 "measured by --verify for comparison (docs/control.md)."),
    out: Path = OUT_OPTION,
    figure_format: str = FIGURE_FORMAT_OPTION,
    json_out: bool = JSON_OPTION,
) -> None:
    """PID + friction compensation from the plant (`labctl tf`) and friction (`labctl sweep`)."""
    from dataclasses import asdict

    from labctl.cli import plots
    from labctl.cli.commands.common import bench_run, parse_floats
    from labctl.cli.console import emit_json, err
    from labctl.core.config import resolve_bench
    from labctl.core.errors import CriterionNotMet, InputError
    from procedures.tuning import tune

    fmt = plots.check_format(figure_format)
    if choose not in ("predicted", "measured"):
        raise InputError(f"--choose {choose!r}: use predicted or measured")
    base_gains = parse_floats(baseline, "--baseline", count=3)
    loaded = resolve_bench(bench_file)
    params = _params(loaded.config.controller, crossover, phase_margin, min_gain_margin,
                     compensation, step_deg, hold_s)
    with bench_run(loaded, out, "tune", asdict(params)) as s:
        result = tune(s.bench, s.run, s.state, params, plant_run=plant_run,
                      friction_run=friction_run, choose=choose, verify=verify,
                      baseline=base_gains, report=err.print)
        files, summary = _write(s, fmt, result)
    if json_out:
        emit_json(summary)
    else:
        _print(result, files)
    if missed := result.missed_targets():
        raise CriterionNotMet(missed, hint="try --choose measured, or another --crossover")


def _params(ctl: dict, crossover: float | None, phase_margin: float, min_gain_margin: float,
            compensation: str, step_deg: float, hold_s: float):  # -> TuneParams
    """The design targets, validated: refused before the bench is opened (exit 2)."""
    import math

    from procedures.tune import TuneParams

    params = TuneParams(crossover_hz=crossover, phase_margin_deg=phase_margin,
                        min_gain_margin_db=min_gain_margin, compensation=compensation,
                        step_rad=math.radians(step_deg), hold_s=hold_s,
                        rate_hz=float(ctl.get("loop_rate_Hz", 1000.0)),
                        u_limit=float(ctl.get("u_limit", 1.0)))
    params.validate()
    return params


def _write(s, fmt: str, result) -> tuple[list[Path], dict]:
    """Data, figure and results of the run; returns the figure files and the summary."""
    _write_nxdata(s.run, result)
    files = s.figures(_step_figure(s.stem("step"), fmt, result))
    summary = result.summary(str(s.run.path), [str(f) for f in files])
    s.run.set_results(summary, key=["compensation", "crossover_hz", "gain_margin_db",
                                    "phase_margin_deg"])
    return files, summary


def _write_nxdata(run, result) -> None:
    """The run's default NXdata: the measured verification, else the predicted step."""
    pred, v = result.prediction, result.verification
    if v is None:
        run.write_nxdata("prediction", signal=("position", pred.theta, "rad"),
                         axes=[("t", pred.t, "s")],
                         extra=[("reference", pred.ref, "rad"), ("u", pred.u, "1")],
                         default=True)
        return
    n, res, hand = v.n, v.design, v.baseline
    run.write_nxdata("verify", signal=("position", res.theta[:n], "rad"),
                     axes=[("t", pred.t[:n], "s")],
                     extra=[("predicted", pred.theta[:n], "rad"),
                            ("baseline", hand.theta[:n], "rad"),
                            ("u", res.u[:n], "1"),
                            ("u_predicted", pred.u[:n], "1"),
                            ("u_baseline", hand.u[:n], "1")], default=True)


def _step_figure(stem: Path, fmt: str, result) -> list[Path]:
    """Predicted (and with --verify measured) step of the design, with u below."""
    import math

    import numpy as np

    from labctl.cli import plots

    pred, v, c = result.prediction, result.verification, result.chosen
    series = [(pred.ref, "reference"), (pred.theta, "predicted"), (pred.u, "u predicted")]
    panels, styles = [0, 0, 1], ["k--", "-", "-"]
    x = pred.t
    if v is not None:
        n, res, hand = v.n, v.design, v.baseline
        x = x[:n]
        series = [(pred.ref[:n], "reference"), (pred.theta[:n], "tune, predicted"),
                  (res.theta[:n], "tune, measured"),
                  (hand.theta[:n], "hand-tuned, measured"),
                  (pred.u[:n], "u tune, predicted"), (res.u[:n], "u tune, measured"),
                  (hand.u[:n], "u hand-tuned, measured")]
        panels, styles = [0, 0, 0, 0, 1, 1, 1], ["k--", "-", "-", ":", "-", "-", ":"]
    title = (f"{math.degrees(result.params.step_rad):g} deg step: {c.compensation} at "
             f"{c.crossover_hz:.3g} Hz (GM {c.margins.gain_margin_db:.1f} dB, "
             f"PM {c.margins.phase_margin_deg:.0f} deg)")
    return plots.curves(stem, fmt, np.asarray(x), series, xlabel="time (s)", ylabel="",
                        panels=panels, styles=styles, panel_labels=["angle (rad)", "u (1)"],
                        title=title)


def _print(result, files: list[Path]) -> None:
    import math

    from labctl.cli.console import err
    from procedures.steptest import StepMetrics
    from procedures.tuning import format_metrics

    c = result.chosen
    lp = c.loop
    law = (f", settling law: Coulomb u {lp['deadzone']:.3g}, rest within "
           f"{lp['rest_band'] * result.model.cpr / (2 * math.pi):.2g} counts"
           if lp.get("rest_band") else "")
    err.print(f"design: {c.compensation} at crossover {c.crossover_hz:.3g} Hz: kp "
              f"{lp['kp']:.4g}, ki {lp['ki']:.4g}, kd {lp['kd']:.4g}, d-filter "
              f"{lp['d_filter_hz']:.3g} Hz{law}")
    err.print(f"margins: gain {c.margins.gain_margin_db:.1f} dB, phase "
              f"{c.margins.phase_margin_deg:.1f} deg; worst over resonance +-20 % and the "
              f"gain range: {c.worst_gain_margin_db:.1f} dB, "
              f"{c.worst_phase_margin_deg:.1f} deg")
    names = set(StepMetrics.__dataclass_fields__)
    for row in result.comparison():
        m = StepMetrics(**{k: v for k, v in row.items() if k in names})
        # measured rows: the error that lasts (labctl step-test's), not the log's
        err.print(f"{row['controller']:24s} {format_metrics(m, row.get('final_error_counts'))}")
    for note in result.design.notes:
        err.print(f"[yellow]note:[/yellow] {note}")
    err.print("stored as the bench's controller: `labctl step-test` and `labctl move` use "
              "it")
    for f in files:
        err.print(f"figure: {f}")


def register(app: typer.Typer) -> None:
    app.command("tune")(guarded(tune_command))
