"""The ring's mode doublet from frequency responses: modal frequencies, damping, split, orientation.

Near the working mode the ring's physical modal response (C, S) to a drive pattern r is a sum
of two resonances with common poles (the cosine-like and sine-like modes of the doublet, split
and rotated by the actuators' and ring's imperfections):

    y_r(w) = sum_m R_{m,r} / (w_m^2 - w^2 + 2 i zeta_m w_m w) + c_r

with complex residue vectors R_{m,r} in C^2 and a constant c_r (far-off modes). Given the
poles (w_m, zeta_m) the residues are linear, so the fit is variable projection: scipy's
``least_squares`` over the four pole parameters, residues by linear least squares inside.

A stepped sweep need not wait for each step's transient to die out (:class:`Windows`). A
capture of W consecutive windows right after a step sees mode m's slow envelope X (x = Re(X
e^{iwt})) relax as ``X' = -lambda_m (X - X_ss)``, ``lambda_m = (w_m^2 - w^2 + 2 i zeta_m w_m
w)/(2 i w + 2 zeta_m w_m)`` (~ ``zeta_m w_m - i (w_m - w)``, the ring's own time constant
``1/(zeta_m w_m)``; x'' + 2 zeta_m w_m x' + w_m^2 x = F with X'' neglected). Window j's mean
is then ``y_ss + sum_m a_m K_m(j)``, ``K_m(j)`` the mean of ``e^{-lambda_m t}`` over the
window, with ``a_m`` whatever the envelope held when the capture started: a nuisance
(complex, per capture, per mode), so no assumption on the host's timing or on the previous
step is needed. Projecting each capture's windows off the two ``K_m`` leaves the steady
response ``y_ss`` (weighted by how much of the constant survives the projection: little
for a capture much shorter than the ring's time constant) and a residual that measures the
poles through the transient's shape as well.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from labctl.core.errors import CriterionNotMet, InputError

#: starting points iterated with the transient model (the best of the guesses by their cost)
WINDOW_STARTS = 2


@dataclass(frozen=True)
class Windows:
    """Every window of each capture of a stepped sweep (for the transient model).

    Attributes
    ----------
    values : array (N, W, P) of complex
        Window j of the captures at frequency i: the same components as ``responses``
        (per unit drive). Captures with fewer than W windows are padded (``mask``).
    mask : array (N, W) of bool
        Which windows were measured. Each capture's windows start with the capture, right
        after its frequency step (any time before is the nuisance state's), and follow one
        another without a gap.
    window_s : array (N,)
        Length of one window, s.
    """

    values: np.ndarray
    mask: np.ndarray
    window_s: np.ndarray

    def __post_init__(self) -> None:
        v, m = np.shape(self.values), np.shape(self.mask)
        if len(v) != 3 or v[:2] != m or np.shape(self.window_s) != v[:1]:
            raise InputError(f"Windows: values {v}, mask {m} and window_s "
                             f"{np.shape(self.window_s)} do not match (N, W, P), (N, W), (N,)")
        if np.any(np.sum(self.mask, axis=1) < 4):
            raise InputError("Windows: every capture needs at least 4 windows (two transient "
                             "terms and the steady response, and one to spare)")

    def take(self, order: np.ndarray) -> Windows:
        return Windows(np.asarray(self.values)[order], np.asarray(self.mask)[order],
                       np.asarray(self.window_s)[order])


def _steady(w: np.ndarray, p: np.ndarray, win: Windows, Y: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each capture's steady response free of both modes' transients, for poles ``p``.

    Returns ``(y_ss (N, P), weight (N,), rest (N, W, P))``: the steady estimate, the squared
    norm of the constant left by the projection (y_ss has the variance of one window over
    it), and what the transient terms leave unexplained.
    """
    mask = np.asarray(win.mask, float)
    n_w = mask.shape[1]
    T = np.asarray(win.window_s, float)[:, None]
    t0 = T * np.arange(n_w)[None, :]
    cols = []
    for wm, zm in ((p[0], p[1]), (p[2], p[3])):
        lam = ((wm**2 - w**2 + 2j * zm * wm * w) / (2j * w + 2 * zm * wm))[:, None]
        lt = lam * T
        cols.append(np.exp(-lam * t0) * (-np.expm1(-lt) / lt) * mask)
    q, _ = np.linalg.qr(np.stack(cols, axis=-1))               # (N, W, 2), per capture
    one = mask.astype(complex)
    u = one - np.einsum("nwk,nk->nw", q, np.einsum("nwk,nw->nk", q.conj(), one))
    Yp = Y - np.einsum("nwk,nkp->nwp", q, np.einsum("nwk,nwp->nkp", q.conj(), Y))
    weight = np.maximum(np.sum(np.abs(u) ** 2, axis=1), 1e-300)
    y_ss = np.einsum("nw,nwp->np", u.conj(), Yp) / weight[:, None]
    rest = Yp - u[:, :, None] * y_ss[:, None, :]
    return y_ss, weight, rest


def steady_responses(fit: DoubletFit, freqs_hz: np.ndarray, windows: Windows) -> np.ndarray:
    """What each capture of ``windows`` says the settled response is, at the poles of
    ``fit``: its windows with both modes' transients projected out (N, P), as the fit saw
    them. For figures and the run file: a capture's last window still holds what is left of
    its step's transient."""
    p = np.array([2 * np.pi * fit.freqs_hz[0], fit.zetas[0],
                  2 * np.pi * fit.freqs_hz[1], fit.zetas[1]])
    return _steady(2 * np.pi * np.asarray(freqs_hz, float), p, windows,
                   np.asarray(windows.values, complex))[0]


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


def fit_doublet(freqs_hz: np.ndarray, responses: np.ndarray, windows: Windows | None = None,
                start: DoubletFit | None = None) -> DoubletFit:
    """Fit the doublet to measured responses.

    Parameters
    ----------
    freqs_hz : array (N,)
        Drive frequencies, Hz.
    responses : array (N, P) of complex
        Response components at each frequency: for each drive pattern its physical (C, S)
        (P = 2 x number of patterns), m per unit drive. Two patterns that excite both modes
        (e.g. actuator 1 alone and actuator 2 alone) suffice. With ``windows``: what the
        plain model starts from (e.g. each capture's last window).
    windows : Windows, optional
        Every window of every capture: then each capture's transient is part of the model
        (module docstring) and needs no settling. Without it every response is taken as
        settled.
    start : DoubletFit, optional
        Start from these poles only (an earlier fit of the same doublet), instead of the
        several starting points guessed from the response's peaks.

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
    order = np.argsort(f, kind="stable")
    f, Y = f[order], Y[order]
    win = windows.take(order) if windows is not None else None
    w = 2 * np.pi * f
    scale = float(np.sqrt(np.mean(np.abs(Y) ** 2)))
    Yn = Y / scale
    Wn = np.asarray(win.values, complex) / scale if win is not None else None

    def fit_at(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(residues, residual vector, the data fitted, its weights) at poles ``p``."""
        if win is None or Wn is None:
            coef, r = _solve_residues(w, Yn, p)
            return coef, np.concatenate([r.real.ravel(), r.imag.ravel()]), Yn, np.ones(w.size)
        y_ss, weight, rest = _steady(w, p, win, Wn)
        sw = np.sqrt(weight)[:, None]
        B = _basis(w, p)
        coef, *_ = np.linalg.lstsq(B * sw, y_ss * sw, rcond=None)
        r2 = (y_ss - B @ coef) * sw
        return coef, np.concatenate([r2.real.ravel(), r2.imag.ravel(), rest.real.ravel(),
                                     rest.imag.ravel()]), y_ss, weight

    def resid(q: np.ndarray) -> np.ndarray:
        return fit_at(np.array([2 * np.pi * q[0], q[1], 2 * np.pi * q[2], q[3]]))[1]

    lo = [f[0] - (f[-1] - f[0]), 1e-6, f[0] - (f[-1] - f[0]), 1e-6]
    hi = [f[-1] + (f[-1] - f[0]), 0.2, f[-1] + (f[-1] - f[0]), 0.2]
    best = None
    starts = _initial_poles(f, Yn) if start is None else [
        np.array([start.freqs_hz[0], start.zetas[0], start.freqs_hz[1], start.zetas[1]])]
    starts = [np.clip(q0, np.array(lo) * 1.0000001, np.array(hi) * 0.9999999) for q0 in starts]
    if win is not None and len(starts) > WINDOW_STARTS:
        # the transient model costs more per step: iterate from the best few guesses only
        starts.sort(key=lambda q0: float(np.sum(resid(q0) ** 2)))
        starts = starts[:WINDOW_STARTS]
    for q0 in starts:
        sol = least_squares(resid, q0, bounds=(lo, hi), x_scale=[f[-1] - f[0], 1e-4] * 2,
                            method="trf")
        if best is None or sol.cost < best.cost:
            best = sol
    assert best is not None
    q = best.x
    r = best.fun
    # real data less the poles, the residues and constants, and (windows) the two
    # transient states per capture and component
    n_data = Y.size if win is None else int(np.sum(win.mask)) * Y.shape[1]
    nuisance = 0 if win is None else 2 * Y.size
    dof = max(2 * (n_data - nuisance - 3 * Y.shape[1]) - 4, 1)
    s2 = float(r @ r) / dof
    J = best.jac
    try:
        cov = np.linalg.inv(J.T @ J) * s2
        sig = np.sqrt(np.clip(np.diag(cov), 0, None))
        corr = float(cov[0, 2] / (sig[0] * sig[2])) if sig[0] > 0 and sig[2] > 0 else 0.0
    except np.linalg.LinAlgError:
        sig = np.full(4, np.nan)
        corr = 0.0
    p = np.array([2 * np.pi * q[0], q[1], 2 * np.pi * q[2], q[3]])
    coef, _, fitted, weight = fit_at(p)
    # the steady responses the model had to explain (windows: as each capture estimates
    # them, weighted as the fit weighs them), against what it makes of them
    sw = np.sqrt(weight)[:, None]
    rel = float(np.linalg.norm((fitted - _basis(w, p) @ coef) * sw) / np.linalg.norm(fitted * sw))
    if rel > 0.2:
        raise CriterionNotMet(f"the doublet model does not explain the measured response "
                              f"(relative residual {rel:.0%})",
                              hint="widen the frequency band around the resonance, or check "
                              "that the ring responds (amplifiers on, sensors connected)")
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

