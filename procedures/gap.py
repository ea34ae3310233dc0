"""The rotor's levitation gap from the measured waves: the squeeze film's lift balance.

The gap is not controlled: the rotor floats where the film's lift carries its weight,
``F_L(h; |A_f|, |A_b|) = m g`` (paper Eqs. 20, 22 at rest). Given the wave amplitudes the
sensors measured (m), the film model's lift (a lift/torque table made by the Reynolds solver,
handed in as a callable: procedures never import ``sim``) and the bench file's rotor mass,
:func:`estimate_gaps` solves the balance with :func:`procedures.friction.levitation_torque`
and states how far the true gap can be from the estimate: the sensors' own errors (the
stated ``[sensors] gain_tolerance``, the k-1 contamination tolerance, each capture's noise)
move the measured amplitudes, and the gap moves with them. :func:`target_rms` inverts the
balance for ``labctl calibrate --gap-um``: the RMS wave amplitude at which the rotor floats
at a requested gap. :func:`check_level` guards the results measured at one drive level
(friction, plant, controller) against use at another.

What the model leaves out (docs/calibration.md, "The levitation gap"): the table's own error
(~1 % in lift), the radial mode shape (R = 1), the air's constants (nominal), a rotor mass
other than the bench file's, and any force but gravity and the film (a bearing that carries
part of the weight, a tilted rotor).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from labctl.core.errors import InputError

if TYPE_CHECKING:
    from procedures.friction import FilmModel

#: relative difference of the drive level (the calibrated path's RMS wave amplitude) above
#: which friction, plant and controller results no longer hold for the current calibration
#: (the film torque goes as the amplitude squared: 3 % on the level is ~6 % on the torque)
LEVEL_RTOL = 0.03
_SQRT2 = math.sqrt(2.0)


@dataclass(frozen=True)
class GapModel:
    """The lift balance of one bench at one drive frequency.

    Attributes
    ----------
    film : callable
        ``film(af_m, ab_m, gap_m) -> (lift_N, torque_Nm)``, broadcasting, NaN outside the
        table's range except in its excluded corner (crests within 10 % of the rotor), where
        the lift is +inf (more than at any covered point).
    mass_kg : float
        Rotor mass (the bench file's ``[rotor] mass_kg``), kg.
    gap_range_m : (float, float)
        Gaps the film model covers at this frequency, m.
    source : str
        The film table's file (for messages and the run file).
    """

    film: FilmModel
    mass_kg: float
    gap_range_m: tuple[float, float]
    source: str = ""


@dataclass(frozen=True)
class GapTolerances:
    """What the sensors cannot see, as stated in the bench file (rms, 1), and the confidence.

    ``contamination_common`` is the largest relative error a k-1 response up to the stated
    tolerance adds to both waves alike (``t / |G|``, :func:`contamination_common`), and
    ``contamination_mix`` its worst-case coupling between the two directions (``o_c`` of
    :func:`procedures.twrbound.contamination_coupling`); NaN: not known (no resonance).
    """

    gain: float = 0.01
    contamination_common: float = 0.0
    contamination_mix: float = 0.0
    confidence: float = 0.99
    k: int = 11


@dataclass(frozen=True)
class GapEstimate:
    """The gap at each measured wave, with the range the truth lies in.

    Attributes
    ----------
    u : ndarray
        Where the waves were measured (the control variable), 1.
    gap_m : ndarray
        Estimated gap, m; NaN where the model has none (``status``).
    low_m, high_m : ndarray
        The range of the true gap at the stated confidence, m (NaN: not known).
    amplitude_error : ndarray
        The relative error of the measured RMS amplitude behind the range (1).
    terms : dict of str -> ndarray
        Each source's share of ``amplitude_error`` (1): ``sensor gains``, ``k-1
        contamination``, ``noise``.
    status : list of str
        ``"ok"``, ``"touch-down"`` (too little lift at the smallest gap of the model) or
        ``"above the model's range"``.
    """

    u: np.ndarray
    gap_m: np.ndarray
    low_m: np.ndarray
    high_m: np.ndarray
    amplitude_error: np.ndarray
    terms: dict[str, np.ndarray]
    status: list[str]

    def at(self, u: float) -> tuple[float, float, float]:
        """Gap, low and high at ``u`` (m), linear between the measured u (NaN beyond)."""
        order = np.argsort(self.u)
        uu = self.u[order]
        if not uu[0] - 1e-9 <= u <= uu[-1] + 1e-9:
            return math.nan, math.nan, math.nan
        return tuple(float(np.interp(u, uu, a[order]))  # type: ignore[return-value]
                     for a in (self.gap_m, self.low_m, self.high_m))

    def at_ends(self) -> dict[str, dict[str, float | None]]:
        """``{"-1": {"gap_m", "low_m", "high_m"}, "0": ..., "1": ...}`` (None: not known)."""
        out: dict[str, dict[str, float | None]] = {}
        for key in ("-1", "0", "1"):
            g, lo, hi = self.at(float(key))
            out[key] = {n: (v if math.isfinite(v) else None)
                        for n, v in (("gap_m", g), ("low_m", lo), ("high_m", hi))}
        return out

    def gap_at(self) -> dict[str, float | None]:
        """The form of ``twr_at``: keys "-1", "0", "1", the estimated gap in m."""
        return {k: v["gap_m"] for k, v in self.at_ends().items()}

    def dominant(self) -> str:
        """The source that contributes most to the range (over all points)."""
        worst = {name: float(np.max(t)) if np.all(np.isfinite(t)) else 0.0
                 for name, t in self.terms.items()}
        return max(worst, key=lambda n: worst[n])


def _normal_quantile(p: float) -> float:
    """Upper quantile z with P(N(0,1) > z) = p (bisection on erfc; 1e-12)."""
    lo, hi = 0.0, 40.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if 0.5 * math.erfc(mid / _SQRT2) > p:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def contamination_common(tol: float, freq_hz: float,
                         doublet: tuple[tuple[float, float], tuple[float, float]] | None
                         ) -> float:
    """Largest relative error a k-1 response up to ``tol`` adds to both waves alike.

    The three sensors see the k-1 doublet's quasi-static response ``c`` (relative to the
    working doublet's resonant gain) added to both modal responses (docs/calibration.md,
    "Accuracy"), so the seen amplitudes are ``(G + c)/G`` times the true ones, G the mean
    modal response at the drive frequency in units of the resonant gain: at most
    ``tol / (|G| - tol)``. 0 when ``tol`` is 0, NaN when the doublet is unknown.
    """
    if tol == 0.0:
        return 0.0
    if doublet is None:
        return math.nan
    from procedures.twrbound import doublet_responses

    h = doublet_responses(freq_hz, doublet)
    g = abs(0.5 * (h[0] + h[1]))
    return tol / (g - tol) if g > tol else math.inf


def solve_gaps(model: GapModel, af_m: Any, ab_m: Any) -> tuple[np.ndarray, list[str]]:
    """Equilibrium gaps (m) for the waves ``af_m``, ``ab_m`` (m) and each one's status."""
    # imported here: the level check, which every closed-loop command runs, needs neither
    from procedures.friction import levitation_torque

    af = np.abs(np.atleast_1d(np.asarray(af_m, complex))).astype(float)
    ab = np.abs(np.atleast_1d(np.asarray(ab_m, complex))).astype(float)
    lev = levitation_torque(model.film, af, ab, model.mass_kg, gap_range=model.gap_range_m)
    gap = np.asarray(lev.gap_m, float).copy()
    top = model.gap_range_m[1] * (1 - 1e-9)
    above = np.isfinite(gap) & (gap >= top)
    gap[above] = math.nan
    status = ["touch-down" if t else "above the model's range" if a else "ok"
              for t, a in zip(np.asarray(lev.touched), above, strict=True)]
    return gap, status


