"""``labctl calibrate --check``: has the current calibration drifted?

Two captures, at the travelling-wave ends u = -1 and u = +1 of the calibrated control path,
compared with what the calibration measured there: the TWR must stay below a tolerance and
the RMS wave amplitude must not have changed by more than a tolerance (%).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from procedures.capture import capture_current, energise

if TYPE_CHECKING:  # pragma: no cover
    from drivers import Bench
    from labctl.core.benchstate import BenchState
    from labctl.core.sink import RunSink


@dataclass
class DriftResult:
    """The ends of the control path now, against the calibration.

    Attributes
    ----------
    source : str or None
        The calibration's run file (resolved), if known.
    rows : dict
        Per end (``"-1"``, ``"1"``): ``twr``, ``swr_inv`` (1) and ``rms_m`` (m) now.
    drift : dict
        Per end: ``twr_then``, ``twr_now``, ``bound_then`` (the calibration's bound of the
        true TWR there, None when it has none) and, if the calibration recorded the amplitude,
        ``amplitude_change_pct`` (%).
    twr_tol, amp_tol
        The tolerances: largest TWR (1), largest amplitude change (%).
    missed : list of str
        The tolerances exceeded, in words (empty: no drift).
    """

    source: str | None
    rows: dict[str, dict[str, float]]
    drift: dict[str, dict[str, Any]]
    twr_tol: float
    amp_tol: float
    missed: list[str] = field(default_factory=list)
    #: the ring's resonance drift since the calibration, Hz (None: the calibration has no
    #: tracking reference), what tracking covers (its lock range, Hz), and the TWR at the
    #: ends at the tracked frequency (calibrated + drift; None: not measured)
    drift_hz: float | None = None
    range_hz: float | None = None
    tracked_twr: dict[str, float] | None = None
    #: why a re-calibration is advised (empty: it is not)
    advice: list[str] = field(default_factory=list)

    @property
    def drifted(self) -> bool:
        return bool(self.missed)

    @property
    def recalibrate_advised(self) -> bool:
        """Recalibrate: the TWR bound above its target where tracking would hold the ring,
        or a drift beyond what tracking covers (without a tracking reference: drifted)."""
        return bool(self.advice) if self.drift_hz is not None else self.drifted

    @property
    def mean_rms_m(self) -> float:
        """Mean RMS wave amplitude of the ends, m."""
        return float(np.mean([r["rms_m"] for r in self.rows.values()]))

    def summary(self, run_file: str) -> dict[str, Any]:
        """The run's results (JSON-able)."""
        rows = self.rows
        return {"calibration": self.source, "twr_at": {k: v["twr"] for k, v in rows.items()},
                "rms_m": {k: v["rms_m"] for k, v in rows.items()}, "drift": self.drift,
                "twr_tolerance": self.twr_tol, "amplitude_tolerance_pct": self.amp_tol,
                "drifted": self.drifted, "drift_hz": self.drift_hz,
                "tracking_range_hz": self.range_hz, "twr_tracked_at": self.tracked_twr,
                "recalibrate_advised": self.recalibrate_advised, "advice": self.advice,
                "run_file": run_file, "captures": 2 + (2 if self.tracked_twr else 0)}


def compare(rows: dict[str, dict[str, float]], cal: dict[str, Any], twr_tol: float,
            amp_tol: float) -> DriftResult:
    """Judge the ends measured now (``rows``) against the calibration entry ``cal``."""
    then_twr = cal.get("twr_at") or {}
    then_rms = cal.get("rms_at_m") or {}
    drift = {}
    for end, r in rows.items():
        # calibrations stored before bounds existed have none: "no bound", not a failure
        d: dict[str, Any] = {"twr_then": then_twr.get(end), "twr_now": r["twr"],
                             "bound_then": (cal.get("twr_bound_at") or {}).get(end)}
        if then_rms.get(end):
            d["amplitude_change_pct"] = 100 * (r["rms_m"] / then_rms[end] - 1)
        drift[end] = d
    # a vibrometer-refined calibration drives the true waves clean, so the sensors (whose
    # gain and k-1 errors the scans corrected for) read a TWR of their own there: the
    # tolerance is on top of what they read when it was made
    seen = cal.get("sensor_twr_at") or {}
    amp = [abs(d["amplitude_change_pct"]) for d in drift.values()
           if "amplitude_change_pct" in d]
    missed = []
    for end, r in rows.items():
        ref = float(seen.get(end) or 0.0)
        if not r["twr"] <= ref + twr_tol:
            was = f" (the sensors read {ref:.4f} at this refined calibration)" if ref else ""
            missed.append(f"TWR {r['twr']:.4f} at u = {end} exceeds {ref + twr_tol:.4f}{was}")
    if amp and not max(amp) <= amp_tol:
        missed.append(f"the wave amplitude changed by {max(amp):.1f}% since the "
                      f"calibration (tolerance {amp_tol:g}%)")
    source = str(Path(cal.get("source", "")).resolve()) if cal.get("source") else None
    return DriftResult(source, rows, drift, twr_tol, amp_tol, missed)


