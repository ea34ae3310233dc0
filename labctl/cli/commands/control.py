"""``labctl step-test`` and ``labctl move``: closed-loop positioning on the FPGA's loop."""

from __future__ import annotations

from pathlib import Path

import typer

from labctl.cli.commands.common import (
    BENCH_OPTION,
    FIGURE_FORMAT_OPTION,
    JSON_OPTION,
    OUT_OPTION,
    TRACK_OPTION,
)
from labctl.cli.commands.guard import guarded

GAIN_HELP = "(default: the latest `labctl tune` design, else the bench's [controller])"
MAX_ERROR_OPTION = typer.Option(2.0, "--max-error-counts", help="Largest accepted error of "
                                "the final (lasting) position, encoder counts; exit 4 beyond.")
MAX_OVERSHOOT_OPTION = typer.Option(10.0, "--max-overshoot-pct", help="Largest accepted "
                                    "overshoot of any step, % of the step; exit 4 beyond.")


def _loop_settings(bench, state, run, kp, ki, kd, d_filter, rate) -> tuple[dict, str]:
    """Gains from the options, else the bench's current controller, else its TOML."""
    from labctl.core.errors import InputError
    from procedures.closedloop import LOOP_KEYS, REST_KEYS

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
        from labctl.cli.console import err
        from procedures.gap import check_level

        warning = check_level(entry, "controller", state.get("calibration"), "labctl tune")
        if warning:
            err.print(f"[yellow]warning[/yellow]: {warning}")
        if float(entry.get("deadzone", 0.0)) > 0 and "rest_band" not in entry:
            raise InputError(f"the bench's controller ({entry.get('source')}) compensates "
                             "friction with the old dead-zone inversion, which hunts at rest",
                             hint="re-run `labctl tune` (its designs hold still)")
        loop = {k: entry[k] for k in (*LOOP_KEYS, *REST_KEYS) if k in entry}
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
    max_error: float = MAX_ERROR_OPTION,
    max_overshoot: float = MAX_OVERSHOOT_OPTION,
    track: bool | None = TRACK_OPTION,
    out: Path = OUT_OPTION,
    figure_format: str = FIGURE_FORMAT_OPTION,
    json_out: bool = JSON_OPTION,
) -> None:
    """Closed-loop position step(s) on the FPGA's loop (section 4.4, Fig. 17): per-step
    metrics and the error of the position that lasts (exit 4 beyond the criteria)."""
    import math

    from labctl.cli import plots
    from labctl.cli.commands.common import (
        bench_run,
        parse_floats,
        resolve_track,
    )
    from labctl.cli.console import emit_json, err
    from labctl.core.config import check_options, resolve_bench
    from procedures.closedloop import energise_calibrated
    from procedures.steptest import StepCriteria, StepParams, run_steps

    fmt = plots.check_format(figure_format)
    check_options({"--kp": kp, "--ki": ki, "--kd": kd, "--d-filter": d_filter, "--rate": rate})
    steps = tuple(math.radians(v) for v in parse_floats(step_deg, "--step-deg"))
    criteria = StepCriteria(max_error, max_overshoot)
    StepParams(steps_rad=steps, pre_s=pre_s, hold_s=hold_s, loop={}).validate()

    checked = _step_params(steps, pre_s, hold_s, out)
    with bench_run(resolve_bench(bench_file), out, "step-test", checked) as s:
        run = s.run
        loop, source = _loop_settings(s.bench, s.state, run, kp, ki, kd, d_filter, rate)
        params = StepParams(steps_rad=steps, pre_s=pre_s, hold_s=hold_s, loop=loop)
        run.add_params({**loop_entries(loop), "gains_from": source})
        run.set_results({"params": params.__dict__, "gains_from": source})
        if s.info.get("calibration"):
            run.link("calibration", s.info["calibration"])
        energise_calibrated(s.bench, s.state, resolve_track(track, s.bench))
        res = run_steps(s.bench, run, params, progress=lambda m: err.print(m))
        files = _step_outputs(s, res, fmt, source)
        summary = _step_summary(res, criteria, loop, source, run.path, files)
        run.set_results(summary, key=["final_error_counts", "overshoot_pct",
                                      "settling_time_s", "passed"])
    if json_out:
        emit_json(summary)
    else:
        _print_steps(res, summary, steps, loop, source, files)
    _verdict(summary["criteria"])


def _step_params(steps: tuple[float, ...], pre_s: float, hold_s: float, out: Path):
    """The step test's run parameters once the bench is open (refused: no run file)."""
    from labctl.cli.commands.common import require_calibration

    def checked(bench, _state) -> dict:
        _check_reach(steps, bench.fpga.encoder_cpr)
        require_calibration(bench, out)           # refused: no run file is left
        return {"steps_rad": list(steps), "pre_s": pre_s, "hold_s": hold_s}

    return checked