def amplitude_errors(af_m: Any, ab_m: Any, sigma_m: Any, dof: Any, tol: GapTolerances
                     ) -> dict[str, np.ndarray]:
    """Per capture, each source's bound of the relative error of the measured RMS amplitude.

    * **sensor gains**, independent per sensor with rms ``tol.gain``: their mean scales both
      waves (rms ``gain/sqrt 3``; normal quantile at ``0.4 alpha``), their first spatial
      harmonic beta (:func:`procedures.twrbound.gain_variance`, at ``0.2 alpha``) moves
      amplitude between the directions, ``|A_f| |A_b| / P`` of it onto the RMS;
    * **k-1 contamination**, worst case: ``contamination_common`` plus ``contamination_mix``
      times ``|A_f| |A_b| / P``;
    * **noise**: the capture's complex noise ``sigma`` (its own window scatter, ``dof``
      degrees of freedom) projected on the RMS amplitude, at ``0.4 alpha``.

    The three are added (a union bound: the range holds at ``tol.confidence`` or better).
    """
    af = np.abs(np.atleast_1d(np.asarray(af_m, complex)))
    ab = np.abs(np.atleast_1d(np.asarray(ab_m, complex)))
    sig = np.atleast_1d(np.asarray(sigma_m, float))
    dofs = np.broadcast_to(np.atleast_1d(np.asarray(dof, int)), af.shape)
    p = af * af + ab * ab
    rms = np.sqrt(p)
    with np.errstate(invalid="ignore", divide="ignore"):
        mix = np.where(p > 0, af * ab / p, 0.0)
    from procedures.twrbound import gain_variance, tail_radius2

    alpha = 1.0 - tol.confidence
    common = _normal_quantile(0.2 * alpha) * tol.gain / math.sqrt(3.0)
    beta = math.sqrt(tail_radius2(0.2 * alpha, 0) * gain_variance(tol.gain, tol.k))
    gains = common + beta * mix
    # NaN: not known (no resonance): left out of the range, and said so
    cont = tol.contamination_common + tol.contamination_mix * mix
    noise = np.array([math.sqrt(tail_radius2(0.4 * alpha, int(d))) * s / r
                      if math.isfinite(s) and r > 0 else 0.0
                      for s, d, r in zip(np.broadcast_to(sig, af.shape), dofs, rms,
                                         strict=True)])
    return {"sensor gains": gains, "k-1 contamination": cont, "noise": noise}


