"""The online TWR = 0 calibration (sections 3.2, 4.2.1): find the travelling-wave points on the
bench, put the Eq. 28 line through them, remap u, verify.

Method (docs/calibration.md has the reasoning and the measured capture counts):

1. **Identify** each actuator's influence on (A_f, A_b): three captures at known drives
   (each actuator alone) give the six complex coefficients of the linear ring
   (:mod:`procedures.influence`); each capture's own window scatter gives the noise level
   until the fit has redundancy. A dead actuator shows as an influence far below the others:
   a bench fault.
2. **Predict** the travelling-wave points from the coefficients (closed-form triangle: the
   three drive phasors close a triangle that cancels the unwanted wave) and take the strong
   one of each direction.
3. **Refine** each point by Newton steps on the *measured complex amplitude* of the unwanted
   wave (its magnitude has a noise floor; the complex value does not), refitting the influence
   with every new capture, until the sensor TWR is below ``refine_twr`` or the noise floor.
4. **Line**: phi2 = (s2 u + c2) pi, phi3 = (-s3 u + c3) pi through the two points, the
   representative on the torus that keeps the ring's RMS amplitude largest (never across the
   weak all-in-phase corner). One capture in its middle joins the influence fit.
5. **Remap** u so that the predicted SWR^-1 (and with it TWR) along the line follows the ideal
   curve of Fig. 7a, and optionally level the drive amplitude so the RMS amplitude (and the
   levitation) stays constant along the path. The result is a control-path table loaded into
   the FPGA.
6. **Verify**: sweep u in [-1, 1] through the FPGA's control path, before (Eq. 27) and after
   (the calibration), counting those captures apart.
7. **Bound**: at every verified u an upper bound of the *true* TWR at the stated confidence
   (:mod:`procedures.twrbound`): the capture's noise plus what three sensors cannot see,
   sensor gain error and k-1 contamination, at the bench file's stated tolerances.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from labctl.core.errors import HardwareError, InputError
from labctl.core.wavemap import EQ27, Line, ideal_twr
from procedures.capture import (
    CAPTURE_COLUMNS,
    MAX_PERIODS,
    WaveCapture,
    capture_current,
    capture_row,
    capture_waves,
    energise,
)
from procedures.influence import (
    ControlLine,
    DrivePoint,
    Influence,
    best_point,
    correct_point,
    drive_vector,
    fit_influence,
    line_swr,
    line_through,
    point_sigma,
    remap,
    symmetric_fit,
)
from procedures.twrbound import Tolerances, TwrBound, contamination_coupling, twr_bound

if TYPE_CHECKING:  # pragma: no cover
    from procedures.gap import GapEstimate, GapModel, GapTolerances

if TYPE_CHECKING:  # pragma: no cover
    from numpy.typing import ArrayLike

    from drivers import Bench
    from labctl.core.sink import RunSink

STAGES = {"identify": 0, "refine+": 1, "refine-": 2, "line": 3, "verify-before": 4,
          "verify-after": 5, "check": 6}


@dataclass(frozen=True)
class CalibrateParams:
    """Settings of one calibration (SI; amplitudes as fractions of full scale)."""

    k: int = 11
    freq_hz: float = 28000.0
    drive: float = 0.5
    settle_s: float = 0.05
    n_periods: int = MAX_PERIODS
    refine_twr: float = 0.004
    max_newton: int = 4
    line_checks: int = 1
    verify_points: int = 11
    target_twr_ends: float = 0.02
    target_twr_error: float = 0.05
    level_amplitude: bool = True
    dead_ratio: float = 0.2
    path_points: int = 101
    #: sweep Eq. 27 before the calibration too (the command's Fig. 13; studies may skip it)
    verify_before: bool = True
    #: windows each capture's periods are split into: the scatter is its own noise estimate
    capture_windows: int = 8
    #: stated tolerances of what the sensors cannot see (bench file: ``[sensors]
    #: gain_tolerance``, ``[stator] contamination_tolerance``), rms, 1
    gain_tolerance: float = 0.01
    contamination_tolerance: float = 0.01
    confidence: float = 0.99
    target_twr_bound: float = 0.05
    #: the working doublet ((f1 Hz, Q1), (f2 Hz, Q2)) from ``labctl resonance``: the k-1
    #: term of the bound needs it (None: no bound unless contamination_tolerance is 0)
    doublet: tuple[tuple[float, float], tuple[float, float]] | None = None
    #: the doublet modes' shape directions in the (C, S) plane, rad (``labctl resonance``):
    #: with ``doublet`` they make the frequency tracker's reference (None: no tracking)
    orientation: tuple[float, float] | None = None
    #: ``--gap-um``: level the path's RMS wave amplitude so that, by the film model, the
    #: rotor floats at this gap, m (None: level to the travelling-wave ends' mean)
    gap_m: float | None = None

    def tolerances(self) -> Tolerances:
        return Tolerances(self.gain_tolerance, self.contamination_tolerance, self.confidence)

    def validate(self, max_drive: float) -> None:
        if not 0 < self.drive <= max_drive:
            raise InputError(f"--drive {self.drive:g} must be in (0, {max_drive:g}] (the "
                             "bench's [limits] max_drive)")
        if not 1 <= self.n_periods <= MAX_PERIODS:
            raise InputError(f"--periods {self.n_periods}: a capture integrates 1.."
                             f"{MAX_PERIODS} drive periods")
        if self.settle_s < 0 or not math.isfinite(self.settle_s):
            raise InputError(f"settle time {self.settle_s!r} s must be >= 0")
        if self.verify_points < 3:
            raise InputError(f"--verify-points {self.verify_points}: need at least 3")
        if self.capture_windows < 1 or self.n_periods % self.capture_windows:
            raise InputError(f"{self.n_periods} periods do not split into "
                             f"{self.capture_windows} windows")
        if not 0 < self.confidence < 1:
            raise InputError(f"confidence {self.confidence!r} must be in (0, 1)")
        if not self.target_twr_bound > 0:
            raise InputError(f"--target-bound {self.target_twr_bound!r} must be > 0")
        if self.gap_m is not None and not self.level_amplitude:
            raise InputError("--gap-um sets the level of the path's amplitude: it cannot be "
                             "combined with --no-level", hint="drop --no-level")
        if self.gap_m is not None and not (math.isfinite(self.gap_m) and self.gap_m > 0):
            raise InputError(f"--gap-um {self.gap_m * 1e6:g}: a gap must be > 0 um")


@dataclass
class CalibrationResult:
    line: Line
    control: ControlLine
    symmetric: tuple[float, float, float]  # s, c, rms residual (rad)
    line_sigma: dict[str, float]
    points: dict[str, dict[str, float]]
    remap_u: np.ndarray
    remap_v: np.ndarray
    amplitudes: np.ndarray  # (path_points, 3)
    path_phases: np.ndarray  # (path_points, 3), rad, unwrapped along u
    influence: Influence
    measurements: int
    verification_captures: int
    before: dict[str, np.ndarray] = field(default_factory=dict)
    after: dict[str, np.ndarray] = field(default_factory=dict)
    rms_change_pct: float = math.nan
    twr_floor: float = math.nan
    #: bounds of the true TWR at every verified u (None: no bound, see ``no_bound``)
    bounds: list[TwrBound] | None = None
    no_bound: str = ""
    #: the RMS wave amplitude the path was levelled to (the drive level), m
    level_rms_m: float = math.nan
    #: the levitation gap along the verified path (None: no film model was given)
    gap: GapEstimate | None = None

    def twr_at(self) -> dict[str, float]:
        u, t = self.after["u"], self.after["twr"]
        return {"-1": float(t[np.argmin(u)]), "1": float(t[np.argmax(u)])}

    def max_twr_error(self) -> float:
        return float(np.max(np.abs(self.after["twr"] - ideal_twr(self.after["u"]))))

    def twr_bound_at(self) -> dict[str, float] | None:
        """Upper bounds of the true TWR at u = -1 and +1 (None: no bound)."""
        if self.bounds is None:
            return None
        u = self.after["u"]
        return {"-1": self.bounds[int(np.argmin(u))].upper,
                "1": self.bounds[int(np.argmax(u))].upper}

    def twr_bound_along(self) -> list[float] | None:
        """Upper bounds of the true TWR at every verified u (``after["u"]``)."""
        return None if self.bounds is None else [b.upper for b in self.bounds]

    def bound_terms(self) -> dict[str, dict[str, Any]] | None:
        """Per end: each source's contribution to the bound (1) and the dominant one."""
        if self.bounds is None:
            return None
        u = self.after["u"]
        out = {}
        for end, i in (("-1", int(np.argmin(u))), ("1", int(np.argmax(u)))):
            b = self.bounds[i]
            out[end] = {"noise": b.noise, "sensor_gains": b.gain,
                        "contamination": b.contamination, "dominant": b.dominant}
        return out

    def twr_error_bound(self) -> float | None:
        """Upper bound of max |TWR_true(u) - TWR_ideal(u)| over the verified u."""
        if self.bounds is None:
            return None
        ideal = ideal_twr(self.after["u"])
        return float(max(max(b.upper - t, t - b.lower)
                         for b, t in zip(self.bounds, ideal, strict=True)))

    def calibration_entry(self) -> dict[str, Any]:
        """What the bench state keeps and the FPGA's control path is built from."""
        return {
            "line": {"s2": self.line.s2, "c2": self.line.c2, "s3": self.line.s3,
                     "c3": self.line.c3},
            "symmetric": {"s": self.symmetric[0], "c": self.symmetric[1],
                          "rms_rad": self.symmetric[2]},
            "remap": {"u": self.remap_u.tolist(), "v": self.remap_v.tolist()},
            # the control path itself, as the FPGA interpolates it (u grid uniform in [-1, 1])
            "table": {"u_min": -1.0, "u_max": 1.0, "amplitudes": self.amplitudes.tolist(),
                      "phases_rad": self.path_phases.tolist()},
        }


