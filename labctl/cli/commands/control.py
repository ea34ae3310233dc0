"""``labctl step-test`` and ``labctl move``: closed-loop positioning on the FPGA's loop."""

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

GAIN_HELP = "(default: the latest `labctl tune` design, else the bench's [controller])"


def _loop_settings(bench, state, run, kp, ki, kd, d_filter, rate) -> tuple[dict, str]:
    """Gains from the options, else the bench's current controller, else its TOML."""
    given = {k: float(v) for k, v in (("kp", kp), ("ki", ki), ("kd", kd),
                                      ("d_filter_hz", d_filter), ("rate_hz", rate))
             if v is not None}
    base = dict(bench.config.controller)
    toml = dict(kp=base["kp"], ki=base["ki"], kd=base["kd"],
                d_filter_hz=base["derivative_filter_Hz"], rate_hz=base["loop_rate_Hz"])
    source = f"the controller section of {bench.config.source}"
    if given:
        # gains on the command line: a plain PID on the bench file's settings, never mixed
        # with a tuned design's compensations
        loop = {**toml, **given}
        source = f"{', '.join(given)} from the command line, the rest from {source}"
    elif (entry := run.use("controller", state)) is not None:
        loop = {k: entry[k] for k in ("kp", "ki", "kd", "d_filter_hz", "rate_hz", "deadzone",
                                      "dz_band", "kff_v", "antiwindup", "kaw") if k in entry}
        source = f"controller from {entry.get('source')}"
    else:
        loop = toml
    lim = float(base["u_limit"])
    loop.setdefault("u_min", -lim)
    loop.setdefault("u_max", lim)
    return loop, source


def step_test_command(
    bench_file: Path | None = BENCH_OPTION,
    step_deg: str = typer.Option("90", "--step-deg", help="Step size in degrees, or a "
                                 "sequence of steps, e.g. 90,-45,-45."),
    hold_s: float = typer.Option(10.0, "--hold", help="Time each step is held, s."),
    pre_s: float = typer.Option(0.5, "--pre", help="Time before the first step, s."),
    kp: float | None = typer.Option(None, "--kp", help=f"Proportional gain, 1/rad {GAIN_HELP}."),
    ki: float | None = typer.Option(None, "--ki", help="Integral gain, 1/(rad s)."),
    kd: float | None = typer.Option(None, "--kd", help="Derivative gain, s/rad."),
    d_filter: float | None = typer.Option(None, "--d-filter", help="Derivative filter, Hz."),
    rate: float | None = typer.Option(None, "--rate", help="Loop rate, Hz (default 1000)."),
    out: Path = OUT_OPTION,
    figure_format: str = FIGURE_FORMAT_OPTION,
    json_out: bool = JSON_OPTION,
) -> None:
    """Closed-loop position step(s) on the FPGA's PID (section 4.4, Fig. 17) and their metrics."""
    import math

    from labctl.cli import plots
    from labctl.cli.commands.common import bench_run, parse_floats
    from labctl.cli.console import emit_json, err
    from labctl.core.config import resolve_bench
    from procedures.closedloop import energise_calibrated
    from procedures.steptest import StepParams, run_steps

    fmt = plots.check_format(figure_format)
    steps = tuple(math.radians(v) for v in parse_floats(step_deg, "--step-deg"))
    with bench_run(resolve_bench(bench_file), out, "step-test", {}) as s:
        run = s.run
        loop, source = _loop_settings(s.bench, s.state, run, kp, ki, kd, d_filter, rate)
        params = StepParams(steps_rad=steps, pre_s=pre_s, hold_s=hold_s, loop=loop)
        params.validate()
        run.set_results({"params": params.__dict__, "gains_from": source})
        if s.info.get("calibration"):
            run.link("calibration", s.info["calibration"])
        energise_calibrated(s.bench, s.state)
        res = run_steps(s.bench, run, params, progress=lambda m: err.print(m))
        run.write_nxdata("response", signal=("position", res.theta, "rad"),
                         axes=[("t", res.t, "s")],
                         extra=[("reference", res.ref, "rad"), ("u", res.u, "1")],
                         default=True)
        files = s.figures(plots.curves(
            s.stem("step"), fmt, res.t, [(res.ref, "reference"), (res.theta, "position"),
                                         (res.u, "u")], xlabel="time (s)", ylabel="",
            panels=[0, 0, 1], styles=["k--", "-", "-"], panel_labels=["angle (rad)", "u (1)"],
            title=f"Closed-loop step response ({source})"))
        per_step = [m.__dict__ for m in res.metrics]
        summary = {**per_step[0], "steps": per_step, "gains": loop, "gains_from": source,
                   "run_file": str(run.path), "figures": [str(f) for f in files]}
        run.set_results(summary, key=["overshoot_pct", "settling_time_s",
                                      "steady_state_error_counts"])
    if json_out:
        emit_json(summary)
    else:
        _print_steps(res.metrics, steps, loop, source, files)