def estimate_gaps(model: GapModel, u: Any, af_m: Any, ab_m: Any, sigma_m: Any, dof: Any,
                  tol: GapTolerances) -> GapEstimate:
    """The gap the model gives for each measured wave, and the range of the true gap.

    Parameters
    ----------
    model : GapModel
        Film model, rotor mass, the gaps it covers.
    u : array
        Where each wave was measured (1).
    af_m, ab_m : array
        The measured (sensor-derived) wave amplitudes, m (complex or magnitudes).
    sigma_m, dof : array
        Each capture's complex noise of one wave amplitude (m) and its degrees of freedom.
    tol : GapTolerances
        The bench file's stated tolerances and the confidence.

    Returns
    -------
    GapEstimate
        The range's ends are the gaps of the measured waves scaled by ``1 -+ e``, e the
        summed amplitude error (:func:`amplitude_errors`): the gap grows with the amplitude.
    """
    af = np.atleast_1d(np.asarray(af_m, complex))
    ab = np.atleast_1d(np.asarray(ab_m, complex))
    gap, status = solve_gaps(model, af, ab)
    terms = amplitude_errors(af, ab, sigma_m, dof, tol)
    err = np.asarray(sum(np.nan_to_num(t, nan=0.0) for t in terms.values()), float)
    low, _ = solve_gaps(model, af * (1 - err), ab * (1 - err))
    high, _ = solve_gaps(model, af * (1 + err), ab * (1 + err))
    bad = ~np.isfinite(gap)
    low[bad] = math.nan
    high[bad] = math.nan
    return GapEstimate(np.atleast_1d(np.asarray(u, float)), gap, low, high, err, terms,
                       status)


def sweep_gaps(model: GapModel, sweep: Mapping[str, np.ndarray], fallback: tuple[float, int],
               tol: GapTolerances) -> GapEstimate:
    """:func:`estimate_gaps` for a verification sweep (``u``, ``A_f``, ``A_b``, ``sigma``,
    ``dof``); a capture without its own noise estimate takes ``fallback`` (noise m, dof)."""
    own = np.isfinite(sweep["sigma"]) & (np.asarray(sweep["dof"]) > 0)
    sig = np.where(own, sweep["sigma"], fallback[0])
    dof = np.where(own, sweep["dof"], fallback[1])
    return estimate_gaps(model, sweep["u"], sweep["A_f"], sweep["A_b"], sig, dof, tol)


