"""Doublet fit on synthetic two-mode responses with known poles, orientation and noise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from labctl.core.errors import CriterionNotMet, InputError
from procedures.doublet import fit_doublet


def synth(f, f1, f2, z1, z2, alpha, noise, rng, patterns=((1.0, 0.0), (-0.5, 0.87))):
    w = 2 * np.pi * f
    v1 = np.array([math.cos(alpha), math.sin(alpha)])
    v2 = np.array([-math.sin(alpha), math.cos(alpha)])
    cols = []
    for q in patterns:
        q = np.asarray(q)
        y = np.zeros((f.size, 2), complex)
        for fm, zm, v in ((f1, z1, v1), (f2, z2, v2)):
            wm = 2 * np.pi * fm
            y += np.outer(wm**2 / (wm**2 - w**2 + 2j * zm * wm * w), v * (v @ q))
        cols.append(y)
    Y = np.hstack(cols)
    scale = np.abs(Y).max()
    return Y + noise * scale * (rng.normal(size=Y.shape) + 1j * rng.normal(size=Y.shape))


@pytest.mark.parametrize(("split", "alpha"), [(20.0, 0.3), (60.0, 1.1), (5.0, 0.0)])
def test_recovers_planted_doublet(split: float, alpha: float) -> None:
    rng = np.random.default_rng(7)
    f0, zeta = 28000.0, 1 / 1600  # Q = 800: linewidth 35 Hz
    f = np.linspace(f0 - 150, f0 + 150, 41)
    Y = synth(f, f0 - split / 2, f0 + split / 2, zeta, zeta * 1.2, alpha, 1e-3, rng)
    fit = fit_doublet(f, Y)
    assert fit.freqs_hz[0] == pytest.approx(f0 - split / 2, abs=0.5)
    assert fit.freqs_hz[1] == pytest.approx(f0 + split / 2, abs=0.5)
    assert fit.split_hz == pytest.approx(split, abs=1.0)
    assert fit.operating_hz == pytest.approx(f0, abs=0.5)
    assert sorted(fit.zetas) == pytest.approx(sorted([zeta, 1.2 * zeta]), rel=0.05)
    assert fit.residual_rel < 0.01
    # the quoted uncertainties are honest: errors within 5 sigma
    assert abs(fit.freqs_hz[0] - (f0 - split / 2)) < 5 * fit.freqs_sigma_hz[0] + 0.05
    if split >= 20:
        lower_mode_alpha = alpha % math.pi
        assert abs(math.remainder(fit.orientation_rad[0] - lower_mode_alpha, math.pi)) < 0.05


def test_refuses_too_few_points_and_nonsense() -> None:
    with pytest.raises(InputError):
        fit_doublet(np.arange(5.0), np.zeros((5, 4), complex))
    rng = np.random.default_rng(0)
    f = np.linspace(27000, 29000, 30)
    junk = rng.normal(size=(30, 4)) + 1j * rng.normal(size=(30, 4))
    with pytest.raises(CriterionNotMet):
        fit_doublet(f, junk)


def test_prediction_reproduces_the_data() -> None:
    rng = np.random.default_rng(3)
    f = np.linspace(27850, 28150, 41)
    Y = synth(f, 27990, 28010, 1 / 1600, 1 / 1500, 0.4, 0.0, rng)
    fit = fit_doublet(f, Y)
    assert np.max(np.abs(fit.predict(f) - Y)) < 1e-6 * np.max(np.abs(Y))


def test_split_operating_and_q_uncertainties_are_honest() -> None:
    # 30 noisy fits of one planted doublet: the errors, in units of each quoted standard
    # error, scatter with a standard deviation near 1 (measured 0.85-0.95) and none beyond 4
    f0, split, zeta = 28000.0, 20.0, 1 / 1600
    f = np.linspace(f0 - 150, f0 + 150, 41)
    z: dict[str, list[float]] = {"split": [], "operating": [], "q": []}
    for seed in range(30):
        Y = synth(f, f0 - split / 2, f0 + split / 2, zeta, 1.2 * zeta, 0.3, 1e-3,
                  np.random.default_rng(100 + seed))
        fit = fit_doublet(f, Y)
        z["split"].append((fit.split_hz - split) / fit.split_sigma_hz)
        z["operating"].append((fit.operating_hz - f0) / fit.operating_sigma_hz)
        z["q"].append((fit.q_factors[0] - 800.0) / fit.q_factors_sigma[0])
    for name, values in z.items():
        assert 0.6 <= float(np.std(values)) <= 1.5, (name, np.std(values))
        assert max(abs(v) for v in values) < 4.0, (name, values)


@pytest.mark.parametrize(("sigma", "unresolved"), [(0.05, False), (300.0, True)])
def test_resonance_prints_every_figure_with_its_error_and_flags_an_unresolved_split(
        capsys, sigma: float, unresolved: bool) -> None:
    from labctl.cli.commands.calibrate import _print_resonance
    from procedures.doublet import DoubletFit
    fit = DoubletFit(freqs_hz=(28033.9, 28034.0), zetas=(1 / 3000, 1 / 3000),
                     freqs_sigma_hz=(sigma, sigma), zetas_sigma=(1e-6, 1e-6),
                     orientation_rad=(0.0, 1.5), residual_rel=0.01)
    _print_resonance(fit, [])
    text = " ".join(capsys.readouterr().err.split())
    assert f"split 0.10 +- {math.sqrt(2) * sigma:.2f} Hz" in text
    assert f"operating frequency 28033.95 +- {sigma / math.sqrt(2):.2f} Hz" in text
    assert "Q 1500 +- 4, 1500 +- 4" in text        # dQ = dzeta / (2 zeta^2) = 4.5, to even
    assert ("not resolved" in text) is unresolved