class _Recorder:
    """Counts and records every capture (flushed to the run file as it arrives)."""

    def __init__(self, run: RunSink, progress: Callable[[str], None] | None) -> None:
        self.stream = run.stream("captures", {"stage": ("1", "int32"),
                                              "amplitude": ("1", "float64", (3,)),
                                              "phase": ("rad", "float64", (3,)),
                                              "u": "1", **CAPTURE_COLUMNS})
        self.counts: dict[str, int] = {}
        self.progress = progress or (lambda _msg: None)

    def add(self, stage: str, cap: WaveCapture, amplitudes: Any = (math.nan,) * 3,
            phases: Any = (math.nan,) * 3, u: float = math.nan) -> WaveCapture:
        self.stream.append(stage=STAGES[stage], amplitude=np.asarray(amplitudes, float),
                           phase=np.asarray(phases, float), u=u, **capture_row(cap))
        self.counts[stage] = self.counts.get(stage, 0) + 1
        self.progress(f"{stage}: TWR {cap.twr:.4f}")
        return cap

    def total(self, *stages: str) -> int:
        return sum(self.counts.get(s, 0) for s in stages)


def _sweep(bench: Bench, rec: _Recorder, params: CalibrateParams, stage: str,
           u_values: np.ndarray) -> dict[str, np.ndarray]:
    twr, swr, rms, af, ab, sig, dof = [], [], [], [], [], [], []
    for u in u_values:
        bench.fpga.ramp_to_u(float(u))
        cap = rec.add(stage, capture_current(bench, params.k, settle_s=params.settle_s,
                                             n_periods=params.n_periods,
                                             windows=params.capture_windows), u=float(u))
        sig.append(cap.sigma)
        dof.append(cap.dof)
        twr.append(cap.twr)
        swr.append(cap.swr_inv)
        rms.append(cap.rms)
        af.append(cap.A_f)
        ab.append(cap.A_b)
    return {"u": np.asarray(u_values, float), "twr": np.asarray(twr), "swr_inv": np.asarray(swr),
            "rms": np.asarray(rms), "A_f": np.asarray(af), "A_b": np.asarray(ab),
            "sigma": np.asarray(sig), "dof": np.asarray(dof, int)}


