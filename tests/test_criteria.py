"""Each pass/fail criterion tested with inputs that miss it (and with inputs at its edge),
so that a loosened or skipped criterion fails a test: the tune verification's targets, the
transfer-function fit's misfit limits, the doublet fit's residual limit. (The step test's and
move's verdicts: tests/test_steptest.py and tests/test_move.py.)"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from labctl.core.errors import CriterionNotMet
from procedures.doublet import fit_doublet
from procedures.identify import MAX_RMS_DB, MAX_RMS_DEG, PlantIdentification
from procedures.tune import TuneParams
from procedures.tuning import TuneResult


def _tune(overshoot: float, error: float, verified: bool = True):
    row = {"overshoot_pct": overshoot, "final_error_counts": error}
    fake = SimpleNamespace(verification=object() if verified else None,
                           comparison=lambda: [{}, row], params=TuneParams())
    return TuneResult.missed_targets(fake)          # type: ignore[arg-type]


@pytest.mark.parametrize("overshoot, error, missed", [
    (0.0, 0.0, False), (10.0, 2.0, False), (10.0, -1.0, False),
    (10.01, 0.0, True), (0.0, 3.0, True),
    (0.0, -2.0, True),          # a count of -2 may be a true -2.9 counts: beyond 2
])
def test_tune_verification_targets(overshoot: float, error: float, missed: bool) -> None:
    msg = _tune(overshoot, error)
    assert (msg is not None) is missed
    if missed:
        assert "misses a target" in msg and "the design is stored" in msg
    assert _tune(50.0, 100.0, verified=False) is None     # nothing measured: nothing judged


def _ident(fit) -> PlantIdentification:
    return PlantIdentification(result=SimpleNamespace(fit=fit),  # type: ignore[arg-type]
                               drive_hz=28035.0, calibration=None)


@pytest.mark.parametrize("db, deg, ok", [
    (0.5, 3.0, True), (MAX_RMS_DB, MAX_RMS_DEG, True),
    (MAX_RMS_DB * 1.01, 3.0, False), (0.5, MAX_RMS_DEG * 1.01, False),
])
def test_tf_misfit_limits(db: float, deg: float, ok: bool) -> None:
    msg = _ident(SimpleNamespace(rms_mag_db=db, rms_phase_rad=math.radians(deg))).misfit()
    assert (msg is None) is ok
    if not ok:
        assert "does not fit" in msg and "no plant stored" in msg
    assert "no model fitted" in _ident(None).misfit()


def test_doublet_fit_refuses_a_response_it_does_not_explain() -> None:
    f = np.linspace(27900.0, 28100.0, 60)
    w = 2 * np.pi * f
    modes = [(2 * np.pi * 28025.0, 1 / 1400), (2 * np.pi * 28045.0, 1 / 1400)]

    def resp(wi: np.ndarray) -> np.ndarray:
        cols = []
        for a, b in [(1.0, 0.3), (0.2, 1.0)]:
            h = [1.0 / (wm**2 - wi**2 + 2j * z * wm * wi) for wm, z in modes]
            cols += [a * h[0] * 1e9, b * h[1] * 1e9]
        return np.stack(cols, axis=1)

    good = fit_doublet(f, resp(w))                  # the model itself: explained
    assert abs(good.freqs_hz[0] - 28025.0) < 0.1 and abs(good.freqs_hz[1] - 28045.0) < 0.1
    rng = np.random.default_rng(3)
    noise = rng.normal(size=(f.size, 4)) + 1j * rng.normal(size=(f.size, 4))
    with pytest.raises(CriterionNotMet, match="does not explain"):
        fit_doublet(f, noise)
