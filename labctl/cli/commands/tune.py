"""``labctl tune``: design the position controller from the measured plant and friction."""

from __future__ import annotations

from pathlib import Path

import typer

from labctl.cli.commands.common import (
    BENCH_OPTION,
    FIGURE_FORMAT_OPTION,
    JSON_OPTION,
    OUT_OPTION,
    figure_stem,
    start_run,
)
from labctl.cli.commands.guard import guarded


class _Prefixed:
    """A run whose streams get a prefix: several step tests in one run file."""

    def __init__(self, run, prefix: str) -> None:
        self._run, self._prefix = run, prefix

    def stream(self, name: str, columns, **kw):
        return self._run.stream(f"{self._prefix}_{name}", columns, **kw)


def _measure(bench, run, loop: dict, params, prefix: str):
    """One step test of ``loop`` on the bench (streams ``<prefix>_loop_log``)."""
    from procedures.steptest import StepParams, run_steps

    sp = StepParams(steps_rad=(params.step_rad,), pre_s=params.pre_s, hold_s=params.hold_s,
                    loop=loop)
    return run_steps(bench, _Prefixed(run, prefix), sp)


def _fmt(m) -> str:
    return (f"overshoot {m.overshoot_pct:5.1f} %, settling {m.settling_time_s:6.2f} s, "
            f"error {m.steady_state_error_counts:+6.1f} counts, rise {m.rise_time_s:.2f} s")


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
    import math
    from dataclasses import asdict

    import numpy as np

    from labctl.cli import plots
    from labctl.cli.benchctx import open_bench
    from labctl.cli.commands.common import parse_floats
    from labctl.cli.commands.control import _energised
    from labctl.cli.console import emit_json, err
    from labctl.core.benchstate import BenchState
    from labctl.core.config import resolve_bench
    from labctl.core.errors import CriterionNotMet, InputError
    from labctl.core.store.reader import open_run
    from procedures.tune import (
        HAND_TUNED,
        TuneParams,
        best_per_compensation,
        design,
        plant_model,
        score,
        simulate_step,
        sweep_points_of,
    )

    fmt = plots.check_format(figure_format)
    if choose not in ("predicted", "measured"):
        raise InputError(f"--choose {choose!r}: use predicted or measured")
    base_gains = parse_floats(baseline, "--baseline", count=3)
    loaded = resolve_bench(bench_file)
    ctl = loaded.config.controller
    params = TuneParams(crossover_hz=crossover, phase_margin_deg=phase_margin,
                        min_gain_margin_db=min_gain_margin, compensation=compensation,
                        step_rad=math.radians(step_deg), hold_s=hold_s,
                        rate_hz=float(ctl.get("loop_rate_Hz", 1000.0)),
                        u_limit=float(ctl.get("u_limit", 1.0)))
    params.validate()  # refused before the bench is opened (exit 2)
    with open_bench(loaded, out=out) as (bench, info):
        state = BenchState(out, bench.bench_id)
        run = start_run(out, "tune", {k: v for k, v in asdict(params).items()},
                        loaded.config.describe(), bench_id=bench.bench_id)
        with run:
            plant = run.use("plant", state, plant_run, required=True)
            friction = run.use("friction", state, friction_run)
            sweep = None
            if friction is not None and friction.get("source"):
                try:
                    sweep = sweep_points_of(open_run(friction["source"]))
                except InputError:
                    sweep = None
            pm = plant_model(plant, friction, sweep, cpr=bench.fpga.encoder_cpr)
            err.print(f"plant: K {pm.model.gain:.4g} rad/s^2 per u at u0, small-signal "
                      f"{pm.small_signal_gain:.4g}; poles {pm.model.pole_freq_hz:.3f} Hz, "
                      f"zeros {pm.model.zero_freq_hz:.3f} Hz; Coulomb friction at u = "
                      f"{pm.coulomb_u():.4f}")
            d = design(pm, params)
            chosen = d.chosen
            measured: dict[str, object] = {}
            base_loop = {**HAND_TUNED, "kp": base_gains[0], "ki": base_gains[1],
                         "kd": base_gains[2], "deadzone": 0.0, "antiwindup": 1,
                         "u_min": -params.u_limit, "u_max": params.u_limit,
                         "rate_hz": params.rate_hz}
            if choose == "measured" or verify:
                _energised(bench, state)
            if choose == "measured":
                best = best_per_compensation(d)
                for comp, cand in best.items():
                    res = _measure(bench, run, cand.loop, params, f"choose_{comp}")
                    measured[comp] = res
                    err.print(f"measured {comp:8s} at {cand.crossover_hz:g} Hz: "
                              f"{_fmt(res.metrics[0])}")
                comp = min(measured, key=lambda c: score(measured[c].metrics[0], params))
                from procedures.tune import candidate

                chosen = candidate(pm, params, best[comp].crossover_hz, comp) or best[comp]
                chosen.prediction = best[comp].prediction
                d.chosen = chosen
            entry = d.controller_entry()
            entry["chosen_by"] = choose
            run.provide("controller", entry, state=state)
            # robustness of the stored design, predicted (tests plant the same on emulators)
            robust = {}
            for name, kw in (("resonance -20%", {"resonance": 0.8}),
                             ("resonance +20%", {"resonance": 1.2}),
                             ("friction x2", {"friction": 2.0})):
                p = simulate_step(pm.scaled(**kw), chosen.loop, params.step_rad,
                                  pre_s=params.pre_s, hold_s=params.hold_s)
                robust[name] = asdict(p.metrics)
            pred = chosen.prediction
            series = [(pred.ref, "reference"), (pred.theta, "predicted"), (pred.u, "u predicted")]
            panels, styles = [0, 0, 1], ["k--", "-", "-"]
            x = pred.t
            table = [{"controller": "tune (predicted)", **asdict(pred.metrics)}]
            if verify:
                res = measured.get(chosen.compensation) if choose == "measured" else None
                if res is None:
                    res = _measure(bench, run, chosen.loop, params, "verify")
                hand = _measure(bench, run, base_loop, params, "baseline")
                n = min(len(x), len(res.t), len(hand.t))
                x = x[:n]
                series = [(pred.ref[:n], "reference"), (pred.theta[:n], "tune, predicted"),
                          (res.theta[:n], "tune, measured"),
                          (hand.theta[:n], "hand-tuned, measured"),
                          (pred.u[:n], "u tune, predicted"), (res.u[:n], "u tune, measured"),
                          (hand.u[:n], "u hand-tuned, measured")]
                panels, styles = [0, 0, 0, 0, 1, 1, 1], ["k--", "-", "-", ":", "-", "-", ":"]
                table += [{"controller": "tune (measured)", **asdict(res.metrics[0])},
                          {"controller": "hand-tuned (measured)", **asdict(hand.metrics[0])}]
                run.write_nxdata("verify", signal=("position", res.theta[:n], "rad"),
                                 axes=[("t", x, "s")],
                                 extra=[("predicted", pred.theta[:n], "rad"),
                                        ("baseline", hand.theta[:n], "rad"),
                                        ("u", res.u[:n], "1"),
                                        ("u_predicted", pred.u[:n], "1"),
                                        ("u_baseline", hand.u[:n], "1")], default=True)
            else:
                run.write_nxdata("prediction", signal=("position", pred.theta, "rad"),
                                 axes=[("t", pred.t, "s")],
                                 extra=[("reference", pred.ref, "rad"), ("u", pred.u, "1")],
                                 default=True)
            c = chosen
            title = (f"{math.degrees(params.step_rad):g} deg step: {c.compensation} at "
                     f"{c.crossover_hz:.3g} Hz (GM {c.margins.gain_margin_db:.1f} dB, "
                     f"PM {c.margins.phase_margin_deg:.0f} deg)")
            files = plots.curves(figure_stem(run, "step"), fmt, np.asarray(x), series,
                                 xlabel="time (s)", ylabel="", panels=panels, styles=styles,
                                 panel_labels=["angle (rad)", "u (1)"], title=title)
            for f in files:
                run.add_file(f, role="figure" if f.suffix != ".csv" else "figure-data")
            summary = {**d.summary(), "controller": entry, "robustness_predicted": robust,
                       "comparison": table, "choose": choose, "verified": verify,
                       "run_file": str(run.path), "figures": [str(f) for f in files],
                       "plant_from": plant.get("source"),
                       "friction_from": (friction or {}).get("source")}
            if measured:
                summary["measured_candidates"] = {k: asdict(v.metrics[0])
                                                  for k, v in measured.items()}
            summary["kp"], summary["ki"], summary["kd"] = (c.loop["kp"], c.loop["ki"],
                                                           c.loop["kd"])
            summary["gain_margin_db"] = c.margins.gain_margin_db
            summary["phase_margin_deg"] = c.margins.phase_margin_deg
            summary["crossover_hz"] = c.crossover_hz
            summary["compensation"] = c.compensation
            run.set_results(summary, key=["compensation", "crossover_hz", "gain_margin_db",
                                          "phase_margin_deg"])
    if json_out:
        emit_json(summary)
    else:
        lp = c.loop
        err.print(f"design: {c.compensation} at crossover {c.crossover_hz:.3g} Hz: kp "
                  f"{lp['kp']:.4g}, ki {lp['ki']:.4g}, kd {lp['kd']:.4g}, d-filter "
                  f"{lp['d_filter_hz']:.3g} Hz, deadzone {lp['deadzone']:.3g} (band "
                  f"{lp['dz_band']:.2g})")
        err.print(f"margins: gain {c.margins.gain_margin_db:.1f} dB, phase "
                  f"{c.margins.phase_margin_deg:.1f} deg; worst over resonance +-20 % and the "
                  f"gain range: {c.worst_gain_margin_db:.1f} dB, "
                  f"{c.worst_phase_margin_deg:.1f} deg")
        for row in table:
            from procedures.steptest import StepMetrics

            m = StepMetrics(**{k: v for k, v in row.items() if k != "controller"})
            err.print(f"{row['controller']:24s} {_fmt(m)}")
        for note in d.notes:
            err.print(f"[yellow]note:[/yellow] {note}")
        err.print("stored as the bench's controller: `labctl step-test` and `labctl move` use "
                  "it")
        for f in files:
            err.print(f"figure: {f}")
    if verify:
        m = table[1]
        if not (m["overshoot_pct"] <= params.max_overshoot_pct
                and abs(m["steady_state_error_counts"]) <= params.max_error_counts):
            raise CriterionNotMet(
                f"the measured step misses a target: overshoot {m['overshoot_pct']:.1f} % "
                f"(<= {params.max_overshoot_pct:g}), error "
                f"{m['steady_state_error_counts']:.1f} counts (<= "
                f"{params.max_error_counts:g}); the design is stored",
                hint="try --choose measured, or another --crossover")


def register(app: typer.Typer) -> None:
    app.command("tune")(guarded(tune_command))
