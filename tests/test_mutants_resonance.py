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


def _fit(freqs: tuple[float, float], zetas: tuple[float, float]) -> DoubletFit:
    return DoubletFit(freqs_hz=freqs, zetas=zetas, freqs_sigma_hz=(0.01, 0.02),
                      zetas_sigma=(1e-6, 2e-6), orientation_rad=(0.3, 1.87), residual_rel=0.0)


def test_fine_band_spans_the_split_and_three_half_widths_each_side() -> None:
    from procedures.resonance import fine_band

    coarse = np.linspace(27500.0, 28500.0, 101)           # 10 Hz steps
    # the lower mode is the wider: zeta w of mode 0 (27990 * 3e-4 = 8.397 Hz) sets the band
    band = fine_band(_fit(FREQS, (3e-4, 1e-4)), coarse, 5, 1000.0)
    width = 20.0 + 6 * 27990.0 * 3e-4
    assert band == pytest.approx(np.linspace(28000.0 - width / 2, 28000.0 + width / 2, 5),
                                 rel=0, abs=1e-9)
    # the upper mode the wider
    band = fine_band(_fit(FREQS, (1e-4, 3e-4)), coarse, 3, 1000.0)
    width = 20.0 + 6 * 28010.0 * 3e-4
    assert band[-1] - band[0] == pytest.approx(width, abs=1e-9)
    # one mode (no split): 6 half-widths alone, but at least 4 coarse steps (40 Hz)
    narrow = fine_band(_fit((28000.0, 28000.0), (5e-4, 5e-4)), coarse, 3, 1000.0)
    assert narrow[-1] - narrow[0] == pytest.approx(6 * 28000.0 * 5e-4, abs=1e-9)
    floor = fine_band(_fit(FREQS, (1e-5, 1e-5)), coarse, 3, 1000.0)
    assert floor[-1] - floor[0] == pytest.approx(40.0, abs=1e-9)
    # and at most the coarse span
    capped = fine_band(_fit(FREQS, (1e-5, 1e-5)), coarse, 3, 30.0)
    assert capped[-1] - capped[0] == pytest.approx(30.0, abs=1e-9)
    assert capped[1] == pytest.approx(28000.0)


def test_join_pads_the_shorter_captures_and_masks_the_padding() -> None:
    from procedures.doublet import Windows
    from procedures.resonance import _join

    rng = np.random.default_rng(3)
    a = Windows(values=rng.normal(size=(2, 7, 4)) + 1j, mask=np.ones((2, 7), bool),
                window_s=np.full(2, 1e-3))
    b = Windows(values=rng.normal(size=(3, 5, 4)) + 2j, mask=np.ones((3, 5), bool),
                window_s=np.full(3, 2e-3))
    j = _join(a, b)
    assert j.values.shape == (5, 7, 4) and j.values.dtype == complex
    assert j.mask.dtype == bool and j.mask.shape == (5, 7)
    assert j.mask[:2].all() and j.mask[2:, :5].all() and not j.mask[2:, 5:].any()
    assert np.array_equal(j.values[:2], a.values) and np.array_equal(j.values[2:, :5], b.values)
    assert not j.values[2:, 5:].any()
    assert np.array_equal(j.window_s, [1e-3, 1e-3, 2e-3, 2e-3, 2e-3])


def test_a_windows_row_holds_its_waves() -> None:
    from labctl.core.waves import physical_modal_from_sensors, wave_amplitudes
    from procedures.resonance import _wave_capture

    x = np.array([1e-6 + 2e-7j, -3e-7 + 8e-7j, 4e-7 - 6e-7j])
    cap = _wave_capture(x, 11, 1.25)
    C, S, eta0 = physical_modal_from_sensors(x, 11)
    A_f, A_b = wave_amplitudes(C, S)
    assert (cap.C, cap.S, cap.eta0, cap.A_f, cap.A_b) == (C, S, eta0, A_f, A_b)
    assert all(isinstance(v, complex) for v in (cap.C, cap.S, cap.eta0, cap.A_f, cap.A_b))
    assert cap.t_s == 1.25 and np.array_equal(cap.x, x)