def _noise(infl: Influence, scatter: list[float]) -> float:
    """Noise of one wave amplitude (m): the fit's residual once it has redundancy, else the
    captures' own window scatter (rms over the captures so far)."""
    if math.isfinite(infl.sigma):
        return infl.sigma
    own = [s for s in scatter if math.isfinite(s)]
    return math.sqrt(sum(s * s for s in own) / len(own)) if own else math.nan


def _check_channels(infl: Influence, ratio: float) -> None:
    strength = infl.strength
    ref = float(np.median(strength))
    dead = [r + 1 for r, s in enumerate(strength) if s < ratio * ref]
    if dead:
        text = ", ".join(f"actuator {r} ({strength[r - 1] / ref:.1%} of the median influence)"
                         for r in dead)
        raise HardwareError(f"bench fault: {text}: the channel drives (almost) nothing",
                            hint="check the amplifier channel, the cable and the actuator; "
                            "two live actuators can still make a travelling wave, but a "
                            "bench with a dead channel must not be used unknowingly")


def calibrate(bench: Bench, run: RunSink, params: CalibrateParams,
              progress: Callable[[str], None] | None = None, *,
              gap_model: GapModel | None = None,
              gap_tolerances: GapTolerances | None = None) -> CalibrationResult:
    """Run the calibration on ``bench``, recording into ``run`` (a
    :class:`labctl.core.store.writer.Run`).

    With ``gap_model`` (:mod:`procedures.gap`) the levitation gap along the verified path is
    estimated (at ``gap_tolerances``), and ``params.gap_m`` sets the path's level.

    Raises
    ------
    HardwareError
        A dead actuator or an amplifier fault (exit code 3); nothing is stored as current.
    CriterionNotMet
        The verification misses a target (exit code 4); the result is in the run file.
    """
    from drivers import ControlPath

    params.validate(bench.limits.max_amplitude)
    rec = _Recorder(run, progress)
    a0 = params.drive
    bench.fpga.frequency_hz = params.freq_hz
    energise(bench)

    # 1. identification: each actuator alone. Three captures determine the six coefficients;
    # the noise level comes from each capture's own window scatter, so no redundant capture
    # is needed for it (the later captures join the fit and give the residual as well)
    drives: list[tuple[ArrayLike, ArrayLike]] = [
        ((a0, 0, 0), (0, 0, 0)), ((0, a0, 0), (0, 0, 0)), ((0, 0, a0), (0, 0, 0))]
    scatter: list[float] = []
    D, Af, Ab = [], [], []
    for amps, ph in drives:
        cap = rec.add("identify", capture_waves(bench, params.k, amps, ph,
                                                settle_s=params.settle_s,
                                                n_periods=params.n_periods,
                                                windows=params.capture_windows), amps, ph)
        D.append(drive_vector(amps, ph))
        Af.append(cap.A_f)
        Ab.append(cap.A_b)
        scatter.append(cap.sigma)
    infl = fit_influence(np.array(D), np.array(Af), np.array(Ab))
    _check_channels(infl, params.dead_ratio)

    # 2.-3. predict and refine the strongest travelling-wave drive of each direction
    a_cap = params.drive  # the largest amplitude any channel gets at the travelling points
    points: dict[str, dict[str, float]] = {}
    refined: dict[int, DrivePoint] = {}
    for d in (1, -1):
        stage = "refine+" if d > 0 else "refine-"
        pt = best_point(infl, d, a_cap)
        for it in range(params.max_newton + 1):
            cap_ = rec.add(stage, capture_waves(bench, params.k, pt.amplitudes, pt.phases,
                                                settle_s=params.settle_s,
                                                n_periods=params.n_periods,
                                                windows=params.capture_windows),
                           pt.amplitudes, pt.phases)
            D.append(pt.drive)
            Af.append(cap_.A_f)
            Ab.append(cap_.A_b)
            infl = fit_influence(np.array(D), np.array(Af), np.array(Ab))
            scatter.append(cap_.sigma)
            noise = _noise(infl, scatter)
            floor = 2.0 * noise / max(abs(cap_.A_f), abs(cap_.A_b)) \
                if math.isfinite(noise) else 0.0
            if cap_.twr <= max(params.refine_twr, floor) or it == params.max_newton:
                break
            pt = correct_point(infl, pt, cap_.A_b if d > 0 else cap_.A_f, a_cap)
        refined[d] = pt
        noise = _noise(infl, scatter)
        sig = point_sigma(infl, pt, noise if math.isfinite(noise) else 0.0)
        points["+1" if d > 0 else "-1"] = {
            "phi2": pt.phases[1], "phi3": pt.phases[2], "a1": pt.amplitudes[0],
            "a2": pt.amplitudes[1], "a3": pt.amplitudes[2], "phi2_sigma": sig["phi2"],
            "phi3_sigma": sig["phi3"], "a2_sigma": sig["a2"], "a3_sigma": sig["a3"],
            "twr": cap_.twr, "captures": rec.counts[stage]}

    # 4. the line, checked along the way (the captures join the fit)
    cline = line_through(refined[1], refined[-1], infl)
    checks: np.ndarray | list[float] = \
        np.linspace(-0.5, 0.5, params.line_checks) if params.line_checks > 1 else \
        np.zeros(params.line_checks)  # one check: the middle of the line (standing wave)
    for v in checks:
        amps, phs = cline.drive(np.array([v]))
        cap_ = rec.add("line", capture_waves(bench, params.k, amps[0], phs[0],
                                             settle_s=params.settle_s,
                                             n_periods=params.n_periods,
                                             windows=params.capture_windows), amps[0], phs[0])
        D.append(drive_vector(amps[0], phs[0]))
        Af.append(cap_.A_f)
        Ab.append(cap_.A_b)
    infl = fit_influence(np.array(D), np.array(Af), np.array(Ab))

    # 5. remap u and level the amplitude along the path (model-based, no captures)
    u = np.linspace(-1.0, 1.0, params.path_points)
    vgrid = np.linspace(-1.0, 1.0, 2001)
    v_of_u = remap(line_swr(infl, cline, vgrid), vgrid, u, params.k)
    target = None
    if params.gap_m is not None:
        if gap_model is None:
            raise InputError("--gap-um needs the film model (no lift model was given)")
        from procedures.gap import target_rms
        target = target_rms(gap_model, params.gap_m)
    amps, rms_change = _levelled_amplitudes(infl, cline, v_of_u, bench.limits.max_amplitude,
                                            params.level_amplitude, target)
    _, phases = cline.drive(v_of_u)
    level = _path_level(infl, amps, phases, params.level_amplitude)
    if target is not None and gap_model is not None and level < target * (1 - 1e-6):
        from procedures.gap import unreachable
        raise unreachable(params.gap_m or 0.0, target, level, gap_model,
                          bench.limits.max_amplitude)
    path = ControlPath(-1.0, 1.0, amps, phases, source=str(run.path))
    measurements = rec.total("identify", "refine+", "refine-", "line")

    # 6. verification before (Eq. 27, the uncalibrated bench) and after
    uv = np.linspace(-1.0, 1.0, params.verify_points)
    before: dict[str, np.ndarray] = {}
    if params.verify_before:
        bench.fpga.load_path(ControlPath.from_calibration(
            {"line": {"s2": EQ27.s2, "c2": EQ27.c2, "s3": EQ27.s3, "c3": EQ27.c3},
             "amplitudes": a0}, 3, n_points=params.path_points, source="Eq. 27"))
        before = _sweep(bench, rec, params, "verify-before", uv)
    bench.fpga.load_path(path)
    after = _sweep(bench, rec, params, "verify-after", uv)

    dline = {"s2": math.hypot(points["+1"]["phi2_sigma"], points["-1"]["phi2_sigma"])
             / (2 * math.pi),
             "s3": math.hypot(points["+1"]["phi3_sigma"], points["-1"]["phi3_sigma"])
             / (2 * math.pi)}
    dline["c2"], dline["c3"] = dline["s2"], dline["s3"]
    typical = float(np.median(np.abs(np.concatenate([after["A_f"], after["A_b"]]))))
    result = CalibrationResult(
        line=cline.line, control=cline, symmetric=symmetric_fit(cline.line),
        line_sigma=dline, points=points,
        remap_u=u, remap_v=v_of_u, amplitudes=amps, path_phases=phases, influence=infl,
        measurements=measurements,
        verification_captures=rec.total("verify-before", "verify-after"),
        before=before, after=after, rms_change_pct=rms_change,
        twr_floor=0.886 * infl.sigma / max(typical, 1e-30) if math.isfinite(infl.sigma)
        else math.nan)
    fallback = (infl.sigma, 4 * (infl.captures - 3))  # the fit's residual, if no scatter
    result.bounds, result.no_bound = verified_bounds(after, params, fallback)
    result.level_rms_m = level
    if gap_model is not None:
        from procedures.gap import GapTolerances, sweep_gaps
        result.gap = sweep_gaps(gap_model, after, fallback,
                                gap_tolerances or GapTolerances(k=params.k))
    return result


