"""``labctl tune`` on the bench: the design of :mod:`procedures.tune`, chosen, checked, verified.

:func:`tune` takes the plant and friction from the bench state (or given runs), designs the
controller (:func:`procedures.tune.design`), optionally picks the compensation by step tests
on the bench (``--choose measured``), stores the design as the bench's ``controller``,
predicts its robustness (resonance +-20 %, friction x 2) and, with ``verify``, measures the
design's step next to the hand-tuned baseline's. :meth:`TuneResult.missed_targets` is the
acceptance of the measured step.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from procedures.closedloop import energise_calibrated, worst_error
from procedures.steptest import StepParams, StepResult, run_steps
from procedures.tune import (
    HAND_TUNED,
    Candidate,
    Design,
    PlantModel,
    Prediction,
    TuneParams,
    best_per_compensation,
    candidate,
    design,
    margin_sigma,
    plant_model,
    score,
    simulate_step,
    sweep_points_of,
)

if TYPE_CHECKING:  # pragma: no cover
    from drivers import Bench
    from labctl.core.benchstate import BenchState
    from labctl.core.sink import Columns, RunSink, RunStream

#: The predicted robustness cases of the stored design: name -> PlantModel.scaled arguments.
ROBUSTNESS = (("resonance -20%", {"resonance": 0.8}), ("resonance +20%", {"resonance": 1.2}),
              ("friction x2", {"friction": 2.0}))


class _Prefixed:
    """A run whose streams and NXdata groups get a prefix: several step tests in one file."""

    def __init__(self, run: RunSink, prefix: str) -> None:
        self._run, self._prefix = run, prefix
        self.set_results, self.link = run.set_results, run.link
        self.provide, self.use = run.provide, run.use

    @property
    def path(self) -> Path:
        return self._run.path

    def stream(self, name: str, columns: Columns, *, signal: str | None = None,
               axes: Sequence[str] = (), default: bool = False,
               attrs: Mapping[str, Any] | None = None) -> RunStream:
        return self._run.stream(f"{self._prefix}_{name}", columns, signal=signal, axes=axes,
                                default=default, attrs=attrs)

    def write_nxdata(self, name: str, signal: tuple[str, Any, str],
                     axes: Sequence[tuple[str, Any, str] | None] = (),
                     extra: Sequence[tuple[str, Any, str]] = (), *, default: bool = False,
                     attrs: Mapping[str, Any] | None = None, overwrite: bool = False) -> str:
        return self._run.write_nxdata(f"{self._prefix}_{name}", signal, axes, extra,
                                      default=default, attrs=attrs, overwrite=overwrite)


def measure_step(bench: Bench, run: RunSink, state: BenchState, loop: dict[str, Any],
                 params: TuneParams, prefix: str) -> StepResult:
    """One step test of ``loop`` on the bench (streams ``<prefix>_loop_log``): the code
    path of ``labctl step-test`` (energised on the calibration, the loop ended safely, the
    lasting position measured with the outputs off)."""
    sp = StepParams(steps_rad=(params.step_rad,), pre_s=params.pre_s, hold_s=params.hold_s,
                    loop=loop)
    energise_calibrated(bench, state)
    return run_steps(bench, _Prefixed(run, prefix), sp)


def measured_row(res: StepResult) -> dict[str, Any]:
    """A measured step as ``labctl step-test`` reports it: its metrics, the lasting error
    and the loop log's own final error (counts)."""
    assert res.final is not None
    return {**asdict(res.metrics[0]), "final_error_counts": res.final_error_counts,
            "loop_error_counts": res.loop_error_counts, "settled": res.final.settled}


def measured_score(res: StepResult, params: TuneParams) -> tuple[int, float]:
    """:func:`procedures.tune.score` with the lasting error in place of the log's (the
    largest true error its count allows, as ``step-test`` judges it)."""
    m = replace(res.metrics[0],
                steady_state_error_counts=worst_error(res.final_error_counts))
    return score(m, params)


def baseline_loop(gains: Sequence[float], params: TuneParams) -> dict[str, Any]:
    """The hand-tuned PID (kp, ki, kd) as loop settings, for the comparison of ``verify``."""
    return {**HAND_TUNED, "kp": gains[0], "ki": gains[1], "kd": gains[2], "deadzone": 0.0,
            "antiwindup": 1, "u_min": -params.u_limit, "u_max": params.u_limit,
            "rate_hz": params.rate_hz}