def _print_steps(metrics, steps, loop: dict, source: str, files: list[Path]) -> None:
    import math

    from labctl.cli.console import err

    for i, m in enumerate(metrics):
        err.print(f"step {i + 1} ({math.degrees(steps[i]):+g} deg): rise {m.rise_time_s:.3f} s, "
                  f"overshoot {m.overshoot_pct:.1f}%, settling (2%) {m.settling_time_s:.3f} s, "
                  f"steady-state error {m.steady_state_error_rad:.2e} rad "
                  f"({m.steady_state_error_counts:.1f} counts), peak |u| {m.peak_abs_u:.2f}")
    err.print(f"gains: kp {loop['kp']:g}, ki {loop['ki']:g}, kd {loop['kd']:g} ({source})")
    for f in files:
        err.print(f"figure: {f}")


def move_command(
    to_deg: float = typer.Option(..., "--to-deg", help="Target angle, degrees (absolute, "
                                 "encoder zero)."),
    hold: bool = typer.Option(False, "--hold", help="Keep holding the position until Ctrl-C."),
    timeout_s: float = typer.Option(30.0, "--timeout", help="Longest move, s."),
    tolerance_deg: float = typer.Option(0.5, "--tolerance-deg", help="Largest final error "
                                        "accepted, degrees (exit 4 beyond it)."),
    bench_file: Path | None = BENCH_OPTION,
    out: Path = OUT_OPTION,
    json_out: bool = JSON_OPTION,
) -> None:
    """Position the rotor with the current controller (the everyday use of the motor)."""
    import math

    from labctl.cli.commands.common import bench_run
    from labctl.cli.console import emit_json, err
    from labctl.core.config import resolve_bench
    from labctl.core.errors import CriterionNotMet, InputError

    if not math.isfinite(to_deg):
        raise InputError(f"--to-deg {to_deg!r} must be finite")
    if not 0 < timeout_s <= 3600:
        raise InputError(f"--timeout {timeout_s:g} s must be in (0, 3600]")
    loaded = resolve_bench(bench_file)
    target = math.radians(to_deg)
    with bench_run(loaded, out, "move", {"to_rad": target, "hold": hold}) as s:
        loop, source = _loop_settings(s.bench, s.state, s.run, None, None, None, None, None)
        final, cpr = _move(s, loop, source, target, to_deg, hold, timeout_s)
        err_counts = (target - final) * cpr / (2 * math.pi)
        summary = {"target_rad": target, "final_rad": final,
                   "error_counts": err_counts, "gains_from": source,
                   "run_file": str(s.run.path)}
        s.run.set_results(summary, key=["final_rad", "error_counts"])
    if json_out:
        emit_json(summary)
    else:
        err.print(f"at {math.degrees(final):.3f} deg ({err_counts:+.1f} counts from target)")
    if abs(math.degrees(target - final)) > tolerance_deg:
        raise CriterionNotMet(f"the rotor stopped {math.degrees(target - final):.3f} deg from "
                              f"the target (tolerance {tolerance_deg:g} deg)",
                              hint="tune the controller (`labctl tune`) or raise --timeout")


def _move(s, loop: dict, source: str, target: float, to_deg: float, hold: bool,
          timeout_s: float) -> tuple[float, int]:
    """Run the loop to ``target`` (rad), logging it; returns the final angle (rad) and cpr."""
    import math

    import numpy as np

    from drivers import LoopSettings
    from labctl.cli.console import err
    from procedures.closedloop import energise_calibrated

    bench = s.bench
    bench.fpga.configure_loop(LoopSettings(**{**LoopSettings.from_controller(
        bench.config.controller).__dict__, **loop}))
    energise_calibrated(bench, s.state)
    stream = s.run.stream("loop_log", {"t": "s", "reference": "rad", "position": "rad",
                                       "u": "1"})
    start = bench.encoder.read().theta_rad
    err.print(f"moving from {math.degrees(start):.2f} deg to {to_deg:.2f} deg "
              f"({source}){'; holding until Ctrl-C' if hold else ''}")
    t_off = 0.0
    while True:
        log = bench.fpga.run_loop([(0.0, target)], 60.0 if hold else timeout_s,
                                  relative=False)
        bench.check()
        stream.append_many({"t": log.t_s - log.t_s[0] + t_off, "reference": log.ref_rad,
                            "position": log.theta_rad, "u": np.asarray(log.u)})
        t_off += float(log.t_s[-1] - log.t_s[0])
        if not hold:
            return float(log.theta_rad[-1]), log.cpr


def register(app: typer.Typer) -> None:
    app.command("step-test")(guarded(step_test_command))
    app.command("move")(guarded(move_command))