def verified_bounds(sweep: dict[str, np.ndarray], params: CalibrateParams,
                    fallback: tuple[float, int] = (math.nan, 0)
                    ) -> tuple[list[TwrBound] | None, str]:
    """Bounds of the true TWR at every capture of a verification sweep
    (:mod:`procedures.twrbound`), or None and the reason there is none.

    Each capture's noise is its own window scatter; a capture without one (a single window)
    takes ``fallback``, the influence fit's residual noise (m) and its degrees of freedom."""
    o_c = contamination_coupling(params.contamination_tolerance, params.freq_hz,
                                 params.doublet)
    if not math.isfinite(o_c):
        why = ("no resonance is known, and the k-1 term needs the doublet's frequencies and "
               "Q (run `labctl resonance`)" if params.doublet is None else
               "the stated k-1 contamination can cancel the doublet's response")
        return None, why
    sig = np.asarray(sweep["sigma"], float)
    dof = np.asarray(sweep["dof"], int)
    own = np.isfinite(sig) & (dof > 0)
    if not np.all(own):
        if not (math.isfinite(fallback[0]) and fallback[1] > 0):
            return None, "no noise estimate (single-window captures and no fit residual)"
        sig = np.where(own, sig, fallback[0])
        dof = np.where(own, dof, fallback[1])
    tol = params.tolerances()
    return [twr_bound(complex(a), complex(b), float(s), int(d), tol, params.k, o_c)
            for a, b, s, d in zip(sweep["A_f"], sweep["A_b"], sig, dof, strict=True)], ""