def format_metrics(m: Any, final_error_counts: float | None = None) -> str:
    """One line of step metrics (overshoot %, settling s, error counts, rise s); the error
    is the lasting one when given."""
    e = m.steady_state_error_counts if final_error_counts is None else final_error_counts
    return (f"overshoot {m.overshoot_pct:5.1f} %, settling {m.settling_time_s:6.2f} s, "
            f"error {e:+6.1f} counts, rise {m.rise_time_s:.2f} s")


@dataclass
class Verification:
    """The design's and the baseline's measured steps, cut to the prediction's length."""

    design: StepResult
    baseline: StepResult
    n: int  # samples common to the prediction and both measurements


@dataclass
class TuneResult:
    """What :func:`tune` did: the design, its choice, robustness and verification."""

    params: TuneParams
    plant: dict[str, Any]            # the plant entry used
    friction: dict[str, Any] | None  # the friction entry used
    model: PlantModel
    design: Design
    entry: dict[str, Any]            # the controller entry stored
    choose: str
    robust: dict[str, dict[str, Any]] = field(default_factory=dict)
    measured: dict[str, StepResult] = field(default_factory=dict)
    verification: Verification | None = None

    @property
    def chosen(self) -> Candidate:
        return self.design.chosen

    @property
    def prediction(self) -> Prediction:
        pred = self.chosen.prediction
        assert pred is not None  # the design's chosen candidate always has one
        return pred

    def comparison(self) -> list[dict[str, Any]]:
        """Rows ``controller`` + step metrics: predicted, then the measured ones."""
        table = [{"controller": "tune (predicted)", **asdict(self.prediction.metrics)}]
        if self.verification is not None:
            v = self.verification
            table += [{"controller": "tune (measured)", **measured_row(v.design)},
                      {"controller": "hand-tuned (measured)", **measured_row(v.baseline)}]
        return table

    def summary(self, run_file: str, figures: list[str]) -> dict[str, Any]:
        """The run's results (JSON-able), with its file and figures."""
        c = self.chosen
        summary = {**self.design.summary(), "controller": self.entry,
                   "robustness_predicted": self.robust, "comparison": self.comparison(),
                   "choose": self.choose, "verified": self.verification is not None,
                   "run_file": run_file, "figures": figures,
                   "plant_from": self.plant.get("source"),
                   "friction_from": (self.friction or {}).get("source")}
        if self.measured:
            summary["measured_candidates"] = {k: measured_row(v)
                                              for k, v in self.measured.items()}
        summary["kp"], summary["ki"], summary["kd"] = (c.loop["kp"], c.loop["ki"],
                                                       c.loop["kd"])
        summary["gain_margin_db"] = c.margins.gain_margin_db
        summary["phase_margin_deg"] = c.margins.phase_margin_deg
        # what the plant's fit uncertainty leaves of them (None: the plant has no sigma)
        top = (self.plant.get("freq_range_hz") or [0.0, 10.0])[-1]
        gm_s, pm_s = margin_sigma(self.model, c.loop, self.plant.get("sigma") or {},
                                  self.params.rate_hz, delay_max_s=1.0 / max(top, 1e-3))
        summary["gain_margin_sigma_db"] = gm_s if math.isfinite(gm_s) else None
        summary["phase_margin_sigma_deg"] = pm_s if math.isfinite(pm_s) else None
        summary["crossover_hz"] = c.crossover_hz
        summary["compensation"] = c.compensation
        return summary

    def missed_targets(self) -> str | None:
        """Why the measured step misses the overshoot or error target, else None."""
        if self.verification is None:
            return None
        m, p = self.comparison()[1], self.params
        if (m["overshoot_pct"] <= p.max_overshoot_pct
                and worst_error(m["final_error_counts"]) <= p.max_error_counts):
            return None      # judged as step-test judges: every true error the count allows
        return (f"the measured step misses a target: overshoot {m['overshoot_pct']:.1f} % "
                f"(<= {p.max_overshoot_pct:g}), lasting error "
                f"{m['final_error_counts']:.1f} counts (<= "
                f"{p.max_error_counts:g}); the design is stored")


def _plant(bench: Bench, run: RunSink, state: BenchState, plant_run: Any, friction_run: Any,
           report: Callable[[str], None] = lambda msg: None
           ) -> tuple[dict[str, Any], dict[str, Any] | None, PlantModel]:
    """The plant and friction entries the run uses (refused when measured at another drive
    level than the current calibration's), and the plant model built from them."""
    from labctl.core.errors import InputError
    from labctl.core.store.reader import open_run

    plant = run.use("plant", state, plant_run, required=True)
    friction = run.use("friction", state, friction_run)
    _check_levels(state, plant, friction, report)
    sweep = None
    if friction is not None and friction.get("source"):
        try:
            sweep = sweep_points_of(open_run(friction["source"]))
        except InputError:
            sweep = None
    return plant, friction, plant_model(plant, friction, sweep, cpr=bench.fpga.encoder_cpr)


