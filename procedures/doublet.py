"""The ring's mode doublet from frequency responses: modal frequencies, damping, split, orientation.

Near the working mode the ring's physical modal response (C, S) to a drive pattern r is a sum
of two resonances with common poles (the cosine-like and sine-like modes of the doublet, split
and rotated by the actuators' and ring's imperfections):

    y_r(w) = sum_m R_{m,r} / (w_m^2 - w^2 + 2 i zeta_m w_m w) + c_r

with complex residue vectors R_{m,r} in C^2 and a constant c_r (far-off modes). Given the
poles (w_m, zeta_m) the residues are linear, so the fit is variable projection: scipy's
``least_squares`` over the four pole parameters, residues by linear least squares inside.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from labctl.core.errors import CriterionNotMet, InputError


@dataclass(frozen=True)
class DoubletFit:
    """Modal parameters of the doublet (SI: Hz, rad), with standard errors.

    ``freqs_hz`` sorted ascending; ``orientation_rad[m]`` is the angle of mode m's shape in
    the (C, S) plane (the nodal pattern is turned by ``orientation / k`` on the ring).
    """

    freqs_hz: tuple[float, float]
    zetas: tuple[float, float]
    freqs_sigma_hz: tuple[float, float]
    zetas_sigma: tuple[float, float]
    orientation_rad: tuple[float, float]
    residual_rel: float
    coefficients: np.ndarray | None = None  # (3, P): the two modes' residues, then a constant
    #: correlation of the two modal frequency estimates (for the split's and the operating
    #: frequency's uncertainty)
    freqs_corr: float = 0.0

    def predict(self, freqs_hz: np.ndarray) -> np.ndarray:
        """The fitted response at ``freqs_hz`` (N, P), for plots and residual checks."""
        if self.coefficients is None:
            raise ValueError("this fit carries no coefficients")
        w = 2 * np.pi * np.asarray(freqs_hz, float)
        p = np.array([2 * np.pi * self.freqs_hz[0], self.zetas[0],
                      2 * np.pi * self.freqs_hz[1], self.zetas[1]])
        return _basis(w, p) @ self.coefficients

    @property
    def q_factors(self) -> tuple[float, float]:
        return (1 / (2 * self.zetas[0]), 1 / (2 * self.zetas[1]))

    @property
    def split_hz(self) -> float:
        return self.freqs_hz[1] - self.freqs_hz[0]

    @property
    def split_sigma_hz(self) -> float:
        """Standard error of :attr:`split_hz` (the two estimates' correlation included)."""
        s0, s1 = self.freqs_sigma_hz
        return math.sqrt(max(s0 * s0 + s1 * s1 - 2.0 * self.freqs_corr * s0 * s1, 0.0))

    @property
    def operating_sigma_hz(self) -> float:
        """Standard error of :attr:`operating_hz`."""
        s0, s1 = self.freqs_sigma_hz
        return 0.5 * math.sqrt(max(s0 * s0 + s1 * s1 + 2.0 * self.freqs_corr * s0 * s1, 0.0))

    @property
    def q_factors_sigma(self) -> tuple[float, float]:
        """Standard errors of :attr:`q_factors` (Q = 1/(2 zeta): dQ = dzeta / (2 zeta^2))."""
        return (self.zetas_sigma[0] / (2 * self.zetas[0] ** 2),
                self.zetas_sigma[1] / (2 * self.zetas[1] ** 2))

    @property
    def operating_hz(self) -> float:
        """Recommended drive frequency: midway between the two modes.

        There the two modes respond with equal magnitude (for equal damping), so neither
        direction of travelling wave is favoured; the calibration absorbs the remaining phase
        difference between them.
        """
        return 0.5 * (self.freqs_hz[0] + self.freqs_hz[1])

    @property
    def time_constant_s(self) -> float:
        """The slower modal envelope time constant 1/(zeta w), s."""
        return max(1 / (z * 2 * math.pi * f) for f, z in zip(self.freqs_hz, self.zetas,
                                                               strict=True))


def _basis(w: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Columns 1/(w_m^2 - w^2 + 2 i zeta_m w_m w) for both modes, and a constant."""
    w1, z1, w2, z2 = p
    cols = [1.0 / (wm**2 - w**2 + 2j * zm * wm * w) for wm, zm in ((w1, z1), (w2, z2))]
    cols = [c * wm**2 for c, wm in zip(cols, (w1, w2), strict=True)]  # O(1) scaling
    cols.append(np.ones_like(w, dtype=complex))
    return np.column_stack(cols)


def _solve_residues(w: np.ndarray, Y: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    B = _basis(w, p)
    coef, *_ = np.linalg.lstsq(B, Y, rcond=None)
    return coef, Y - B @ coef


def _initial_poles(f: np.ndarray, Y: np.ndarray) -> list[np.ndarray]:
    """A few starting points: the largest peak(s) of the response power and a split guess."""
    power = np.sum(np.abs(Y) ** 2, axis=1)
    i = int(np.argmax(power))
    half = power >= power[i] / 2
    idx = np.flatnonzero(half)
    width = max(f[idx[-1]] - f[idx[0]], f[1] - f[0]) if idx.size else (f[-1] - f[0]) / 20
    zeta0 = max(width / (2 * f[i]), 1e-5)
    starts = []
    for split in (0.5 * width, 1.0 * width, 2.0 * width, 0.2 * width):
        starts.append(np.array([f[i] - split / 2, zeta0, f[i] + split / 2, zeta0]))
    # a second separate peak, if the power has one
    peaks = [j for j in range(1, len(f) - 1) if power[j] > power[j - 1] and
             power[j] >= power[j + 1] and power[j] > 0.05 * power[i] and j != i]
    for j in peaks[:2]:
        starts.append(np.array([min(f[i], f[j]), zeta0, max(f[i], f[j]), zeta0]))
    return starts


def fit_doublet(freqs_hz: np.ndarray, responses: np.ndarray) -> DoubletFit:
    """Fit the doublet to measured responses.

    Parameters
    ----------
    freqs_hz : array (N,)
        Drive frequencies, Hz.
    responses : array (N, P) of complex
        Response components at each frequency: for each drive pattern its physical (C, S)
        (P = 2 x number of patterns), m per unit drive. Two patterns that excite both modes
        (e.g. actuator 1 alone and actuator 2 alone) suffice.

    Returns
    -------
    DoubletFit

    Raises
    ------
    InputError
        Too few frequencies for 4 pole parameters and the residues.
    CriterionNotMet
        No fit explains the data (relative residual above 20 %).
    """
    from scipy.optimize import least_squares

    f = np.asarray(freqs_hz, float)
    Y = np.asarray(responses, complex)
    if Y.ndim != 2 or Y.shape[0] != f.size:
        raise InputError(f"responses must be (len(freqs), P), got {Y.shape} for {f.size} freqs")
    if f.size < 8:
        raise InputError(f"need at least 8 frequencies to fit a doublet, got {f.size}")
    order = np.argsort(f)
    f, Y = f[order], Y[order]
    w = 2 * np.pi * f
    scale = float(np.sqrt(np.mean(np.abs(Y) ** 2)))
    Yn = Y / scale

    def resid(q: np.ndarray) -> np.ndarray:
        p = np.array([2 * np.pi * q[0], q[1], 2 * np.pi * q[2], q[3]])
        _, r = _solve_residues(w, Yn, p)
        return np.concatenate([r.real.ravel(), r.imag.ravel()])

    lo = [f[0] - (f[-1] - f[0]), 1e-6, f[0] - (f[-1] - f[0]), 1e-6]
    hi = [f[-1] + (f[-1] - f[0]), 0.2, f[-1] + (f[-1] - f[0]), 0.2]
    best = None
    for q0 in _initial_poles(f, Yn):
        q0 = np.clip(q0, np.array(lo) * 1.0000001, np.array(hi) * 0.9999999)
        sol = least_squares(resid, q0, bounds=(lo, hi), x_scale=[f[-1] - f[0], 1e-4] * 2,
                            method="trf")
        if best is None or sol.cost < best.cost:
            best = sol
    assert best is not None
    q = best.x
    r = best.fun
    dof = max(r.size - 4 - 2 * 3 * Y.shape[1], 1)
    s2 = float(r @ r) / dof
    J = best.jac
    try:
        cov = np.linalg.inv(J.T @ J) * s2
        sig = np.sqrt(np.clip(np.diag(cov), 0, None))
        corr = float(cov[0, 2] / (sig[0] * sig[2])) if sig[0] > 0 and sig[2] > 0 else 0.0
    except np.linalg.LinAlgError:
        sig = np.full(4, np.nan)
        corr = 0.0
    rel = float(np.sqrt(np.sum(r**2) / np.sum(np.abs(Yn) ** 2)))
    if rel > 0.2:
        raise CriterionNotMet(f"the doublet model does not explain the measured response "
                              f"(relative residual {rel:.0%})",
                              hint="widen the frequency band around the resonance, or check "
                              "that the ring responds (amplifiers on, sensors connected)")
    p = np.array([2 * np.pi * q[0], q[1], 2 * np.pi * q[2], q[3]])
    coef, _ = _solve_residues(w, Yn, p)
    orient = []
    for m in range(2):
        R = coef[m].reshape(-1, 2)  # per pattern: residue vector in (C, S)
        # mode shape direction: the dominant real direction of the residue vectors
        M = np.real(R.conj().T @ R)
        vals, vecs = np.linalg.eigh(M)
        v = vecs[:, int(np.argmax(vals))]
        orient.append(float(math.atan2(v[1], v[0]) % math.pi))
    modes = sorted([(q[0], q[1], sig[0], sig[1], orient[0], 0),
                    (q[2], q[3], sig[2], sig[3], orient[1], 1)])
    order_m = [modes[0][5], modes[1][5]]
    coefficients = np.vstack([coef[order_m[0]], coef[order_m[1]], coef[2]]) * scale
    return DoubletFit(freqs_hz=(modes[0][0], modes[1][0]), zetas=(modes[0][1], modes[1][1]),
                      freqs_sigma_hz=(modes[0][2], modes[1][2]),
                      zetas_sigma=(modes[0][3], modes[1][3]),
                      orientation_rad=(modes[0][4], modes[1][4]), residual_rel=rel,
                      coefficients=coefficients, freqs_corr=corr)