def _path_level(infl: Influence, amps: np.ndarray, phases: np.ndarray, level: bool) -> float:
    """The drive level of a path: the RMS wave amplitude the fitted influence predicts
    everywhere along it (m: its smallest value when levelled, else its mean)."""
    d = drive_vector(amps, phases)
    rms = np.sqrt(np.abs(d @ infl.bf) ** 2 + np.abs(d @ infl.bb) ** 2)
    return float(np.min(rms) if level else np.mean(rms))


def _levelled_amplitudes(infl: Influence, cline: ControlLine, v: np.ndarray, a_max: float,
                         level: bool, target: float | None = None
                         ) -> tuple[np.ndarray, float]:
    """The path's drive amplitudes at ``v`` (linear between the two ends), scaled so the RMS
    amplitude stays at ``target`` (m; default its mean value at the two ends) when ``level``
    and the limits allow; returns the amplitudes and the remaining RMS change (%, (max -
    min)/max) along the path."""
    amps, _ = cline.drive(v)
    af, ab = cline.waves(infl, v)
    rms = np.sqrt(np.abs(af) ** 2 + np.abs(ab) ** 2)
    scale = np.ones_like(v)
    if level:
        ends = 0.5 * (rms[0] + rms[-1]) if target is None else target
        scale = np.minimum(ends / rms, a_max / np.max(amps, axis=1))
    final = rms * scale
    return amps * scale[:, None], float(100 * (final.max() - final.min()) / final.max())


