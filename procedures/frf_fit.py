"""Fit the 4th-order plant of section 4.3 to a measured frequency response theta/u.

Model (s = i w, w = 2 pi f, rad/s; G in rad per unit u)::

    G(s) = K (wp^2 / wz^2) (s^2 + 2 zz wz s + wz^2)
           / (s (s + a) (s^2 + 2 zp wp s + wp^2)) * exp(-s tau)

a double integrator (``a = 0``) or, with a bias speed, an integrator and the real drag pole
``a = (c1 + 2 c2 |w0|)/J``; the lightly damped torsional pole pair (wp, zp); the complex zero
pair (wz, zz), which may lie on either side of the poles (or be left out: ``zeros=False``);
an optional pure delay tau. ``K`` is the low-frequency gain: ``G -> K/(s (s + a))``, i.e.
``K = (dM/du)/J`` in rad/s^2 per unit u.

Method, in three stages (docs/tf.md):

1. **Levy**: the known integrators are divided out, ``F = G s^2`` (with a real pole
   ``F = K' s N(s)/((s + a) P(s))``), and ``F = N/D`` is fitted linearly by minimising
   ``sum |D(i w) F - N(i w)|^2`` (unweighted), on a frequency axis scaled by the geometric
   mean of the data for conditioning.
2. **Sanathanan-Koerner**: the same linear problem reweighted by ``1/|D_prev(i w)|`` (and by
   the data's relative uncertainty), iterated until the coefficients stop changing: the
   weighted equation error then equals the relative output error ``(F - N/D)/F``.
3. **Weighted nonlinear least squares** on ``log(G_meas / G_model)`` (real part: log
   magnitude, imaginary part: phase, both in the same relative units) in the physical
   parameters ``ln K, ln wp, zp, ln wz, zz, [ln a], [tau]``, weights ``|G|/sigma`` from the
   measured per-component uncertainty ``sigma`` of G; analytic Jacobian. Parameter
   covariance ``(J^T J)^-1`` scaled by ``max(1, chi2_red)`` (so it is never smaller than the
   scatter of the data says).

Neither scipy nor python-control has an FRF fitter; python-control gives the model object
(:meth:`FrfModel.transfer_function`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from labctl.core.errors import InputError

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class FrfModel:
    """The plant model (SI: rad/s, s; G in rad per unit u).

    Attributes
    ----------
    gain : float
        K, low-frequency gain: G -> K / (s (s + a)), rad/s^2 per unit u.
    pole_freq_hz, pole_damping : float
        Torsional pole pair: natural frequency (Hz) and damping ratio.
    zero_freq_hz, zero_damping : float
        Complex zero pair (Hz, damping ratio); ``zero_freq_hz = 0`` means no zero pair.
    real_pole_rad_s : float
        a, the real (drag) pole, rad/s; 0 for a pure double integrator.
    delay_s : float
        Pure delay tau, s.
    lag_rad_s : float
        Optional first-order lag ``1/(1 + s/w_l)`` (the drive's own response time, e.g. the
        ring's envelope), rad/s; 0 for none.
    """

    gain: float
    pole_freq_hz: float
    pole_damping: float
    zero_freq_hz: float = 0.0
    zero_damping: float = 0.0
    real_pole_rad_s: float = 0.0
    delay_s: float = 0.0
    lag_rad_s: float = 0.0

    @property
    def has_zeros(self) -> bool:
        return self.zero_freq_hz > 0.0

    def response(self, freq_hz: Any) -> np.ndarray:
        """G(i 2 pi f), complex, rad per unit u."""
        s = 1j * TWO_PI * np.asarray(freq_hz, float)
        wp = TWO_PI * self.pole_freq_hz
        g = self.gain * wp * wp / (s * (s + self.real_pole_rad_s)
                                   * (s * s + 2 * self.pole_damping * wp * s + wp * wp))
        if self.has_zeros:
            wz = TWO_PI * self.zero_freq_hz
            g = g * (s * s + 2 * self.zero_damping * wz * s + wz * wz) / (wz * wz)
        if self.lag_rad_s > 0:
            g = g / (1.0 + s / self.lag_rad_s)
        return g * np.exp(-s * self.delay_s)

    def coefficients(self) -> tuple[list[float], list[float]]:
        """``(num, den)``: polynomial coefficients in descending powers of s (the delay,
        if any, multiplies this rational part: ``G = num/den exp(-s tau)``)."""
        wp = TWO_PI * self.pole_freq_hz
        if self.has_zeros:
            wz = TWO_PI * self.zero_freq_hz
            num = (self.gain * wp * wp / (wz * wz)) * np.array(
                [1.0, 2 * self.zero_damping * wz, wz * wz])
        else:
            num = np.array([self.gain * wp * wp])
        den = np.polymul([1.0, self.real_pole_rad_s, 0.0],
                         [1.0, 2 * self.pole_damping * wp, wp * wp])
        if self.lag_rad_s > 0:
            num = num * self.lag_rad_s
            den = np.polymul(den, [1.0, self.lag_rad_s])
        return [float(v) for v in num], [float(v) for v in den]

    def transfer_function(self, pade_order: int | None = None) -> Any:
        """The model as a ``control.TransferFunction`` (rational part; with ``pade_order``
        the delay is included as a Pade approximant of that order)."""
        import control

        num, den = self.coefficients()
        tf = control.tf(num, den)
        if pade_order and self.delay_s > 0:
            pn, pd = control.pade(self.delay_s, int(pade_order))
            tf = tf * control.tf(pn, pd)
        return tf

    def as_dict(self) -> dict[str, float]:
        return {k: float(getattr(self, k)) for k in self.__dataclass_fields__}


@dataclass
class FrfFit:
    """Result of :func:`fit_frf`.

    Attributes
    ----------
    model : FrfModel
        Best fit (weighted NLS).
    initial : FrfModel
        The Sanathanan-Koerner start (no delay).
    sigma : dict
        Standard uncertainty of every fitted field of ``model`` (same units).
    names : list of str
        Fitted parameters, in the order of ``covariance`` (``ln_gain``, ``ln_wp``,
        ``pole_damping``, ``ln_wz``, ``zero_damping``, ``ln_a``, ``delay_s``).
    covariance : ndarray
        Covariance of those internal parameters.
    chi2_red : float
        Weighted residual sum of squares per degree of freedom (about 1 when the
        uncertainties are right and the model fits).
    rms_mag_db, rms_phase_rad : float
        Rms misfit of the log magnitude (dB) and the phase (rad), each point weighted by
        its inverse relative variance ``(|G|/sigma)^2``: a point the encoder barely resolves
        (a fraction of a count, flagged by the measurement) counts as little here as in the
        fit; with equal uncertainties it is the plain rms.
    residual : ndarray, complex
        ``log(G_meas / G_model)`` per point.
    sk_iterations : int
        Sanathanan-Koerner iterations used.
    """

    model: FrfModel
    initial: FrfModel
    sigma: dict[str, float]
    names: list[str]
    covariance: np.ndarray
    chi2_red: float
    rms_mag_db: float
    rms_phase_rad: float
    residual: np.ndarray
    sk_iterations: int
    n_points: int
    options: dict[str, bool] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        m = self.model
        out: dict[str, Any] = {**m.as_dict(),
                               "sigma": dict(self.sigma),
                               "chi2_red": self.chi2_red, "rms_mag_db": self.rms_mag_db,
                               "rms_phase_deg": math.degrees(self.rms_phase_rad),
                               "points": self.n_points, "sk_iterations": self.sk_iterations,
                               "zeros_above_poles": bool(m.has_zeros
                                                         and m.zero_freq_hz > m.pole_freq_hz),
                               "options": dict(self.options)}
        num, den = m.coefficients()
        out["num"], out["den"] = num, den
        return out


# ------------------------------------------------------------------------------------------
# stage 1-2: Levy and Sanathanan-Koerner on F = G s^2 (integrators divided out)
# ------------------------------------------------------------------------------------------
def _linear_rational(s: np.ndarray, f: np.ndarray, w: np.ndarray, num_pows: list[int],
                     nd: int) -> tuple[np.ndarray, np.ndarray]:
    """Weighted linear LS for ``F = N/D``, N = sum_p b_p s^p (p in num_pows), D monic of
    degree nd: minimises sum |w (N - F D)|^2. Returns (b by num_pows, d ascending with 1)."""
    cols = [s ** p for p in num_pows] + [-f * s ** q for q in range(nd)]
    a = np.stack(cols, axis=1) * w[:, None]
    rhs = f * s ** nd * w
    a_r = np.vstack([a.real, a.imag])
    r_r = np.concatenate([rhs.real, rhs.imag])
    # column scaling for conditioning
    scale = np.linalg.norm(a_r, axis=0)
    scale[scale == 0] = 1.0
    x, *_ = np.linalg.lstsq(a_r / scale, r_r, rcond=None)
    x = x / scale
    b = x[:len(num_pows)]
    d = np.concatenate([x[len(num_pows):], [1.0]])
    return b, d


def _pair(r1: complex, r2: complex) -> tuple[float, float]:
    """(omega, zeta) of the monic quadratic with roots r1, r2 (an unstable or non-physical
    pair is mapped to the nearest sensible start)."""
    prod = (r1 * r2).real
    tot = (r1 + r2).real
    om = math.sqrt(abs(prod)) if prod != 0 else max(abs(r1), abs(r2), 1e-9)
    zeta = -tot / (2 * om)
    return om, zeta


def sk_init(freq_hz: np.ndarray, g: np.ndarray, rel_sigma: np.ndarray, *, zeros: bool = True,
            real_pole: bool = False, iterations: int = 30, tol: float = 1e-9
            ) -> tuple[FrfModel, int]:
    """Levy, then Sanathanan-Koerner iterations, on ``F = G s^2``; the start of the NLS.

    Returns the model (no delay) and the number of SK iterations.
    """
    w0 = TWO_PI * math.exp(np.mean(np.log(freq_hz)))
    s = 1j * TWO_PI * freq_hz / w0            # scaled frequency axis
    f = g * (1j * TWO_PI * freq_hz) ** 2      # integrators divided out (physical units)
    fs = f / np.median(np.abs(f))
    if real_pole:
        num_pows = [1, 2, 3] if zeros else [1]
        nd = 3
    else:
        num_pows = [0, 1, 2] if zeros else [0]
        nd = 2
    b, d = _linear_rational(s, fs, np.ones_like(freq_hz), num_pows, nd)   # Levy
    it = 0
    for step in range(1, iterations + 1):
        it = step
        dprev = np.polyval(d[::-1], s)
        wts = 1.0 / (np.abs(dprev) * np.abs(fs) * rel_sigma)
        b_new, d_new = _linear_rational(s, fs, wts, num_pows, nd)
        change = np.max(np.abs(np.concatenate([b_new - b, d_new - d]))) / max(
            1.0, float(np.max(np.abs(np.concatenate([b_new, d_new])))))
        b, d = b_new, d_new
        if change < tol:
            break
    roots = np.roots(d[::-1])
    a_pole = 0.0
    if real_pole:
        i = int(np.argmin(np.abs(roots.imag) + 1e-12 * np.abs(roots)))
        # of the real roots, the drag pole is the slowest one
        real_idx = [j for j in range(3) if abs(roots[j].imag) <= 1e-9 * max(1, abs(roots[j]))]
        if len(real_idx) > 1:
            i = min(real_idx, key=lambda j: abs(roots[j]))
        a_pole = -roots[i].real * w0
        if not a_pole > 0:
            # an unstable or vanishing drag pole is no start: a decade below the data
            a_pole = 0.1 * TWO_PI * float(freq_hz.min())
        roots = np.delete(roots, i)
    wp, zp = _pair(complex(roots[0]), complex(roots[1]))
    wp *= w0
    # numerator: with a real pole N = s (b3 s^2 + b2 s + b1), else b2 s^2 + b1 s + b0
    # (ascending in the scaled s / w0); the constant (resp. s) coefficient fixes K
    scale_f = float(np.median(np.abs(f)))
    if zeros:
        zr = np.roots([b[2], b[1], b[0]])
        wz, zz = _pair(complex(zr[0]), complex(zr[1]))
        wz *= w0
    else:
        wz, zz = 0.0, 0.0
    if real_pole:   # G -> F'(0)/s = K/(a s)
        gain = a_pole * scale_f * b[0] / (w0 * d[0])
    else:           # G -> F(0)/s^2 = K/s^2
        gain = scale_f * b[0] / d[0]
    model = FrfModel(gain=float(abs(gain)) or 1.0, pole_freq_hz=wp / TWO_PI,
                     pole_damping=float(min(max(zp, 1e-4), 5.0)),
                     zero_freq_hz=wz / TWO_PI if zeros else 0.0,
                     zero_damping=float(min(max(zz, -5.0), 5.0)) if zeros else 0.0,
                     real_pole_rad_s=float(a_pole))
    # K by a weighted log-magnitude match of the shape (robust where the coefficient
    # formula is not, e.g. after the drag-pole fallback), sign from the low-frequency phase
    shape = model.response(freq_hz) / model.gain if model.gain else model.response(freq_hz)
    wts = 1.0 / rel_sigma ** 2
    ln_k = float(np.sum(wts * (np.log(np.abs(g)) - np.log(np.abs(shape)))) / np.sum(wts))
    k = math.exp(ln_k)
    lo = int(np.argmin(freq_hz))
    if (g[lo] / shape[lo]).real < 0:
        k = -k
    return replace(model, gain=k), it


# ------------------------------------------------------------------------------------------
# stage 3: weighted NLS on log(G / H) in physical parameters
# ------------------------------------------------------------------------------------------
def _unpack(p: np.ndarray, names: list[str], sign: float) -> FrfModel:
    v = dict(zip(names, p, strict=True))
    return FrfModel(gain=sign * math.exp(v["ln_gain"]),
                    pole_freq_hz=math.exp(v["ln_wp"]) / TWO_PI,
                    pole_damping=float(v["pole_damping"]),
                    zero_freq_hz=math.exp(v["ln_wz"]) / TWO_PI if "ln_wz" in v else 0.0,
                    zero_damping=float(v.get("zero_damping", 0.0)),
                    real_pole_rad_s=math.exp(v["ln_a"]) if "ln_a" in v else 0.0,
                    delay_s=float(v.get("delay_s", 0.0)),
                    lag_rad_s=math.exp(v["ln_wl"]) if "ln_wl" in v else 0.0)


def _log_jacobian(m: FrfModel, s: np.ndarray, names: list[str]) -> np.ndarray:
    """d log G / d p, complex (n_points, n_params)."""
    wp = TWO_PI * m.pole_freq_hz
    pp = s * s + 2 * m.pole_damping * wp * s + wp * wp
    cols = []
    for n in names:
        if n == "ln_gain":
            cols.append(np.ones_like(s))
        elif n == "ln_wp":
            cols.append(2.0 - (2 * m.pole_damping * wp * s + 2 * wp * wp) / pp)
        elif n == "pole_damping":
            cols.append(-2 * wp * s / pp)
        elif n == "ln_wz":
            wz = TWO_PI * m.zero_freq_hz
            zz = s * s + 2 * m.zero_damping * wz * s + wz * wz
            cols.append(-2.0 + (2 * m.zero_damping * wz * s + 2 * wz * wz) / zz)
        elif n == "zero_damping":
            wz = TWO_PI * m.zero_freq_hz
            zz = s * s + 2 * m.zero_damping * wz * s + wz * wz
            cols.append(2 * wz * s / zz)
        elif n == "ln_a":
            a = m.real_pole_rad_s
            cols.append(-a / (s + a))
        elif n == "delay_s":
            cols.append(-s)
        elif n == "ln_wl":
            x = s / m.lag_rad_s
            cols.append(x / (1.0 + x))
    return np.stack(cols, axis=1)


def fit_frf(freq_hz: Any, g: Any, sigma: Any = None, *, zeros: bool = True,
            real_pole: bool = False, delay: bool = False, lag: bool = False,
            initial: FrfModel | None = None) -> FrfFit:
    """Fit :class:`FrfModel` to measured ``G(f) = theta/u``.

    Parameters
    ----------
    freq_hz : array_like
        Frequencies, Hz (> 0).
    g : array_like, complex
        Measured response, rad per unit u (phasor convention x(t) = Re(X e^{i w t})).
    sigma : array_like, optional
        Standard uncertainty of each real component of g (same units as g). Default:
        equal relative weights (the uncertainties then come from the scatter alone).
    zeros, real_pole, delay : bool
        Fit the complex zero pair, the real drag pole a, the pure delay.
    lag : bool
        Fit a first-order lag ``1/(1 + s/w_l)`` of the drive (beyond the paper's model:
        the ring's envelope answers a drive change with Q/(pi f), ~8 ms).
    initial : FrfModel, optional
        Start of the NLS instead of the Sanathanan-Koerner solution.

    Returns
    -------
    FrfFit

    Raises
    ------
    InputError
        Too few points for the parameters, non-positive frequencies, non-finite data.
    """
    from scipy.optimize import least_squares

    f = np.asarray(freq_hz, float).ravel()
    gm = np.asarray(g, complex).ravel()
    if f.size != gm.size:
        raise InputError(f"fit_frf: {f.size} frequencies but {gm.size} responses")
    if np.any(f <= 0) or not np.all(np.isfinite(f)) or not np.all(np.isfinite(gm)) \
            or np.any(gm == 0):
        raise InputError("fit_frf: frequencies must be > 0 and responses finite and non-zero")
    if sigma is None:
        rel = np.ones(f.size)
    else:
        sg = np.broadcast_to(np.asarray(sigma, float), f.shape)
        if np.any(~np.isfinite(sg)) or np.any(sg <= 0):
            raise InputError("fit_frf: uncertainties must be finite and > 0")
        rel = sg / np.abs(gm)
    names = ["ln_gain", "ln_wp", "pole_damping"]
    if zeros:
        names += ["ln_wz", "zero_damping"]
    if real_pole:
        names.append("ln_a")
    if delay:
        names.append("delay_s")
    if lag:
        names.append("ln_wl")
    if 2 * f.size <= len(names):
        raise InputError(f"fit_frf: {f.size} frequencies cannot determine {len(names)} "
                         "parameters", hint="measure more frequencies")
    order = np.argsort(f)
    f, gm, rel = f[order], gm[order], rel[order]
    start, its = sk_init(f, gm, rel, zeros=zeros, real_pole=real_pole)
    if initial is not None:
        start = initial
    if real_pole and start.real_pole_rad_s <= 0:
        start = replace(start, real_pole_rad_s=0.01 * TWO_PI * f[0])
    sign = 1.0 if start.gain >= 0 else -1.0
    s = 1j * TWO_PI * f
    if lag:
        start = replace(start, lag_rad_s=2 * TWO_PI * f[-1])
    if delay:
        # initial delay: the phase slope left after the SK model (least squares through 0)
        ph = np.angle(gm / start.response(f))
        tau0 = float(-np.sum(ph * TWO_PI * f) / np.sum((TWO_PI * f) ** 2))
        start = replace(start, delay_s=max(tau0, 0.0))
    p0 = []
    for n in names:
        p0.append({"ln_gain": math.log(abs(start.gain)),
                   "ln_wp": math.log(TWO_PI * start.pole_freq_hz),
                   "pole_damping": start.pole_damping,
                   "ln_wz": math.log(TWO_PI * max(start.zero_freq_hz, 1e-6)),
                   "zero_damping": start.zero_damping,
                   "ln_a": math.log(max(start.real_pole_rad_s, 1e-9)),
                   "delay_s": start.delay_s,
                   "ln_wl": math.log(max(start.lag_rad_s, 1e-9))}[n])
    # frequencies within two decades of the data, the drag pole below the top of it
    w_lo, w_hi = math.log(TWO_PI * f[0] / 100), math.log(TWO_PI * f[-1] * 100)
    lo = {"pole_damping": 1e-5, "zero_damping": -5.0, "delay_s": 0.0, "ln_wp": w_lo,
          "ln_wz": w_lo, "ln_a": math.log(1e-9), "ln_gain": -700.0,
          "ln_wl": math.log(TWO_PI * f[0])}
    hi = {"pole_damping": 5.0, "zero_damping": 5.0, "delay_s": 1.0 / f[-1], "ln_wp": w_hi,
          "ln_wz": w_hi, "ln_a": math.log(TWO_PI * f[-1] * 10), "ln_gain": 700.0,
          "ln_wl": math.log(TWO_PI * f[-1] * 1000)}
    lb = np.array([lo.get(n, -np.inf) for n in names])
    ub = np.array([hi.get(n, np.inf) for n in names])
    # strictly inside the bounds (trf needs a feasible start)
    span = np.where(np.isfinite(ub - lb), ub - lb, 1.0)
    p0 = np.clip(np.array(p0, float), np.where(np.isfinite(lb), lb + 1e-9 * span, -np.inf),
                 np.where(np.isfinite(ub), ub - 1e-9 * span, np.inf))
    wt = 1.0 / rel

    def resid(p: np.ndarray) -> np.ndarray:
        z = np.log(gm / _unpack(p, names, sign).response(f))
        return np.concatenate([z.real * wt, z.imag * wt])

    def jac(p: np.ndarray) -> np.ndarray:
        jl = -_log_jacobian(_unpack(p, names, sign), s, names)
        return np.vstack([jl.real * wt[:, None], jl.imag * wt[:, None]])

    sol = least_squares(resid, p0, jac=jac, bounds=(lb, ub), method="trf", x_scale="jac",
                        xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=2000)
    model = _unpack(sol.x, names, sign)
    r = sol.fun
    dof = max(r.size - len(names), 1)
    chi2_red = float(np.sum(r * r) / dof)
    jm = sol.jac
    try:
        cov = np.linalg.inv(jm.T @ jm) * max(1.0, chi2_red)
    except np.linalg.LinAlgError:
        cov = np.full((len(names), len(names)), np.nan)
    sd = np.sqrt(np.clip(np.diag(cov), 0, None))
    v = dict(zip(names, sd, strict=True))
    sig = {"gain": abs(model.gain) * v["ln_gain"],
           "pole_freq_hz": model.pole_freq_hz * v["ln_wp"],
           "pole_damping": v["pole_damping"]}
    if zeros:
        sig["zero_freq_hz"] = model.zero_freq_hz * v["ln_wz"]
        sig["zero_damping"] = v["zero_damping"]
    if real_pole:
        sig["real_pole_rad_s"] = model.real_pole_rad_s * v["ln_a"]
    if delay:
        sig["delay_s"] = v["delay_s"]
    if lag:
        sig["lag_rad_s"] = model.lag_rad_s * v["ln_wl"]
    z = np.log(gm / model.response(f))
    wz = 1.0 / rel ** 2
    back = np.argsort(order)
    return FrfFit(model=model, initial=start, sigma={k: float(x) for k, x in sig.items()},
                  names=names, covariance=cov, chi2_red=chi2_red,
                  rms_mag_db=float(20 / math.log(10)
                                   * np.sqrt(np.sum(wz * z.real ** 2) / np.sum(wz))),
                  rms_phase_rad=float(np.sqrt(np.sum(wz * z.imag ** 2) / np.sum(wz))),
                  residual=z[back], sk_iterations=its, n_points=int(f.size),
                  options={"zeros": zeros, "real_pole": real_pole, "delay": delay,
                           "lag": lag})
