"""Vibrometer-assisted refinement of a calibration: what three sensors cannot see, corrected
from laser-vibrometer scans taken at u = +1 and u = -1 (docs/calibration.md, "Vibrometer-
assisted refinement").

The sensors map the true waves (A_f, A_b) onto the seen ones by a fixed 2 x 2 complex matrix
with equal diagonal elements (sensor gain mismatch and the aliased k-1 doublet,
:mod:`procedures.twrbound`); normalised by the diagonal,

    seen = kappa [[1, x], [y, 1]] true.

The calibration cancelled the *seen* unwanted wave, so at its u = +1 end the true backward
wave is ``r_+ = -y A_f`` (to first order) and at u = -1 the true forward wave is
``r_- = -x A_b``. A scan measures the true waves in its own frame: a common complex factor
(the vibrometer's scale, the trigger delay of the phase reference) and a rotation delta of its
angle reference against the sensors' (``A_f e^{-ik delta}``, ``A_b e^{+ik delta}``). Both are
taken out by the scans themselves: the wanted wave of each scan, against what the identified
influence predicts for the same drive, gives the frame factor of its direction, and the
*other* scan's unwanted wave of that direction is read through it:

    r_+ = A_b^scan(+1) (A_b^seen(-1) / A_b^scan(-1)),
    r_- = A_f^scan(-1) (A_f^seen(+1) / A_f^scan(+1)),

which needs neither the scan's scale nor its phase reference nor its angle offset, only that
both scans share them (one grid, one reference channel). From r_+ and r_- follow y and x, and
the influence in the true frame, ``bf_t = (bf - x bb)/(1 - xy)``, ``bb_t = (bb - y bf)/(1 -
xy)``; the two travelling-wave drives are corrected through it (the minimum-norm change of
channels 2 and 3 that cancels the predicted true unwanted wave), and the line, the remap of u
and the amplitude levelling are recomputed with it, as :mod:`procedures.calibrate` does.

This module is numerics only: the command reads the scans (:mod:`procedures.scan`) and the
calibration, and this module turns them into the refined drives, line and accuracy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from labctl.core.errors import InputError
from procedures.influence import (
    ControlLine,
    DrivePoint,
    Influence,
    correct_point,
    line_swr,
    line_through,
    remap,
    symmetric_fit,
)
from procedures.twrbound import tail_radius2

#: Rayleigh mean: ``E|n| = 0.886 sqrt(E|n|^2)`` for a circular complex Gaussian n
RAYLEIGH_MEAN = math.sqrt(math.pi) / 2


@dataclass(frozen=True)
class ScanWaves:
    """One scan's true waves at one u (the scan's frame: its scale and phase reference).

    Attributes
    ----------
    u : float
        The control value the scan was taken at.
    A_f, A_b : complex
        Inverse-variance weighted mean over the scan radii of the k wave amplitudes (units
        of the scan, m for displacement).
    sigma_f, sigma_b : float
        Their standard errors (complex standard deviation).
    dof : int
        Real degrees of freedom behind the sigmas (the radii's residuals).
    k_minus : float
        The k-1 doublet's amplitude (both directions, RMS) relative to the wanted wave, 1.
    contamination_pct : float
        RMS share of the response outside the k doublet, % (mean over the radii).
    file : str
        The scan file.
    """

    u: float
    A_f: complex
    A_b: complex
    sigma_f: float
    sigma_b: float
    dof: int
    k_minus: float
    contamination_pct: float
    file: str

    @property
    def twr(self) -> float:
        fa, fb = abs(self.A_f), abs(self.A_b)
        return min(fa, fb) / max(fa, fb)


def scan_waves(setting: Any, k: int) -> ScanWaves:
    """The true waves of one processed scan setting (:class:`procedures.scan.SettingResult`).

    Raises
    ------
    InputError
        If the setting has no u, or no radius resolved its noise.
    """
    if setting.u is None:
        raise InputError(f"scan {setting.file}: the setting states no u",
                         hint="label it (UFF ID line 4 'u=1', a CSV '# u: 1') or pass a "
                         "scan of u = +1 and one of u = -1")
    rings = [r for r in setting.rings if math.isfinite(r.sigma_f) and r.sigma_f > 0
             and math.isfinite(r.sigma_b) and r.sigma_b > 0]
    if not rings:
        raise InputError(f"scan {setting.file}: no radius with a noise estimate")
    wf = np.array([1 / r.sigma_f ** 2 for r in rings])
    wb = np.array([1 / r.sigma_b ** 2 for r in rings])
    af = complex(np.sum(wf * np.array([r.A_f for r in rings])) / wf.sum())
    ab = complex(np.sum(wb * np.array([r.A_b for r in rings])) / wb.sum())
    km = []
    for r in rings:
        m = list(np.asarray(r.m))
        amp = [abs(r.B[m.index(s * (k - 1))]) for s in (1, -1) if s * (k - 1) in m]
        km.append(math.sqrt(sum(a * a for a in amp)) / max(abs(r.A_f), abs(r.A_b)))
    dof = int(sum(max(2 * r.n_points - 2 * len(r.m), 0) for r in rings))
    return ScanWaves(float(setting.u), af, ab, float(1 / math.sqrt(wf.sum())),
                     float(1 / math.sqrt(wb.sum())), dof, float(np.mean(km)),
                     float(np.mean([r.contamination_pct for r in rings])), str(setting.file))


def pick_ends(waves: list[ScanWaves]) -> tuple[ScanWaves, ScanWaves]:
    """The scans at u = +1 and u = -1 (exactly one each), refused otherwise."""
    ends = {}
    for end in (1.0, -1.0):
        found = [w for w in waves if abs(w.u - end) < 1e-9]
        if len(found) != 1:
            have = ", ".join(f"{w.u:+g} ({w.file})" for w in waves) or "none"
            raise InputError(f"--refine-with needs exactly one scan at u = {end:+g} "
                             f"(found {len(found)}; the scans' u: {have})",
                             hint="scan while `labctl calibrate --hold-at +1` (then -1) "
                             "holds the calibrated path")
        ends[end] = found[0]
    plus, minus = ends[1.0], ends[-1.0]
    for w, want in ((plus, 1), (minus, -1)):
        fa, fb = abs(w.A_f), abs(w.A_b)
        if (fa > fb) != (want > 0):
            raise InputError(f"scan {w.file} at u = {w.u:+g} shows the wave travelling "
                             f"toward {'-' if want > 0 else '+'}theta: the scan's angle runs "
                             "the other way", hint="re-export it with +z toward the rotor "
                             "side, or check the scan's --clockwise")
    return plus, minus


@dataclass
class Refinement:
    """The refined drives and line, the influence in the true frame and the accuracy.

    ``coupling`` holds the estimated off-diagonal elements x (forward seen from backward)
    and y (backward seen from forward); ``before`` the true TWR the scans measured at the
    old ends; ``estimate``, ``bound`` and ``terms`` the refined ends' expected true TWR, its
    upper bound at the confidence, and the size of each source (relative to the wanted
    wave), per end ``"-1"``/``"1"``.
    """

    influence: Influence
    points: dict[int, DrivePoint]
    control: ControlLine
    symmetric: tuple[float, float, float]
    coupling: dict[str, complex]
    before: dict[str, float]
    estimate: dict[str, float]
    bound: dict[str, float]
    terms: dict[str, dict[str, float]]
    k_minus: dict[str, float]
    confidence: float


def true_frame(infl: Influence, x: complex, y: complex) -> Influence:
    """The influence in the true frame: ``[[1, x], [y, 1]]^-1`` applied to (bf, bb)."""
    det = 1.0 - x * y
    return Influence(bf=(infl.bf - x * infl.bb) / det, bb=(infl.bb - y * infl.bf) / det,
                     sigma=infl.sigma, captures=infl.captures)


def refine(infl: Influence, plus: DrivePoint, minus: DrivePoint, scan_plus: ScanWaves,
           scan_minus: ScanWaves, drive_plus: np.ndarray, drive_minus: np.ndarray,
           a_cap: float, confidence: float = 0.99) -> Refinement:
    """Correct the two travelling-wave drives from the scans (module docstring).

    Parameters
    ----------
    infl : Influence
        The calibration's identified influence (sensor frame), m per unit drive.
    plus, minus : DrivePoint
        The calibration's travelling-wave points.
    scan_plus, scan_minus : ScanWaves
        The scans at u = +1 and -1.
    drive_plus, drive_minus : ndarray of complex, shape (3,)
        The drive phasors ``a e^{-i phi}`` the scans were taken at (the control path's ends).
    a_cap : float
        Largest drive amplitude of a channel at the points, fraction of full scale.
    confidence : float
        Of the bound, 1.
    """
    fp, bp = (complex(infl.bf @ drive_plus), complex(infl.bb @ drive_plus))
    fm, bm = (complex(infl.bf @ drive_minus), complex(infl.bb @ drive_minus))
    lam_f = scan_plus.A_f / fp     # scan units per seen unit, forward-travelling
    lam_b = scan_minus.A_b / bm    # ... backward-travelling
    r_p = scan_plus.A_b / lam_b    # the true unwanted waves at the ends, seen units
    r_m = scan_minus.A_f / lam_f
    y = (bp - r_p) / fp
    x = (fm - r_m) / bm
    tinfl = true_frame(infl, x, y)
    new = {1: cancel(tinfl, plus, a_cap), -1: cancel(tinfl, minus, a_cap)}
    cline = line_through(new[1], new[-1], tinfl)
    est, bnd, terms = {}, {}, {}
    for end, scan, ref in (("1", scan_plus, scan_minus), ("-1", scan_minus, scan_plus)):
        est[end], bnd[end], terms[end] = _accuracy(scan, ref, abs(x) * abs(y), confidence)
    return Refinement(tinfl, new, cline, symmetric_fit(cline.line), {"x": x, "y": y},
                      {"1": scan_plus.twr, "-1": scan_minus.twr}, est, bnd, terms,
                      {"1": scan_plus.k_minus, "-1": scan_minus.k_minus}, confidence)


def cancel(infl: Influence, point: DrivePoint, a_cap: float) -> DrivePoint:
    """The point with its predicted unwanted wave cancelled by the minimum-norm change of
    channels 2 and 3 (:func:`procedures.influence.correct_point`, with every channel within
    ``a_cap``); where no such change stays within the cap, the corrected drive is scaled
    down as a whole until it does (the ring is linear: a common scale changes no TWR)."""
    u_, w_ = (infl.bb, infl.bf) if point.direction > 0 else (infl.bf, infl.bb)
    d = point.drive.astype(complex)
    r = complex(u_ @ d)
    out = correct_point(infl, point, r, a_cap)
    if out is not point:
        return out
    new = d.copy()
    new[1:] += -r * np.conj(u_[1:]) / float(np.sum(np.abs(u_[1:]) ** 2))
    new *= min(1.0, a_cap / float(np.max(np.abs(new))))
    return DrivePoint.from_drive(new, point.direction, float(abs(w_ @ new)))


def _accuracy(scan: ScanWaves, ref: ScanWaves, second_order: float, confidence: float
              ) -> tuple[float, float, dict[str, float]]:
    """Expected true TWR left at one refined end, its upper bound, and the terms (1).

    What is left is the scan's noise on the unwanted wave it measured (relative to the
    wanted wave: the correction copies it, a complex Gaussian), the noise of the other
    scan's wanted wave that fixes the frame (it scales the measured unwanted wave, so it
    counts times the TWR removed), and a margin for what the equal-diagonal map leaves out,
    of the size ``|x||y|`` (the product of the two couplings: the map's inversion is exact
    for that model, and its neglected first-order approximations are smaller still). The
    estimate is the noise's mean magnitude (Rayleigh, ``0.886 sigma``); the bound takes the
    noise at the tail ``0.9 alpha`` with the degrees of freedom of the scan's residuals
    (an F quantile), the frame's noise at ``0.1 alpha``, plus the margin.
    """
    wanted = max(abs(scan.A_f), abs(scan.A_b))
    s_un = scan.sigma_b if abs(scan.A_f) > abs(scan.A_b) else scan.sigma_f
    rel = s_un / wanted                                   # noise of the unwanted, relative
    ref_rel = (ref.sigma_b if abs(ref.A_b) > abs(ref.A_f) else ref.sigma_f) / \
        max(abs(ref.A_f), abs(ref.A_b))                   # noise of the frame factor
    measured = scan.twr                                   # |r|/|A| the correction removed
    alpha = 1.0 - confidence
    noise_hi = math.sqrt(tail_radius2(0.9 * alpha, scan.dof)) * rel
    frame_hi = math.sqrt(tail_radius2(0.1 * alpha, ref.dof)) * ref_rel * measured
    estimate = RAYLEIGH_MEAN * rel
    upper = (noise_hi + frame_hi + second_order) / max(1.0 - noise_hi, 1e-9)
    return estimate, min(upper, 1.0), {"scan_noise": noise_hi, "frame": frame_hi,
                                       "model": second_order}


def refined_path(infl: Influence, cline: ControlLine, k: int, path_points: int, a_max: float,
                 level: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """The remap of u, the levelled amplitudes and the phases of the refined path, as
    :func:`procedures.calibrate.calibrate` makes them: ``(u, v(u), amplitudes, phases,
    rms_change_pct)``."""
    from procedures.calibrate import _levelled_amplitudes

    u = np.linspace(-1.0, 1.0, path_points)
    vgrid = np.linspace(-1.0, 1.0, 2001)
    v_of_u = remap(line_swr(infl, cline, vgrid), vgrid, u, k)
    amps, rms_change = _levelled_amplitudes(infl, cline, v_of_u, a_max, level)
    _, phases = cline.drive(v_of_u)
    return u, v_of_u, amps, phases, rms_change


def point_from(entry: dict[str, Any], direction: int) -> DrivePoint:
    """A travelling-wave point of a calibration's results (``points["+1"]``: phi2, phi3 in
    rad, a1..a3)."""
    p = entry["+1" if direction > 0 else "-1"]
    return DrivePoint((float(p["a1"]), float(p["a2"]), float(p["a3"])),
                      (0.0, float(p["phi2"]), float(p["phi3"])), direction, math.nan)


def influence_from(entry: dict[str, Any]) -> Influence:
    """An :class:`Influence` from its JSON form (``forward``/``backward`` as ``{re, im}``)."""
    def arr(v: Any) -> np.ndarray:
        return np.array([complex(z["re"], z["im"]) if isinstance(z, dict) else complex(z)
                         for z in v])
    sig = entry.get("noise_m")
    return Influence(arr(entry["forward"]), arr(entry["backward"]),
                     float(sig) if sig is not None else math.nan, 6)


def points_entry(points: dict[int, DrivePoint]) -> dict[str, dict[str, float]]:
    """The refined points in the form of a calibration's ``points``."""
    out = {}
    for d, pt in points.items():
        out["+1" if d > 0 else "-1"] = {"phi2": pt.phases[1], "phi3": pt.phases[2],
                                         "a1": pt.amplitudes[0], "a2": pt.amplitudes[1],
                                         "a3": pt.amplitudes[2]}
    return out