def loop_entries(loop: dict) -> dict:
    """The loop settings a run used, as parameters ``loop_<key>`` with their units."""
    from labctl.core.store.hdf5 import units_from_name

    units = {"kp": "1/rad", "ki": "1/(rad s)", "kd": "s/rad", "u_min": "1", "u_max": "1"}
    return {f"loop_{k}": {"value": v, "units": units.get(k, units_from_name(k, v))}
            for k, v in loop.items()}


def _check_reach(steps: tuple[float, ...], cpr: int) -> None:
    """Refuse steps whose references leave the encoder's signed 32-bit count range."""
    import itertools
    import math

    from labctl.core.errors import InputError

    reach = max(abs(r) for r in itertools.accumulate(steps, initial=0.0))
    limit = (2**31 - 1) / cpr * 2 * math.pi
    if reach >= limit:
        raise InputError(f"--step-deg: the steps reach {math.degrees(reach):.4g} deg from the "
                         f"start, beyond the {math.degrees(limit):.4g} deg the encoder's "
                         f"count range ({cpr} counts/rev) holds")


def _step_outputs(s, res, fmt: str, source: str) -> list[Path]:
    from labctl.cli import plots

    s.run.write_nxdata("response", signal=("position", res.theta, "rad"),
                       axes=[("t", res.t, "s")],
                       extra=[("reference", res.ref, "rad"), ("u", res.u, "1")], default=True)
    return s.figures(plots.curves(
        s.stem("step"), fmt, res.t, [(res.ref, "reference"), (res.theta, "position"),
                                     (res.u, "u")], xlabel="time (s)", ylabel="",
        panels=[0, 0, 1], styles=["k--", "-", "-"], panel_labels=["angle (rad)", "u (1)"],
        title=step_title(source)))


def step_title(source: str) -> str:
    """The step figure's title: where the gains came from, with file names, not absolute
    paths (a path made the title run off the figure)."""
    import re

    return "Closed-loop step response (" + re.sub(r"\S*/(\S+)", r"\1", source) + ")"


def _step_summary(res, criteria, loop: dict, source: str, run_path: Path,
                  files: list[Path]) -> dict:
    """The step test's JSON: per step, the lasting position and the verdict."""
    ranges = res.metric_ranges or [{} for _ in res.metrics]
    per_step = [{**m.__dict__, **{k: list(v) for k, v in r.items()}, "loop_error_counts": e}
                for m, e, r in zip(res.metrics, res.loop_errors_counts, ranges, strict=True)]
    verdict = res.verdict(criteria)
    return {**per_step[-1], "steps": per_step, "final_error_counts": res.final_error_counts,
            "final_error_range_counts": list(res.final_error_range_counts),
            "loop_error_counts": res.loop_error_counts, "settled": res.final.settled,
            "final_counts": res.final.counts, "target_counts": res.target_counts,
            "pre_step_swing_counts": res.pre_swing_counts, "criteria": verdict,
            "passed": verdict["passed"], "notes": list(res.notes), "gains": loop,
            "gains_from": source, "run_file": str(run_path),
            "figures": [str(f) for f in files]}


def _verdict(criteria: dict) -> None:
    from labctl.core.errors import CriterionNotMet

    if not criteria["passed"]:
        raise CriterionNotMet("; ".join(criteria["failures"]),
                              hint="tune the controller (`labctl tune`), or change "
                              "--max-error-counts / --max-overshoot-pct")


def _print_steps(res, summary: dict, steps, loop: dict, source: str,
                 files: list[Path]) -> None:
    import math

    from labctl.cli.console import err

    for i, m in enumerate(res.metrics):
        settle = (f"{m.settling_time_s:.3f} s" if math.isfinite(m.settling_time_s)
                  else "did not settle")
        err.print(f"step {i + 1} ({math.degrees(steps[i]):+g} deg): rise {m.rise_time_s:.3f} s, "
                  f"overshoot {m.overshoot_pct:.1f}%, settling (2%) {settle}, error at the "
                  f"end of the step {res.loop_errors_counts[i]:+.0f} counts, peak |u| "
                  f"{m.peak_abs_u:.2f}")
    still = "rotor stopped" if res.final.settled else "rotor still moving when read"
    err.print(f"final position {res.final_error_counts:+.0f} counts from the target after "
              f"the loop ended (outputs off, {still}); the loop's own last error "
              f"{res.loop_error_counts:+.0f} counts")
    err.print(f"gains: kp {loop['kp']:g}, ki {loop['ki']:g}, kd {loop['kd']:g} ({source})")
    for note in summary["notes"]:
        err.print(f"[yellow]note:[/yellow] {note}")
    for f in files:
        err.print(f"figure: {f}")


