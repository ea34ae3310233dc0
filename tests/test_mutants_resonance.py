"""Unit tests of the resonance search's pure parts (no bench), written for ``make mutate``.

The search itself (``find_resonance``, ``measure_response``) runs on the emulator in the CLI
tests; these pin its parameter ranges, the bench-state entry and the summary against
hand-computed values, fast enough to run once per mutant (docs/testing.md).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from labctl.core.errors import InputError
from procedures.doublet import DoubletFit
from procedures.resonance import ResonanceParams, ResonanceResult, settle_time, summary

# A doublet 20 Hz wide around 28 kHz; mode 1 is the slower one (zeta w smaller):
# zeta1 w1 = 1e-4 * 2 pi * 27990 = 17.587 /s, zeta2 w2 = 2e-4 * 2 pi * 28010 = 35.197 /s.
FREQS = (27990.0, 28010.0)
ZETAS = (1e-4, 2e-4)
TAU = 1.0 / (1e-4 * 2 * math.pi * 27990.0)  # 0.056860 s


def _result(captures: int = 114) -> ResonanceResult:
    fit = DoubletFit(freqs_hz=FREQS, zetas=ZETAS, freqs_sigma_hz=(0.01, 0.02),
                     zetas_sigma=(1e-6, 2e-6), orientation_rad=(0.3, 1.87), residual_rel=0.004)
    return ResonanceResult(fit=fit, freqs_hz=np.linspace(27500.0, 28500.0, 4),
                           responses=np.zeros((4, 4), complex), captures=captures)


def test_settle_time_is_five_time_constants_of_the_entry() -> None:
    assert settle_time({"time_constant_s": 0.03}) == pytest.approx(0.15)
    # the bench state is JSON/TOML: a number may come back as text
    assert settle_time({"time_constant_s": "0.03"}, default=9.0) == pytest.approx(0.15)


@pytest.mark.parametrize("entry", [
    None, {}, {"operating_hz": 28000.0}, {"time_constant_s": math.nan},
    {"time_constant_s": math.inf},
])
def test_settle_time_falls_back_without_a_usable_time_constant(
        entry: dict[str, Any] | None) -> None:
    assert settle_time(entry, default=0.7) == 0.7
    # the documented default: 2.2 time constants of a Q ~ 4000 ring at 28 kHz
    assert settle_time(entry) == pytest.approx(0.1)


def test_validate_accepts_the_edges_of_every_range() -> None:
    ResonanceParams(drive=0.5, span_hz=27999.0, coarse_points=8, fine_points=8).validate(0.5)
    ResonanceParams(drive=1e-6, span_hz=1e-3).validate(1.0)


@pytest.mark.parametrize("kw", [
    {"drive": 0.0}, {"drive": -0.1}, {"drive": 0.5000001},
    {"span_hz": 0.0}, {"span_hz": -10.0}, {"span_hz": 28000.0}, {"span_hz": 30000.0},
    {"coarse_points": 7}, {"fine_points": 7},
])
def test_validate_rejects_outside_each_range(kw: dict[str, float]) -> None:
    with pytest.raises(InputError):
        ResonanceParams(**kw).validate(0.5)  # type: ignore[arg-type]


def test_entry_holds_what_calibrate_reads() -> None:
    e = _result().entry()
    assert set(e) == {"operating_hz", "modal_freqs_hz", "q_factors", "split_hz",
                      "time_constant_s", "orientation_rad"}
    assert e["operating_hz"] == pytest.approx(28000.0)
    assert e["modal_freqs_hz"] == [27990.0, 28010.0]
    assert e["q_factors"] == pytest.approx([5000.0, 2500.0])  # Q = 1 / (2 zeta)
    assert e["split_hz"] == pytest.approx(20.0)
    assert e["time_constant_s"] == pytest.approx(TAU)
    # lists, not tuples: the entry is written to the bench state as TOML/JSON arrays
    assert isinstance(e["modal_freqs_hz"], list) and isinstance(e["q_factors"], list)
    # what calibrate's settle time makes of it
    assert settle_time(e) == pytest.approx(5 * TAU)


def test_summary_reports_every_figure_of_the_fit() -> None:
    s = summary(_result(captures=114))
    expected = {
        "operating_hz": 28000.0, "modal_freqs_hz": [27990.0, 28010.0],
        "modal_freqs_sigma_hz": [0.01, 0.02], "q_factors": [5000.0, 2500.0],
        "damping_ratios": [1e-4, 2e-4], "split_hz": 20.0, "orientation_rad": [0.3, 1.87],
        "time_constant_s": TAU, "fit_residual_rel": 0.004, "captures": 114,
        "settle_s_recommended": 5 * TAU,
        # uncorrelated estimates: the split's error sqrt(0.01^2 + 0.02^2), the mean's half
        # that; dQ = dzeta / (2 zeta^2) = 1e-6 / 2e-8 and 2e-6 / 8e-8
        "split_sigma_hz": math.sqrt(5e-4), "operating_sigma_hz": 0.5 * math.sqrt(5e-4),
        "q_factors_sigma": [50.0, 25.0],
    }
    assert set(s) == set(expected)
    for key, value in expected.items():
        assert s[key] == pytest.approx(value), key
        assert isinstance(s[key], list) == isinstance(value, list), key