@dataclass(frozen=True)
class RefineParams:
    """Settings of a refinement on the bench (SI): the calibration's wavenumber, frequency
    (Hz), settle time (s), the drive cap at the points and the levelling, the path's points,
    the bound's confidence and the windows of the sensor captures."""

    k: int = 11
    freq_hz: float = 28000.0
    settle_s: float = 0.05
    a_cap: float = 0.5
    level: bool = True
    path_points: int = 101
    confidence: float = 0.99
    windows: int = 8


@dataclass
class RefineRun:
    """A refinement as run on the bench: the numbers, the loaded path and what the sensors
    see at its ends now (``sensor``: per end TWR, RMS amplitude (m), A_f, A_b)."""

    refinement: Refinement
    remap_u: np.ndarray
    remap_v: np.ndarray
    amplitudes: np.ndarray
    phases: np.ndarray
    rms_change_pct: float
    sensor: dict[str, dict[str, Any]]

    def entry(self, freq_hz: float, settle_s: float, scans: list[str], source: str
              ) -> dict[str, Any]:
        """The bench state's ``calibration`` entry of the refined calibration."""
        ref, ln = self.refinement, self.refinement.control.line
        return {
            "line": {"s2": ln.s2, "c2": ln.c2, "s3": ln.s3, "c3": ln.c3},
            "symmetric": {"s": ref.symmetric[0], "c": ref.symmetric[1],
                          "rms_rad": ref.symmetric[2]},
            "remap": {"u": self.remap_u.tolist(), "v": self.remap_v.tolist()},
            "table": {"u_min": -1.0, "u_max": 1.0, "amplitudes": self.amplitudes.tolist(),
                      "phases_rad": self.phases.tolist()},
            "freq_hz": freq_hz, "settle_s": settle_s,
            "twr_at": dict(ref.estimate), "twr_bound_at": dict(ref.bound),
            "sensor_twr_at": {e: s["twr"] for e, s in self.sensor.items()},
            "rms_at_m": {e: s["rms_m"] for e, s in self.sensor.items()},
            "influence": {"forward": ref.influence.bf.tolist(),
                          "backward": ref.influence.bb.tolist(),
                          "noise_m": ref.influence.sigma, "frame": "true (scan-refined)"},
            "points": points_entry(ref.points),
            "refined_with": list(scans), "refined_from": source,
        }


