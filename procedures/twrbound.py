"""An upper (and lower) bound of the *true* TWR from what three sensors measured.

Three sensors cannot see two errors of the measured wave amplitudes (docs/calibration.md,
"Accuracy"): their own gain mismatch and the k-1 doublet's quasi-static response, which
aliases onto the working wave. Both map the true waves (wanted w, unwanted u) onto the seen
ones by a 2 x 2 matrix with equal diagonal elements; normalised by the diagonal, the true
waves are

    true = N_c N_g seen,   N = [[1, x], [y, 1]],

where for the gains ``|x_g|, |y_g| <= beta`` (beta = ``|sum_r eps_r e^{-2ik theta_r}| /
sum_r g_r``, eps_r the relative gain errors) and for the contamination ``|x_c|, |y_c| <=
o_c = t |dG| / (|G_1 G_2| - t |G|)`` (t the stated largest k-1 response relative to the
doublet's resonant gain, G_j its modes' responses at the drive frequency in units of that
gain, G and dG their mean and half-difference). The k+1 doublet aliases onto the uniform mode,
which the conversion separates, and costs nothing. On top of them is the capture's white
noise, estimated from the scatter of its own windows (:func:`procedures.capture
.capture_current`).

Statistics: the gain errors are independent per sensor with the stated rms ``e`` (each
eps_r ~ N(0, e^2)), so ``y_g A`` is a complex Gaussian of variance ``v_g |A|^2``; the noise
of the unwanted amplitude is a complex Gaussian whose variance is estimated with ``dof``
degrees of freedom (an F quantile). The two are combined in one radius R, at a tail of
``0.8 alpha``; the noise of the wanted amplitude and the cross terms take ``0.1 alpha`` each,
so the bound holds at the confidence ``1 - alpha`` (union bound). The contamination is a worst
case over every phase of a response up to t.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

#: names of the sources, in the order :meth:`TwrBound.terms` gives them
SOURCES = ("noise", "sensor gains", "k-1 contamination")


@dataclass(frozen=True)
class Tolerances:
    """Stated specifications of what the sensors cannot see (bench file, rms, 1).

    Attributes
    ----------
    gain : float
        rms relative gain error of each sensor (``[sensors] gain_tolerance``).
    contamination : float
        Largest k-1 response relative to the working doublet's resonant gain
        (``[stator] contamination_tolerance``).
    confidence : float
        Confidence of the bound (1), e.g. 0.99.
    """

    gain: float = 0.01
    contamination: float = 0.01
    confidence: float = 0.99


def tail_radius2(alpha: float, dof: int) -> float:
    """Quantile q with ``P(|n|^2 > q s^2) = alpha`` for a circular complex Gaussian n.

    ``s^2`` is its variance ``E|n|^2``, estimated with ``dof`` real degrees of freedom
    (``|n|^2 / s^2`` is F(2, dof)); ``dof = 0`` means the variance is known (exponential).
    """
    if dof <= 0:
        return math.log(1.0 / alpha)
    return 0.5 * dof * (alpha ** (-2.0 / dof) - 1.0)


def gain_variance(tol: float, k: int, n: int = 3) -> float:
    """Variance of the gain bias ``beta`` (as a complex Gaussian, circular bound) for
    independent relative gain errors of rms ``tol`` on ``n`` equally spaced sensors.

    ``sum eps_r e^{-2ik theta_r}`` has the covariance ``tol^2 [[sum cos^2, sum cos sin], [.,
    sum sin^2]]`` of its (real, imaginary) parts; twice the larger eigenvalue bounds the
    variance of a circular equivalent (exact for k = 11, n = 3: ``3 tol^2``). Divided by the
    sum of the gains, taken at ``n (1 - 3 tol / sqrt n)`` (its 3-sigma low side).
    """
    th = 2.0 * math.pi * np.arange(n) / n
    a = 2.0 * k * th
    cov = np.array([[np.sum(np.cos(a) ** 2), np.sum(np.cos(a) * np.sin(a))],
                    [np.sum(np.cos(a) * np.sin(a)), np.sum(np.sin(a) ** 2)]])
    lam = float(np.max(np.linalg.eigvalsh(cov)))
    total = n * max(1.0 - 3.0 * tol / math.sqrt(n), 1e-3)
    return 2.0 * lam * tol * tol / (total * total)


def doublet_responses(freq_hz: float, doublet: Any) -> list[complex]:
    """Each doublet mode's response at ``freq_hz`` in units of its magnitude at resonance
    (|h| = 1 there): ``(w_j^2 / Q_j) / (w_j^2 - w^2 + i w_j w / Q_j)``; ``doublet`` is
    ``((f1, Q1), (f2, Q2))``, Hz."""
    w = 2.0 * math.pi * freq_hz
    out = []
    for f, q in doublet:
        wj = 2.0 * math.pi * f
        out.append((wj * wj / q) / (wj * wj - w * w + 1j * wj * w / q))
    return out


def contamination_coupling(tol: float, freq_hz: float,
                           doublet: tuple[tuple[float, float], tuple[float, float]] | None
                           ) -> float:
    """Worst-case off-diagonal coupling ``o_c`` of a k-1 response up to ``tol``.

    Parameters
    ----------
    tol : float
        Largest k-1 response relative to the doublet's resonant gain (1).
    freq_hz : float
        Drive frequency, Hz.
    doublet : ((f1, Q1), (f2, Q2)) or None
        The working doublet's modal frequencies (Hz) and Q factors (``labctl resonance``).

    Returns
    -------
    float
        ``tol |dG| / (|G_1 G_2| - tol |G|)`` (1); 0 when ``tol`` is 0; inf when the doublet
        is unknown (then no bound can be given) or the response cancels the doublet's.
    """
    if tol == 0.0:
        return 0.0
    if doublet is None:
        return math.inf
    h = doublet_responses(freq_hz, doublet)
    g, dg = 0.5 * (h[0] + h[1]), 0.5 * (h[0] - h[1])
    den = abs(h[0] * h[1]) - tol * abs(g)
    return tol * abs(dg) / den if den > 0 else math.inf


@dataclass(frozen=True)
class TwrBound:
    """Bounds of the true TWR of one capture, with the size of each source (1).

    ``upper``/``lower`` bound ``min/max`` of the true ``|A_f|, |A_b|``; ``noise``,
    ``gain``, ``contamination`` are each source's contribution relative to the wanted wave.
    """

    estimate: float
    upper: float
    lower: float
    noise: float
    gain: float
    contamination: float

    def terms(self) -> tuple[float, float, float]:
        return self.noise, self.gain, self.contamination

    @property
    def dominant(self) -> str:
        """The source that contributes most to the bound."""
        return SOURCES[int(np.argmax(self.terms()))]


def twr_bound(a_f: complex, a_b: complex, sigma: float, dof: int, tol: Tolerances, k: int,
              o_c: float, n: int = 3) -> TwrBound:
    """Bounds of the true TWR at a capture that saw ``a_f``, ``a_b`` (m).

    Parameters
    ----------
    a_f, a_b : complex
        The capture's wave amplitudes, m.
    sigma : float
        Complex standard deviation of either amplitude, m (the capture's window scatter);
        NaN counts as 0 only with ``dof`` 0, and should not occur.
    dof : int
        Real degrees of freedom behind ``sigma`` (0: known).
    tol : Tolerances
        The stated specifications and the confidence.
    k : int
        Working wavenumber.
    o_c : float
        Contamination coupling (:func:`contamination_coupling`).
    """
    big, small = max(abs(a_f), abs(a_b)), min(abs(a_f), abs(a_b))
    est = small / big if big > 0 else math.nan
    alpha = 1.0 - tol.confidence
    s2 = sigma * sigma if math.isfinite(sigma) else 0.0
    vg = gain_variance(tol.gain, k, n)
    # one radius for the unwanted amplitude's noise and the gain bias (0.8 alpha) ...
    R = math.sqrt(tail_radius2(0.8 * alpha, dof) * s2 + tail_radius2(0.8 * alpha, 0) * vg
                  * big * big)
    # ... and, for the second-order terms, the noise of either amplitude and the gain bias
    # alone (0.1 alpha each)
    rho = math.sqrt(tail_radius2(0.05 * alpha, dof) * s2)
    b_hi = math.sqrt(tail_radius2(0.1 * alpha, 0) * vg)
    num = small + R + b_hi * rho + o_c * (big + rho) + o_c * b_hi * (small + rho)
    den = (big - rho) * (1.0 - o_c * b_hi) - (b_hi + o_c) * (small + rho)
    ratio_hi = num / den if den > 0 and math.isfinite(num) else math.inf
    num_l = small - R - b_hi * rho - o_c * (big + rho) - o_c * b_hi * (small + rho)
    den_l = (big + rho) * (1.0 + o_c * b_hi) + (b_hi + o_c) * (small + rho)
    ratio_lo = max(num_l, 0.0) / den_l if math.isfinite(den_l) else 0.0
    # TWR = min(q, 1/q) for the true ratio q in [ratio_lo, ratio_hi]
    upper = 1.0 if ratio_hi >= 1.0 >= ratio_lo else ratio_hi if ratio_hi < 1.0 else 1 / ratio_lo
    lower = min(ratio_lo, 1.0 / ratio_hi) if ratio_hi > 0 else 0.0
    scale = big if big > 0 else math.nan
    noise = math.sqrt(tail_radius2(0.8 * alpha, dof) * s2) / scale
    gain = math.sqrt(tail_radius2(0.8 * alpha, 0) * vg)
    return TwrBound(est, float(min(upper, 1.0)), float(max(lower, 0.0)), noise, gain,
                    o_c if math.isfinite(o_c) else math.inf)
