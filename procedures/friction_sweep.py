"""``labctl sweep`` on the bench: the control path swept, the steady speeds, the Eq. 29 fits.

:func:`prepare_sweep` settles the sweep's parameters on the open bench (a resumed run's grid
and completed points, the drive frequency of the calibration or resonance) and refuses a
bench with no calibration unless ``nominal``; :func:`measure_friction` loads the control path
(the calibration, or the paper's Eq. 27 line), runs :func:`procedures.sweep.sweep` and fits
:func:`procedures.friction.fit_sweep`. The squeeze-film model is passed in (procedures never
import ``sim``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from labctl.core.errors import InputError
from labctl.core.wavemap import EQ27
from procedures.friction import FilmModel, FrictionResult, fit_sweep
from procedures.sweep import SweepParams, resume_state, sweep

if TYPE_CHECKING:  # pragma: no cover
    from drivers import Bench
    from labctl.core.benchstate import BenchState
    from labctl.core.sink import RunSink

NOMINAL_SOURCE = "Eq. 27 (--nominal, uncalibrated)"


def prepare_sweep(bench: Bench, state: BenchState, params: SweepParams, record: Any = None,
                  *, nominal: bool = False, calibration: Any = None
                  ) -> tuple[SweepParams, dict[str, Any]]:
    """The sweep's parameters on this bench and the points already done (of ``record``).

    Parameters
    ----------
    bench, state
        The open bench and its bench state (calibration, resonance).
    params : SweepParams
        The grid and settings asked for (ignored when resuming ``record``).
    record : RunRecord, optional
        An interrupted sweep run to resume (its grid, settings, completed points).
    nominal, calibration
        Sweep the Eq. 27 path / this calibration run's path instead of the bench state's.

    Raises
    ------
    InputError
        If the bench has no calibration and neither ``nominal`` nor ``calibration`` is given,
        or ``record`` was not measured on this bench.
    """
    completed: dict[str, Any] = {}
    if record is not None:
        params, completed = resume_state(record, bench.bench_id)
    if not nominal and calibration is None and state.get("calibration") is None:
        raise InputError(
            f"bench {bench.bench_id} has no calibration (bench state {state.path})",
            hint="run `labctl calibrate` first, or pass --nominal to sweep the "
                 "uncalibrated Eq. 27 path knowingly")
    current = None if nominal else (state.get("calibration") if calibration is None
                                    else None)
    if record is None:
        st = bench.config.stator
        res_entry = state.get("resonance") or {}
        freq = float((current or {}).get("freq_hz") or res_entry.get("operating_hz")
                     or st["nominal_freq_Hz"])
        params = replace(params, k=int(st["k"]), freq_hz=freq)
    return params, completed


@dataclass
class FrictionSweep:
    """A sweep's points, their fits, and the control path swept."""

    data: dict[str, Any]      # the points (u, speed, spread, steady, swr_inv, ...)
    fit: FrictionResult
    source: str               # the calibration swept (or NOMINAL_SOURCE)
    params: SweepParams
    mass_kg: float

    @property
    def speed_model(self) -> np.ndarray:
        """Steady speed of the Eq. 29 fit at each point's film torque, rad/s (NaN without)."""
        res, lev = self.fit, self.fit.levitation
        if res.physical is not None and lev is not None:
            return np.asarray(res.physical.speed(lev.torque_nm))
        return np.full(self.data["u"].size, np.nan)

    def summary(self, run_file: str, figures: list[str]) -> dict[str, Any]:
        """The run's results (JSON-able), with its file and figures."""
        data = self.data
        return {**self.fit.summary(), "points": int(data["u"].size),
                "resumed_points": int(np.sum(data["resumed"])),
                "not_steady": int(np.sum(~data["steady"])), "calibration": self.source,
                "freq_hz": self.params.freq_hz, "rotor_mass_kg": self.mass_kg,
                "run_file": run_file, "figures": figures}

    def entry(self) -> dict[str, Any] | None:
        """The bench state's ``friction`` entry, or None if the physical fit failed."""
        return self.fit.entry(rotor_mass_kg=self.mass_kg, freq_hz=self.params.freq_hz,
                              calibration=self.source)


def _load_path(bench: Bench, run: RunSink, state: BenchState, nominal: bool,
               calibration: Any) -> tuple[str, dict[str, Any]]:
    """Load the control path to sweep; returns its source and the calibration entry ({}:
    Eq. 27)."""
    if nominal:
        bench.fpga.load_calibration({"line": {"s2": EQ27.s2, "c2": EQ27.c2, "s3": EQ27.s3,
                                              "c3": EQ27.c3}}, source=NOMINAL_SOURCE)
        return NOMINAL_SOURCE, {}
    cal = run.use("calibration", state, calibration, required=True)
    source = str(cal.get("source"))
    bench.fpga.load_calibration(cal, source=source)
    return source, cal


def measure_friction(bench: Bench, run: RunSink, state: BenchState, params: SweepParams,
                     completed: dict[str, Any] | None = None, *, nominal: bool = False,
                     calibration: Any = None, film: FilmModel | None = None,
                     mass_kg: float, progress: Callable[[str], None] | None = None,
                     ) -> FrictionSweep:
    """Sweep the control path over the u grid and fit the dead zone and Eq. 29.

    Parameters
    ----------
    bench, run, state
        The open bench, its run, its bench state.
    params, completed
        From :func:`prepare_sweep`.
    nominal, calibration
        Sweep the Eq. 27 path / this calibration run's path instead of the bench state's.
    film : callable, optional
        ``film(af_m, ab_m, gap_m) -> (lift_N, torque_Nm)`` at the drive frequency: with it
        the physical (N m) Eq. 29 fit.
    mass_kg : float
        Rotor mass, kg (the levitation equilibrium).
    progress : callable, optional
        Called with a message after every point.
    """
    source, cal = _load_path(bench, run, state, nominal, calibration)
    data = sweep(bench, run, params, progress=progress, completed=completed or None,
                 calibration=cal)
    fit = fit_sweep(data, params.stop_speed_rad_s, film=film, mass_kg=mass_kg)
    return FrictionSweep(data, fit, source, params, mass_kg)
