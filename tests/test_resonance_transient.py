"""The doublet fit's transient model (procedures.doublet.Windows) on synthetic captures.

Each capture starts right after a frequency step from whatever state the ring was in; its
windows follow the modes' envelope relaxation exactly as docs/waves.md's slow-phasor model
(and the emulator) has it. The fit must see through that transient to the planted poles,
where a fit that takes each capture's last window as settled is pulled off.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from labctl.core.errors import InputError
from procedures.doublet import Windows, fit_doublet

F1, F2, ZETA = 28025.0, 28045.0, 1 / 1400   # Q 700: time constant 7.95 ms
ALPHA = 0.4                                   # orientation of mode 1 in the (C, S) plane
WINDOW_S = 64 / 28035.0                       # 64 drive periods


def _lam(fm: float, zm: float, w: np.ndarray) -> np.ndarray:
    wm = 2 * np.pi * fm
    return (wm**2 - w**2 + 2j * zm * wm * w) / (2j * w + 2 * zm * wm)


def _steady(fm: float, zm: float, w: np.ndarray) -> np.ndarray:
    wm = 2 * np.pi * fm
    return wm**2 / (wm**2 - w**2 + 2j * zm * wm * w)


def synth_sweep(freqs: np.ndarray, n_windows: int, noise: float, rng: np.random.Generator,
                zetas: tuple[float, float] = (ZETA, ZETA)) -> Windows:
    """Two patterns swept upward, back to back: each capture's windows from the envelope
    its previous capture ended in (the first from rest), window means exact."""
    w = 2 * np.pi * freqs
    shapes = (np.array([math.cos(ALPHA), math.sin(ALPHA)]),
              np.array([-math.sin(ALPHA), math.cos(ALPHA)]))
    patterns = (np.array([1.0, 0.0]), np.array([-0.5, 0.87]))
    values = np.zeros((freqs.size, n_windows, 4), complex)
    for r, q in enumerate(patterns):
        for fm, zm, v in zip((F1, F2), zetas, shapes, strict=True):
            lam, ss = _lam(fm, zm, w), _steady(fm, zm, w) * (v @ q)
            x = 0j                                        # the ring at rest before the sweep
            for i in range(freqs.size):
                t = WINDOW_S * np.arange(n_windows + 1)
                # window means of ss + (x - ss) e^{-lam t}
                decay = (np.exp(-lam[i] * t[:-1]) - np.exp(-lam[i] * t[1:])) / (lam[i] * WINDOW_S)
                mean = ss[i] + (x - ss[i]) * decay
                values[i, :, 2 * r:2 * r + 2] += np.outer(mean, v)
                x = ss[i] + (x - ss[i]) * np.exp(-lam[i] * t[-1])
    scale = np.abs(values).max()
    values += noise * scale * (rng.normal(size=values.shape) + 1j * rng.normal(size=values.shape))
    return Windows(values=values, mask=np.ones(values.shape[:2], bool),
                   window_s=np.full(freqs.size, WINDOW_S))


def test_the_transient_model_recovers_the_poles_a_settled_fit_misses() -> None:
    # 2 time constants of settle per capture (7 windows, then the kept one): e^-2 of each
    # step's transient is left in the last window
    freqs = np.linspace(27970.0, 28100.0, 15)
    win = synth_sweep(freqs, 8, 0.0, np.random.default_rng(0))
    last = win.values[:, -1, :]
    fit = fit_doublet(freqs, last, win)
    assert fit.freqs_hz == pytest.approx((F1, F2), abs=1e-4)
    assert fit.zetas == pytest.approx((ZETA, ZETA), rel=1e-5)
    assert abs(math.remainder(fit.orientation_rad[0] - ALPHA, math.pi)) < 1e-4
    assert fit.residual_rel < 1e-6
    # the same captures taken as settled: both modes dragged along the sweep (measured
    # 2.0 and 4.0 Hz), the 0.5 Hz of issue 18 missed
    plain = fit_doublet(freqs, last)
    assert max(abs(plain.freqs_hz[0] - F1), abs(plain.freqs_hz[1] - F2)) > 1.0


def test_noisy_windows_give_honest_errors() -> None:
    # 10 noisy sweeps: the errors in units of the quoted standard errors stay within 4,
    # and are not all tiny (the quoted errors are not inflated either)
    freqs = np.linspace(27970.0, 28100.0, 15)
    z = []
    for seed in range(10):
        win = synth_sweep(freqs, 8, 1e-3, np.random.default_rng(50 + seed))
        fit = fit_doublet(freqs, win.values[:, -1, :], win)
        z += [(fit.freqs_hz[0] - F1) / fit.freqs_sigma_hz[0],
              (fit.freqs_hz[1] - F2) / fit.freqs_sigma_hz[1],
              (fit.split_hz - (F2 - F1)) / fit.split_sigma_hz]
    assert max(abs(v) for v in z) < 4.0, z
    assert 0.4 < float(np.std(z)) < 1.8, z


def test_unequal_damping_and_a_start_from_an_earlier_fit() -> None:
    freqs = np.linspace(27970.0, 28100.0, 15)
    win = synth_sweep(freqs, 6, 0.0, np.random.default_rng(1), zetas=(ZETA, 1.5 * ZETA))
    first = fit_doublet(freqs, win.values[:, -1, :], win)
    again = fit_doublet(freqs, win.values[:, -1, :], win, start=first)
    for fit in (first, again):
        assert fit.freqs_hz == pytest.approx((F1, F2), abs=1e-4)
        assert fit.zetas == pytest.approx((ZETA, 1.5 * ZETA), rel=1e-4)


def test_padded_captures_are_masked_out() -> None:
    # captures of 8 windows padded to 12 with junk: the mask keeps the junk out
    freqs = np.linspace(27970.0, 28100.0, 15)
    win = synth_sweep(freqs, 8, 0.0, np.random.default_rng(2))
    junk = np.full((freqs.size, 4, 4), 1e3 + 1e3j)
    padded = Windows(values=np.concatenate([win.values, junk], axis=1),
                     mask=np.concatenate([win.mask, np.zeros((freqs.size, 4), bool)], axis=1),
                     window_s=win.window_s)
    fit = fit_doublet(freqs, win.values[:, -1, :], padded)
    assert fit.freqs_hz == pytest.approx((F1, F2), abs=1e-4)


@pytest.mark.parametrize(("values", "mask", "window_s", "match"), [
    (np.zeros((15, 3, 4)), np.ones((15, 3), bool), np.ones(15), "at least 4 windows"),
    (np.zeros((15, 6, 4)), np.ones((15, 5), bool), np.ones(15), "do not match"),
    (np.zeros((15, 6, 4)), np.ones((15, 6), bool), np.ones(14), "do not match"),
    (np.zeros((15, 6)), np.ones((15, 6), bool), np.ones(15), "do not match"),
])
def test_windows_refuses_what_does_not_fit_together(values, mask, window_s, match) -> None:
    with pytest.raises(InputError, match=match):
        Windows(values=values, mask=mask, window_s=window_s)