def target_rms(model: GapModel, gap_m: float, *, mix: float = 0.0) -> float:
    """The RMS wave amplitude (m) at which the model's rotor floats at ``gap_m``.

    ``mix`` is the wave's signed SWR^-1 (1 or -1: travelling, 0: standing); the lift of a
    wave of given RMS amplitude depends on the mix only at finite amplitude (<0.1 % at the
    bench's ~2 % of the gap). Bisection in log amplitude: lift grows with the amplitude.

    Raises
    ------
    InputError
        ``gap_m`` outside the model's range, or no amplitude within it lifts the rotor there.
    """
    lo_gap, hi_gap = model.gap_range_m
    if not (math.isfinite(gap_m) and lo_gap <= gap_m <= hi_gap):
        raise InputError(f"--gap-um {gap_m * 1e6:g}: the film model ({model.source}) covers "
                         f"gaps {lo_gap * 1e6:.3g}..{hi_gap * 1e6:.3g} um only",
                         hint="choose a gap inside that range (or a film table that covers "
                              "it: `labctl sim table --h0-min/--h0-max ... -o FILE`)")
    weight = model.mass_kg * 9.80665
    s = min(abs(mix), 1.0)
    fa, fb = math.sqrt((1 + s) / 2), math.sqrt((1 - s) / 2)  # |A_f|, |A_b| per unit RMS
    lo, hi = math.log(1e-4 * gap_m), math.log(0.9 * gap_m / (fa + fb))
    lift_hi, _ = model.film(np.array([fa * math.exp(hi)]), np.array([fb * math.exp(hi)]),
                            np.array([gap_m]))
    if not float(np.asarray(lift_hi)[0]) >= weight:
        raise InputError(f"--gap-um {gap_m * 1e6:g}: by the film model no wave that leaves the "
                         f"gap open lifts {model.mass_kg:g} kg there",
                         hint="choose a larger gap, or check [rotor] mass_kg")
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        a = math.exp(mid)
        lift, _ = model.film(np.array([fa * a]), np.array([fb * a]), np.array([gap_m]))
        if float(np.asarray(lift)[0]) >= weight:
            hi = mid
        else:
            lo = mid
    return math.exp(0.5 * (lo + hi))


def unreachable(gap_m: float, rms_target_m: float, rms_reach_m: float, model: GapModel,
                a_max: float) -> InputError:
    """The refusal of a gap the drive cannot reach, with the largest gap it can."""
    reach, _ = solve_gaps(model, np.array([rms_reach_m]), np.array([0.0]))
    best = (f"at most {reach[0] * 1e6:.1f} um" if math.isfinite(reach[0]) else
            "no gap within the model's range")
    return InputError(
        f"--gap-um {gap_m * 1e6:g}: the rotor ({model.mass_kg:g} kg) floats at "
        f"{gap_m * 1e6:g} um with an RMS wave of {rms_target_m * 1e6:.3f} um by the model, "
        f"but the drive reaches {rms_reach_m * 1e6:.3f} um along the whole path within the "
        f"bench's amplitude limit {a_max:g} of full scale: {best}",
        hint="request a smaller gap, or raise [limits] max_drive in the bench file if the "
             "actuators allow it")


def level_entry(rms_m: float, gap_request_m: float | None, gap_at: Mapping[str, Any] | None
                ) -> dict[str, Any]:
    """The ``level`` a calibration stores: the drive level its path was levelled to."""
    return {"rms_m": float(rms_m), "gap_request_m": gap_request_m,
            "gap_at_m": dict(gap_at) if gap_at is not None else None,
            "rtol": LEVEL_RTOL}