def _check_levels(state: BenchState, plant: dict[str, Any], friction: dict[str, Any] | None,
                  report: Callable[[str], None]) -> None:
    """Refuse a plant or friction measured at another drive level than the current
    calibration's (:func:`procedures.gap.check_level`); warn when a level is unknown."""
    from procedures.gap import check_level

    cal = state.get("calibration")
    for role, entry, remedy in (("plant", plant, "labctl tf"),
                                ("friction", friction, "labctl sweep")):
        warning = check_level(entry, role, cal, remedy)
        if warning:
            report(f"warning: {warning}")


def _choose_measured(bench: Bench, run: RunSink, state: BenchState, d: Design,
                     pm: PlantModel, params: TuneParams, report: Callable[[str], None]
                     ) -> dict[str, StepResult]:
    """Step-test the best candidate of each compensation; make the best measured the choice."""
    best = best_per_compensation(d)
    measured: dict[str, StepResult] = {}
    for comp, cand in best.items():
        res = measure_step(bench, run, state, cand.loop, params, f"choose_{comp}")
        measured[comp] = res
        report(f"measured {comp:8s} at {cand.crossover_hz:g} Hz: "
               f"{format_metrics(res.metrics[0], res.final_error_counts)}")
    comp = min(measured, key=lambda c: measured_score(measured[c], params))
    chosen = candidate(pm, params, best[comp].crossover_hz, comp) or best[comp]
    chosen.prediction = best[comp].prediction
    d.chosen = chosen
    return measured


def tune(bench: Bench, run: RunSink, state: BenchState, params: TuneParams, *,
         plant_run: Any = None, friction_run: Any = None, choose: str = "predicted",
         verify: bool = False, baseline: Sequence[float] = (2.0, 0.5, 1.5),
         report: Callable[[str], None] = lambda msg: None) -> TuneResult:
    """Design the position controller, store it as the bench's ``controller``, check it.

    Parameters
    ----------
    bench, run, state
        The open bench, its run, and its bench state (plant, friction, calibration).
    params : TuneParams
        Design targets (validated by the caller before the bench opened).
    plant_run, friction_run : path, optional
        Take the plant / friction from these runs instead of the bench state's.
    choose : {"predicted", "measured"}
        Pick the compensation by the predicted responses or by step tests on the bench.
    verify : bool
        Measure the chosen design's step and the ``baseline`` PID's (kp, ki, kd).
    report : callable
        Called with a line of text at each stage (plant model, measured candidates).
    """
    plant, friction, pm = _plant(bench, run, state, plant_run, friction_run, report)
    report(f"plant: K {pm.model.gain:.4g} rad/s^2 per u at u0, small-signal "
           f"{pm.small_signal_gain:.4g}; poles {pm.model.pole_freq_hz:.3f} Hz, "
           f"zeros {pm.model.zero_freq_hz:.3f} Hz; Coulomb friction at u = "
           f"{pm.coulomb_u():.4f}")
    d = design(pm, params)
    measured = (_choose_measured(bench, run, state, d, pm, params, report)
                if choose == "measured" else {})
    entry = d.controller_entry()
    entry["chosen_by"] = choose
    # the drive its plant and friction were measured at (checked against the calibration's)
    entry["drive_level"] = plant.get("drive_level")
    run.provide("controller", entry, state=state)
    result = TuneResult(params, plant, friction, pm, d, entry, choose, measured=measured)
    # robustness of the stored design, predicted (tests plant the same on emulators)
    for name, kw in ROBUSTNESS:
        p = simulate_step(pm.scaled(**kw), d.chosen.loop, params.step_rad,
                          pre_s=params.pre_s, hold_s=params.hold_s)
        result.robust[name] = asdict(p.metrics)
    if verify:
        res = measured.get(d.chosen.compensation) if choose == "measured" else None
        if res is None:
            res = measure_step(bench, run, state, d.chosen.loop, params, "verify")
        hand = measure_step(bench, run, state, baseline_loop(baseline, params), params,
                            "baseline")
        n = min(len(result.prediction.t), len(res.t), len(hand.t))
        result.verification = Verification(res, hand, n)
    return result