def summary(result: CalibrationResult, params: CalibrateParams) -> dict[str, Any]:
    """The JSON summary of a calibration (radians; line coefficients in units of pi)."""
    ln = result.line
    return {
        "line": {"s2": ln.s2, "c2": ln.c2, "s3": ln.s3, "c3": ln.c3},
        "line_sigma": result.line_sigma,
        "symmetric": {"s": result.symmetric[0], "c": result.symmetric[1],
                      "rms_rad": result.symmetric[2]},
        "points": result.points,
        "twr_at": result.twr_at(),
        "max_twr_error": result.max_twr_error(),
        "twr_before_at": {"-1": float(result.before["twr"][0]),
                          "1": float(result.before["twr"][-1])},
        "rms_change_pct": result.rms_change_pct,
        "twr_noise_floor": result.twr_floor,
        "twr_bound_at": result.twr_bound_at(),
        "twr_bound_along": result.twr_bound_along(),
        "twr_bound_u": result.after["u"].tolist(),
        "twr_error_bound": result.twr_error_bound(),
        "bound_terms": result.bound_terms(),
        "bound": {"confidence": params.confidence, "gain_tolerance": params.gain_tolerance,
                  "contamination_tolerance": params.contamination_tolerance,
                  "target_twr_bound": params.target_twr_bound,
                  "why_none": result.no_bound or None},
        "measurements": result.measurements,
        "verification_captures": result.verification_captures,
        "influence": {"forward": result.influence.bf, "backward": result.influence.bb,
                      "noise_m": result.influence.sigma},
    }