def run_refinement(bench: Any, run: Any, params: RefineParams, infl: Influence,
                   points: tuple[DrivePoint, DrivePoint], ends: tuple[np.ndarray, np.ndarray],
                   scans: tuple[ScanWaves, ScanWaves]) -> RefineRun:
    """Refine (:func:`refine`), build the refined control path, load it and capture with the
    sensors at u = -1 and +1 (their view of the refined ends, the reference of a later
    ``--check``; every capture in the run's ``captures`` stream).

    Parameters
    ----------
    bench : Bench
        The open bench.
    run : RunSink
        The refinement's run.
    points : (DrivePoint, DrivePoint)
        The calibration's +1 and -1 points; ``ends`` the drives of its control path at
        u = +1 and -1 (what the scans were taken at), ``scans`` the scans there.
    """
    from drivers import ControlPath
    from procedures.capture import CAPTURE_COLUMNS, capture_current, capture_row, energise

    ref = refine(infl, points[0], points[1], scans[0], scans[1], ends[0], ends[1],
                 params.a_cap, params.confidence)
    u, v, amps, phases, change = refined_path(ref.influence, ref.control, params.k,
                                              params.path_points,
                                              bench.limits.max_amplitude, params.level)
    bench.fpga.frequency_hz = params.freq_hz
    energise(bench)
    bench.fpga.load_path(ControlPath(-1.0, 1.0, amps, phases, source=str(run.path)))
    stream = run.stream("captures", {"u": "1", **CAPTURE_COLUMNS})
    sensor: dict[str, dict[str, Any]] = {}
    for end in (-1.0, 1.0):
        bench.fpga.ramp_to_u(end)
        cap = capture_current(bench, params.k, settle_s=params.settle_s,
                              windows=params.windows)
        stream.append(u=end, **capture_row(cap))
        sensor[f"{end:g}"] = {"twr": cap.twr, "rms_m": cap.rms, "A_f": cap.A_f,
                              "A_b": cap.A_b}
    return RefineRun(ref, u, v, amps, phases, change, sensor)


def summary(rr: RefineRun) -> dict[str, Any]:
    """The JSON summary of a refinement (radians; line coefficients in units of pi)."""
    ref, ln = rr.refinement, rr.refinement.control.line
    return {
        "line": {"s2": ln.s2, "c2": ln.c2, "s3": ln.s3, "c3": ln.c3},
        "symmetric": {"s": ref.symmetric[0], "c": ref.symmetric[1],
                      "rms_rad": ref.symmetric[2]},
        "points": points_entry(ref.points),
        "twr_scanned_before": ref.before,
        "twr_at": ref.estimate, "twr_bound_at": ref.bound, "bound_terms": ref.terms,
        "confidence": ref.confidence,
        "coupling": {"x": ref.coupling["x"], "y": ref.coupling["y"],
                     "abs_x": abs(ref.coupling["x"]), "abs_y": abs(ref.coupling["y"])},
        "k_minus_1_relative": ref.k_minus,
        "sensor_twr_at": {e: s["twr"] for e, s in rr.sensor.items()},
        "rms_change_pct": rr.rms_change_pct,
        "influence": {"forward": ref.influence.bf, "backward": ref.influence.bb,
                      "noise_m": ref.influence.sigma},
    }