def check_level(entry: Mapping[str, Any] | None, role: str, calibration: Mapping[str, Any]
                | None, remedy: str) -> str | None:
    """Refuse a result measured at another drive level than the current calibration's.

    Parameters
    ----------
    entry : mapping or None
        The ``friction``, ``plant`` or ``controller`` entry; its ``drive_level`` (the
        ``level`` of the calibration it was measured on) is compared. None: nothing to check.
    role : str
        The entry's role, for the message.
    calibration : mapping or None
        The bench's current calibration entry (its ``level``).
    remedy : str
        The command that re-measures the result (``labctl sweep`` ...).

    Returns
    -------
    str or None
        A warning when either level is unknown (results of earlier versions, an Eq. 27
        path), else None.

    Raises
    ------
    InputError
        When both are known and differ by more than :data:`LEVEL_RTOL`.
    """
    if entry is None:
        return None
    theirs = (entry.get("drive_level") or {}).get("rms_m")
    ours = ((calibration or {}).get("level") or {}).get("rms_m")
    where = entry.get("source", "the bench state")
    if theirs is None or ours is None:
        which = ("it records no drive level (an earlier labctl, or the Eq. 27 path)"
                 if theirs is None else "the current calibration records no drive level")
        return (f"the {role} ({where}) may have been measured at another drive level: "
                f"{which}; if the drive changed, re-run `{remedy}`")
    if abs(float(theirs) / float(ours) - 1.0) > LEVEL_RTOL:
        gap = ((calibration or {}).get("level") or {}).get("gap_request_m")
        req = f" (--gap-um {gap * 1e6:g})" if gap else ""
        raise InputError(
            f"the {role} ({where}) was measured at an RMS wave amplitude of "
            f"{float(theirs) * 1e6:.3f} um, the current calibration "
            f"({(calibration or {}).get('source')}){req} drives {float(ours) * 1e6:.3f} um: "
            f"the {role} no longer holds (the film torque and the gap change with the level)",
            hint=f"re-run `{remedy}` on the current calibration")
    return None


def format_gap(g: float | None, lo: float | None = None, hi: float | None = None) -> str:
    """``"71.3 um (69.0..73.5)"`` or ``"unknown"``."""
    if g is None or not math.isfinite(g):
        return "unknown"
    if lo is None or hi is None:
        return f"{g * 1e6:.1f} um"
    return f"{g * 1e6:.1f} um ({lo * 1e6:.1f}..{hi * 1e6:.1f})"


def stored_waves(u: Any, af: Any, ab: Any, sigma: Any, dof: Any) -> dict[str, list[Any]]:
    """The verified waves a calibration keeps for its gap (``bench info`` recomputes it)."""
    return {"u": [float(x) for x in u], "af_m": [float(abs(x)) for x in af],
            "ab_m": [float(abs(x)) for x in ab],
            "sigma_m": [float(s) if math.isfinite(s) else None for s in sigma],
            "dof": [int(d) for d in dof]}


def gaps_from_entry(model: GapModel, cal: Mapping[str, Any], tol: GapTolerances
                    ) -> GapEstimate | None:
    """The gap along a stored calibration's path (None: it stores no waves: older)."""
    w = cal.get("waves")
    if not w:
        return None
    sig = [math.nan if s is None else s for s in w["sigma_m"]]
    return estimate_gaps(model, w["u"], w["af_m"], w["ab_m"], sig, w["dof"], tol)


def summary(est: GapEstimate | None, level_rms_m: float, gap_request_m: float | None,
            model: GapModel | None, note: str = "") -> dict[str, Any]:
    """The JSON of a calibration's gap: ``gap_at`` (the form of ``twr_at``, m), the range of
    the truth at each end, the gap along the verified u, the level, and why none if none."""
    out: dict[str, Any] = {"level_rms_m": level_rms_m if math.isfinite(level_rms_m) else None,
                           "gap_request_m": gap_request_m,
                           "film_table": model.source if model is not None else None,
                           "rotor_mass_kg": model.mass_kg if model is not None else None}
    if est is None:
        return {**out, "gap_at": None, "gap_range_at": None, "gap_along": None,
                "gap_note": note or "no film model"}
    ends = est.at_ends()
    return {**out, "gap_at": est.gap_at(),
            "gap_range_at": {k: None if v["low_m"] is None else [v["low_m"], v["high_m"]]
                             for k, v in ends.items()},
            "gap_along": [None if not math.isfinite(g) else float(g) for g in est.gap_m],
            "gap_u": est.u.tolist(), "gap_status": est.status,
            "gap_terms": {n: float(np.max(t)) if np.all(np.isfinite(t)) else None
                          for n, t in est.terms.items()},
            "gap_dominant": est.dominant(), "gap_note": note or None}
