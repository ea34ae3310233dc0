"""Getting an open bench ready for a closed position loop on the FPGA."""

from __future__ import annotations

from typing import TYPE_CHECKING

from labctl.core.errors import InputError
from procedures.capture import energise

if TYPE_CHECKING:  # pragma: no cover
    from drivers import Bench
    from labctl.core.benchstate import BenchState


def energise_calibrated(bench: Bench, state: BenchState) -> None:
    """Energise for a closed loop: at the calibration's frequency, on its control path.

    Parameters
    ----------
    bench : Bench
        The open bench; its calibration (control path) must be loaded.
    state : BenchState
        The bench's state: the drive frequency is its calibration's ``freq_hz`` (Hz), else
        the bench file's nominal frequency.

    Raises
    ------
    InputError
        If the bench has no calibration loaded (the loop drives u through the calibrated
        control path).
    """
    if bench.fpga.path is None:
        raise InputError("no calibration loaded on this bench: the loop drives u through the "
                         "calibrated control path", hint="run `labctl calibrate` first")
    cal = state.get("calibration") or {}
    bench.fpga.frequency_hz = float(cal.get("freq_hz") or
                                    bench.config.stator["nominal_freq_Hz"])
    energise(bench)
