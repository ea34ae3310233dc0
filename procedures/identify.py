"""``labctl tf`` on the bench: the control path to drive, the sine dwell, the fit's acceptance.

:func:`identify_plant` loads the calibration the dwell drives through (the bench state's, a
given run's, or the paper's Eq. 27 line knowingly), sets the drive frequency, measures the
transfer function (:func:`procedures.tf.measure_tf`) and judges its 4th-order fit;
:meth:`PlantIdentification.misfit` says why no plant may be stored.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from labctl.core.errors import InputError
from procedures.tf import TfParams, TfResult, measure_tf

if TYPE_CHECKING:  # pragma: no cover
    from drivers import Bench
    from labctl.core.benchstate import BenchState
    from labctl.core.sink import RunSink

#: Largest rms misfit of the fit for the model to be stored as the bench's plant.
MAX_RMS_DB = 6.0
MAX_RMS_DEG = 20.0
#: The paper's Eq. 27 control line, as a calibration entry (``--nominal``).
NOMINAL_CALIBRATION = {"line": {"s2": 1 / 3, "c2": 1.0, "s3": 1 / 3, "c3": 1.0}}
NOMINAL_SOURCE = "Eq. 27 (--nominal)"


def require_calibration(state: BenchState, nominal: bool, calibration: Any) -> None:
    """Refuse (InputError) a dwell on a bench with no calibration, unless ``nominal``."""
    if not nominal and calibration is None and state.get("calibration") is None:
        raise InputError(f"bench {state.bench_id} has no calibration in {state.out_dir}",
                         hint="run `labctl calibrate` first, or pass --nominal to drive "
                              "the paper's Eq. 27 path knowingly")


@dataclass
class PlantIdentification:
    """A measured transfer function, the drive it was measured at, and its fit's verdict."""

    result: TfResult
    drive_hz: float
    calibration: str | None  # what control path was driven

    @property
    def model(self) -> Any:
        """The fitted FrfModel, or None if nothing was fitted."""
        return self.result.fit.model if self.result.fit is not None else None

    def misfit(self) -> str | None:
        """Why the fit may not be stored as the bench's plant, else None."""
        fit = self.result.fit
        if fit is None:
            return "no model fitted: no plant stored"
        if fit.rms_mag_db <= MAX_RMS_DB and math.degrees(fit.rms_phase_rad) <= MAX_RMS_DEG:
            return None
        return ("the 4th-order model does not fit the measured response (rms misfit "
                f"{fit.rms_mag_db:.3g} dB / {math.degrees(fit.rms_phase_rad):.3g} deg, "
                f"limits {MAX_RMS_DB:g} dB / {MAX_RMS_DEG:g} deg): no plant stored")

    def summary(self, run_file: str, figures: list[str]) -> dict[str, Any]:
        """The run's results (JSON-able), with its file and figures."""
        fit, m = self.result.fit, self.model
        summ = {**self.result.summary(), "run_file": run_file, "figures": figures,
                "drive_hz": self.drive_hz, "calibration": self.calibration}
        if fit is not None:
            summ["transfer_function"] = {"num": fit.summary()["num"],
                                         "den": fit.summary()["den"],
                                         "delay_s": m.delay_s, "lag_rad_s": m.lag_rad_s}
        summ["plant_stored"] = self.misfit() is None
        return summ


def _drive_path(bench: Bench, run: RunSink, state: BenchState, nominal: bool,
                calibration: Any) -> tuple[float, dict[str, Any]]:
    """Load the control path to drive; returns the drive frequency, Hz, and the
    calibration entry ({}: Eq. 27)."""
    st = bench.config.stator
    if nominal:
        bench.fpga.load_calibration(NOMINAL_CALIBRATION, source=NOMINAL_SOURCE)
        res_entry = state.get("resonance")
        return float((res_entry or {}).get("operating_hz") or st["nominal_freq_Hz"]), {}
    cal = run.use("calibration", state, calibration, required=True)
    if calibration is not None:
        bench.fpga.load_calibration(cal, source=str(calibration))
    return float(cal.get("freq_hz") or st["nominal_freq_Hz"]), cal


def identify_plant(bench: Bench, run: RunSink, state: BenchState, params: TfParams, *,
                   nominal: bool = False, calibration: Any = None,
                   progress: Callable[[str], None] | None = None) -> PlantIdentification:
    """Sine-dwell transfer function u -> theta on the bench's control path, fitted.

    Parameters
    ----------
    bench, run, state
        The open bench, its run, its bench state (calibration, resonance).
    params : TfParams
        The dwell (validated by the caller).
    nominal : bool
        Drive the paper's Eq. 27 path (no calibration), at the resonance's operating
        frequency or the nominal one.
    calibration : path, optional
        Drive this calibration run's path instead of the bench state's.
    progress : callable, optional
        Called with a message at the spin-up and after every frequency.
    """
    drive_hz, cal = _drive_path(bench, run, state, nominal, calibration)
    bench.fpga.frequency_hz = drive_hz
    result = measure_tf(bench, run, params, progress=progress, calibration=cal)
    source = (NOMINAL_SOURCE if nominal
              else (bench.calibration or {}).get("source", str(calibration)))
    return PlantIdentification(result, drive_hz, source)