def move_command(
    to_deg: float | None = typer.Option(None, "--to-deg", help="Target angle, degrees, taken "
                                        "in [0, 360) and reached the shortest way (a tie at "
                                        "180 goes +)."),
    by_deg: float | None = typer.Option(None, "--by-deg", help="Move by this many degrees "
                                        "from where the rotor is."),
    absolute: bool = typer.Option(False, "--absolute", help="--to-deg is a multi-turn angle "
                                  "of the encoder (e.g. 720 = two turns from its zero)."),
    hold: bool = typer.Option(False, "--hold", help="Keep holding the position until Ctrl-C."),
    timeout_s: float = typer.Option(30.0, "--timeout", help="Longest move, s (it ends as "
                                    "soon as the rotor rests at the target)."),
    tolerance_deg: float = typer.Option(0.5, "--tolerance-deg", help="Largest final error "
                                        "accepted, degrees, at least one encoder count "
                                        "(exit 4 beyond it)."),
    bench_file: Path | None = BENCH_OPTION,
    track: bool | None = TRACK_OPTION,
    out: Path = OUT_OPTION,
    json_out: bool = JSON_OPTION,
) -> None:
    """Position the rotor with the current controller (the everyday use of the motor)."""
    import math

    from labctl.cli.commands.common import bench_run, require_calibration, resolve_track
    from labctl.cli.console import emit_json, err
    from labctl.core.config import resolve_bench
    from labctl.core.errors import CriterionNotMet
    from procedures.closedloop import energise_calibrated
    from procedures.move import move

    params = _move_params(to_deg, by_deg, absolute, timeout_s, tolerance_deg, hold)

    def recorded(bench, _state) -> dict:
        params.validate(bench.fpga.encoder_cpr)      # refused: no run file is left
        require_calibration(bench, out)
        return {"value_rad": params.value_rad, "mode": params.mode, "hold": hold,
                "timeout_s": timeout_s, "tolerance_rad": params.tolerance_rad}

    with bench_run(resolve_bench(bench_file), out, "move", recorded) as s:
        loop, source = _loop_settings(s.bench, s.state, s.run, None, None, None, None, None)
        s.run.add_params({**loop_entries(loop), "gains_from": source})
        energise_calibrated(s.bench, s.state, resolve_track(track, s.bench))
        res = move(s.bench, s.run, loop, params, say=lambda m: err.print(f"{m} ({source})"))
        summary = _move_summary(res, params, source, s.run.path)
        s.run.set_results(summary, key=["final_rad", "final_error_counts", "within"])
    if json_out:
        emit_json(summary)
    else:
        still = "" if res.final.settled else " (still moving when read)"
        err.print(f"at {math.degrees(res.final.theta_rad):.3f} deg, "
                  f"{res.final_error_counts:+.0f} counts from the target{still}; the loop's "
                  f"own last error {res.loop_error_counts:+.0f} counts")
    if not summary["within"]:
        raise CriterionNotMet(f"the rotor stopped {res.final_error_counts:+.0f} counts "
                              f"({summary['final_error_deg']:+.3f} deg) from the target "
                              f"(tolerance {tolerance_deg:g} deg)",
                              hint="tune the controller (`labctl tune`) or raise --timeout")


def _move_params(to_deg, by_deg, absolute: bool, timeout_s: float, tolerance_deg: float,
                 hold: bool):
    import math

    from labctl.core.errors import InputError
    from procedures.move import MoveParams

    if (to_deg is None) == (by_deg is None):
        raise InputError("give exactly one of --to-deg and --by-deg")
    if absolute and to_deg is None:
        raise InputError("--absolute qualifies --to-deg (a multi-turn target)")
    mode = "by" if by_deg is not None else ("absolute" if absolute else "to")
    value = by_deg if by_deg is not None else to_deg
    option = "--by-deg" if by_deg is not None else "--to-deg"
    if not math.isfinite(value):
        raise InputError(f"{option} {value}: must be a finite angle, degrees")
    if not (math.isfinite(tolerance_deg) and tolerance_deg > 0):
        raise InputError(f"--tolerance-deg {tolerance_deg:g}: must be > 0 degrees")
    return MoveParams(math.radians(value), mode, timeout_s, math.radians(tolerance_deg),
                      hold)


def _move_summary(res, params, source: str, run_path: Path) -> dict:
    import math

    err_rad = res.final_error_counts * 2 * math.pi / res.cpr
    return {"mode": params.mode, "start_rad": res.start_rad, "target_rad": res.target_rad,
            "final_rad": res.final.theta_rad, "final_error_counts": res.final_error_counts,
            "final_error_deg": math.degrees(err_rad), "error_counts": res.final_error_counts,
            "final_error_range_counts": list(res.final_error_range_counts),
            "loop_error_counts": res.loop_error_counts, "settled": res.final.settled,
            "loop_time_s": res.loop_time_s, "within": res.within(params.tolerance_rad),
            "tolerance_deg": math.degrees(params.tolerance_rad), "notes": list(res.notes),
            "gains_from": source, "run_file": str(run_path)}


def register(app: typer.Typer) -> None:
    app.command("step-test")(guarded(step_test_command))
    app.command("move")(guarded(move_command))