def check_calibration(bench: Bench, run: RunSink, state: BenchState, calibration: Any = None,
                      *, twr_tol: float = 0.03, amp_tol: float = 10.0,
                      target_bound: float = 0.05) -> DriftResult:
    """Capture the waves at u = -1 and u = +1 and compare them with the calibration's.

    Parameters
    ----------
    bench, run, state
        The open bench, its run, its bench state (the current calibration).
    calibration : path, optional
        Check this calibration run instead of the bench state's (it is loaded).
    twr_tol : float
        Largest TWR accepted at the ends (1).
    amp_tol : float
        Largest change of the RMS wave amplitude since the calibration, %.
    target_bound : float
        Largest accepted bound of the true TWR at the ends (1): with a tracking reference
        the ends are measured again at the calibrated frequency plus the drift (what the
        tracker holds), and the calibration's bound there, raised by any rise of the TWR
        since, is judged against it.
    """
    cal = run.use("calibration", state, calibration, required=True)
    if calibration is not None:
        bench.fpga.load_calibration(cal, source=str(calibration))
    stator = bench.config.stator
    bench.fpga.frequency_hz = float(cal.get("freq_hz", stator["nominal_freq_Hz"]))
    energise(bench)
    ref = cal.get("tracking")
    rows, errs = _ends(bench, cal, ref)
    res = compare(rows, cal, twr_tol, amp_tol)
    if ref is None or not errs:
        return res
    res.drift_hz = -float(np.mean(errs))
    res.range_hz = float(ref.get("range_hz", 50.0))
    if abs(res.drift_hz) > res.range_hz:
        res.advice.append(f"the ring drifted about {res.drift_hz:+.0f} Hz since the "
                          f"calibration, beyond what tracking covers (+-{res.range_hz:.1f} Hz; "
                          "the detector's estimate is approximate out there)")
        return res
    bench.fpga.frequency_hz = float(cal["freq_hz"]) + res.drift_hz
    tracked, _ = _ends(bench, cal, None)
    res.tracked_twr = {e: r["twr"] for e, r in tracked.items()}
    for end, r in tracked.items():
        then = (cal.get("twr_at") or {}).get(end)
        b0 = (cal.get("twr_bound_at") or {}).get(end)
        bound = (b0 if b0 is not None else r["twr"]) + max(0.0, r["twr"] - (then or 0.0))
        if not bound <= target_bound:
            res.advice.append(f"at the tracked frequency the bound of the true TWR at u = "
                              f"{end} is {bound:.4f} (target <= {target_bound:g})")
    return res


def _ends(bench: Bench, cal: dict[str, Any], ref: dict[str, Any] | None
          ) -> tuple[dict[str, dict[str, float]], list[float]]:
    """The waves at u = -1 and +1 at the present frequency, and (with the tracking
    reference ``ref``) the detector's frequency error there, Hz."""
    from procedures.tracking import detuning_hz

    rows, errs = {}, []
    k = bench.config.stator["k"]
    for u in (-1.0, 1.0):
        bench.fpga.ramp_to_u(u)
        cap = capture_current(bench, k, settle_s=float(cal.get("settle_s", 0.1)))
        rows[f"{u:+.0f}".replace("+", "")] = {"twr": cap.twr, "swr_inv": cap.swr_inv,
                                              "rms_m": cap.rms}
        if ref is not None and bench.fpga.path is not None:
            amps, phases = bench.fpga.path.at(u)
            errs.append(detuning_hz(ref, cap.x, amps, phases)[0])
    return rows, errs