def check_targets(result: CalibrationResult, params: CalibrateParams) -> list[str]:
    """The targets the verification missed (empty when the calibration is good)."""
    missed = []
    for end, t in result.twr_at().items():
        if not t <= params.target_twr_ends:
            missed.append(f"TWR at u = {end} is {t:.4f} (target <= {params.target_twr_ends})")
    err = result.max_twr_error()
    if not err <= params.target_twr_error:
        missed.append(f"max |TWR(u) - ideal| is {err:.4f} (target <= "
                      f"{params.target_twr_error})")
    return missed



def check_bound(result: CalibrationResult, params: CalibrateParams) -> list[str] | None:
    """The bounds over ``target_twr_bound`` (empty: met; None: there is no bound)."""
    at = result.twr_bound_at()
    if at is None:
        return None
    terms = result.bound_terms() or {}
    return [f"the {params.confidence:.0%} bound of the true TWR at u = {end} is {b:.4f} "
            f"(target <= {params.target_twr_bound}; dominated by "
            f"{terms.get(end, {}).get('dominant', '?')})"
            for end, b in at.items() if not b <= params.target_twr_bound]


def stored_entry(result: CalibrationResult, params: CalibrateParams) -> dict[str, Any]:
    """The bench state's ``calibration`` entry: the control path, its drive, and what
    ``labctl calibrate --check`` compares against (TWR and RMS amplitude, m, at u = +-1)."""
    after = result.after
    ends = {"-1": float(after["rms"][0]), "1": float(after["rms"][-1])}
    from procedures.gap import level_entry, stored_waves

    gap_at = result.gap.gap_at() if result.gap is not None else None
    from procedures.tracking import reference

    tracking = reference(result.influence, params.freq_hz, params.doublet, params.orientation,
                         params.k)
    return {**result.calibration_entry(), "freq_hz": params.freq_hz, "tracking": tracking,
            "settle_s": params.settle_s, "twr_at": result.twr_at(), "rms_at_m": ends,
            "twr_bound_at": result.twr_bound_at(),
            "level": level_entry(result.level_rms_m, params.gap_m, gap_at),
            "doublet": params.doublet,
            "waves": stored_waves(after["u"], after["A_f"], after["A_b"], after["sigma"],
                                  after["dof"]) if "A_f" in after else None}
