"""Controller design from the identified plant and friction (``labctl tune``, issue 8).

What goes in (the bench state, no new measurement):

* role ``plant`` (``labctl tf``): the 4th-order model ``G(s) = theta/u`` in rad per unit u,
  identified around a bias speed w0 (so its real pole ``a = (c1 + 2 c2 |w0|)/J`` and its gain
  ``K = (dM/du)/J`` are those of u0);
* role ``friction`` (``labctl sweep``): c0, c1, c2 in N m units (Eq. 29), the dead zone in u,
  and, through its source run, the steady speed at every swept u.

From those, :func:`plant_model` builds the model the design and the prediction use, in the
plant's own units (rad, s, u): the inertia ``J = (c1 + 2 c2 |w0|)/a`` ties the two
measurements together, the swept speeds give the static torque curve ``M(u) = c0 sign(w) +
c1 w + c2 w|w|`` (Eq. 29 read backwards), so ``A(u) = M(u)/J`` is the rigid-body acceleration
per u over the whole range, and ``c0/J`` the Coulomb deceleration. Near u = 0, where the loop
ends every step, the torque curve is steeper than at u0 (on the emulator 0.5 against 0.29
rad/s^2 per u): the design uses that small-signal gain and checks the margins over the range.

The design (:func:`design`):

1. **PID for a crossover and a phase margin**: at ``w_c`` the loop ``L = C G e^{-s T/2}``
   (the zero-order hold of the FPGA's loop as half a tick of delay) must be
   ``e^{i(-pi + PM)}``. With ``C = kp + ki/s + kd s/(1 + s/w_f)`` (the device's filtered
   derivative), ``w_f`` a fixed multiple of ``w_c`` and ``ki = kp w_c / beta`` (or 0) this is
   linear in (kp, kd): solved exactly (:func:`pid_for_crossover`). Gain and phase margins come
   from python-control's ``margin`` algorithm (:func:`loop_margins`) for the design plant and
   for the robustness set (torsional resonance shifted by +-20 %, gain from K(u0) to the
   small-signal gain).
2. **Friction compensation**, three candidates: none (PD), the settling law
   (``deadzone``: protocol 1.1's rest band, :func:`settle_law`: a Coulomb feed-forward
   toward the target, a braking curve, rest with u = 0 within +-2 counts and
   stiction-aware nudges outside), and integral action (PID with the clamping
   anti-windup). They are compared on predicted step responses;
   ``labctl tune --choose measured`` compares them on the bench instead.
3. **Prediction** (:func:`simulate_step`): the device's discrete loop law (docs/protocol.md,
   0x20) tick by tick, the encoder's quantisation, the output limits, and the plant as a
   nonlinear rigid body (``A(u)``, drag, Coulomb friction with sticking) behind the drive lag,
   whose angle passes through the identified torsional dynamics
   ``F(s) = (wp^2/wz^2)(s^2 + 2 zz wz s + wz^2)/(s^2 + 2 zp wp s + wp^2)`` (unit DC gain):
   for small motion this is exactly the identified ``G(s)``.

The crossover is chosen (unless stated) as the one with the shortest predicted settling time
whose predicted overshoot and steady-state error meet the targets, among those with the
required margins over the whole robustness set.
"""

from __future__ import annotations

import cmath
import functools
import math
from bisect import bisect_right
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from drivers import REST_OFF, LoopLaw
from labctl.core.errors import InputError
from procedures.frf_fit import FrfModel
from procedures.steptest import StepMetrics, step_metrics

TWO_PI = 2.0 * math.pi
#: The paper-like hand-tuned PID of docs/control.md (kp 1/rad, ki 1/(rad s), kd s/rad, Hz):
#: picked by hand on the emulator to look like Fig. 17 (overshoot, friction-limited error).
HAND_TUNED = {"kp": 2.0, "ki": 0.5, "kd": 1.5, "d_filter_hz": 50.0}
#: The loop settings a controller entry stores (drivers.fpga.LoopSettings fields).
LOOP_FIELDS = ("rate_hz", "kp", "ki", "kd", "d_filter_hz", "antiwindup", "kaw", "u_min",
               "u_max", "deadzone", "dz_band", "kff_v", "u_bias")
#: The settling law's fields a controller entry stores (``configure_rest``, protocol 1.1).
REST_FIELDS = tuple(REST_OFF)
COMPENSATIONS = ("none", "deadzone", "integral")
#: The settling law's fixed choices (docs/control.md, "Friction compensation that holds
#: still"; measured on three emulated benches, 130 of 130 runs within their targets).
SETTLE_BAND_COUNTS = 1.6   # |e - 1/2 count| <= 1.6: e in {-1, 0, 1, 2}, true error in (-2, 2]
SETTLE_EXIT_COUNTS = 4.0   # farther than this after a nudge: back to the PID
SETTLE_NUDGE_S = 1.0       # a nudge's ramp climbs one Coulomb u per second
BRAKE_U = 0.2              # the braking curve's u (a fifth of the range) ...
BRAKE_HYST = 0.5           # ... held down to half the curve: no chatter on the hub's ringing
#: |w| at or below this is "stopped" in the sweep's points (its own default --stop-speed)
STOP_SPEED = 0.002


@dataclass(frozen=True)
class PlantModel:
    """The plant as the design and the prediction see it (rad, s, u; accelerations rad/s^2).

    Attributes
    ----------
    model : FrfModel
        The identified linear model (``labctl tf``), around the bias speed ``bias_speed``.
    bias_speed : float
        w0 of the identification, rad/s.
    inertia : float
        J estimate, kg m^2 (NaN without a friction fit).
    accel_u, accel : tuple of float
        Static curve A(u) = M(u)/J on an increasing grid of u (rad/s^2); linear ``K u``
        without swept points.
    drag1 : float
        c1/J, 1/s (linear drag).
    drag2 : float
        c2/J, 1/rad (quadratic drag).
    coulomb : float
        c0/J, rad/s^2.
    stiction : float
        Breakaway deceleration, rad/s^2 (>= coulomb).
    dead_zone_u : tuple of float
        The sweep's dead zone, u.
    cpr : int
        Encoder counts per revolution.
    notes : tuple of str
        How the model was built (fallbacks taken).
    """

    model: FrfModel
    bias_speed: float
    inertia: float
    accel_u: tuple[float, ...]
    accel: tuple[float, ...]
    drag1: float
    drag2: float
    coulomb: float
    stiction: float
    dead_zone_u: tuple[float, float] = (0.0, 0.0)
    cpr: int = 16384
    notes: tuple[str, ...] = ()

    def accel_at(self, u: float) -> float:
        """A(u), rad/s^2 (linear beyond the grid ends' secant is not used: ends held)."""
        return float(np.interp(u, self.accel_u, self.accel))

    @property
    def small_signal_gain(self) -> float:
        """Largest secant slope A(u)/u over 0 < |u| <= 0.3 (rad/s^2 per u): the gain the loop
        sees where it ends a step; K of the model when the curve is linear."""
        u = np.asarray(self.accel_u)
        a = np.asarray(self.accel)
        sel = (np.abs(u) > 1e-9) & (np.abs(u) <= 0.3)
        if not np.any(sel):
            return float(self.model.gain)
        return float(max(np.max(a[sel] / u[sel]), self.model.gain))

    def coulomb_u(self) -> float:
        """The u whose torque equals the Coulomb friction (mean of both directions)."""
        u = np.asarray(self.accel_u)
        a = np.asarray(self.accel)
        pos = u >= 0
        up = float(np.interp(self.coulomb, a[pos], u[pos])) if np.sum(pos) > 1 else math.nan
        neg = u <= 0
        un = float(np.interp(-self.coulomb, a[neg], u[neg])) if np.sum(neg) > 1 else math.nan
        vals = [abs(v) for v in (up, un) if math.isfinite(v)]
        return float(np.mean(vals)) if vals else self.coulomb / self.model.gain

    def design_model(self, gain_scale: float = 1.0, resonance_scale: float = 1.0) -> FrfModel:
        """The linear model at rest: small-signal gain, zero-speed drag pole ``c1/J``, the
        torsional pole and zero pair scaled by ``resonance_scale``."""
        m = self.model
        a0 = self.drag1 if math.isfinite(self.drag1) and self.drag1 > 0 else m.real_pole_rad_s
        return replace(m, gain=self.small_signal_gain * gain_scale, real_pole_rad_s=a0,
                       pole_freq_hz=m.pole_freq_hz * resonance_scale,
                       zero_freq_hz=m.zero_freq_hz * resonance_scale)

    def scaled(self, *, resonance: float = 1.0, friction: float = 1.0,
               gain: float = 1.0) -> PlantModel:
        """A perturbed copy (robustness checks): resonance frequencies, friction (c0, stiction),
        torque gain scaled."""
        m = replace(self.model, pole_freq_hz=self.model.pole_freq_hz * resonance,
                    zero_freq_hz=self.model.zero_freq_hz * resonance,
                    gain=self.model.gain * gain)
        return replace(self, model=m, coulomb=self.coulomb * friction,
                       stiction=self.stiction * friction,
                       accel=tuple(float(v) * gain for v in self.accel))

    def describe(self) -> dict[str, Any]:
        return {"model": self.model.as_dict(), "bias_speed_rad_s": self.bias_speed,
                "inertia_kg_m2": self.inertia, "drag1_per_s": self.drag1,
                "drag2_per_rad": self.drag2, "coulomb_rad_s2": self.coulomb,
                "stiction_rad_s2": self.stiction, "coulomb_u": self.coulomb_u(),
                "small_signal_gain": self.small_signal_gain, "dead_zone_u": self.dead_zone_u,
                "accel_u": list(self.accel_u), "accel_rad_s2": list(self.accel),
                "notes": list(self.notes)}


def plant_model(plant: Mapping[str, Any], friction: Mapping[str, Any] | None = None,
                sweep: Mapping[str, Any] | None = None, *, cpr: int = 16384) -> PlantModel:
    """Build the design/prediction model from the bench-state entries.

    Parameters
    ----------
    plant : mapping
        Role ``plant`` (``params``: the FrfModel fields; ``bias_speed_rad_s``).
    friction : mapping, optional
        Role ``friction`` (``c0``, ``c1``, ``c2`` in N m units, ``dead_zone_u``).
    sweep : mapping, optional
        The friction's sweep points: arrays ``u`` and ``speed`` (rad/s), optionally
        ``steady`` (bool).
    cpr : int
        Encoder counts per revolution.

    Raises
    ------
    InputError
        A plant entry without a usable model.
    """
    try:
        prm = plant["params"]
        model = FrfModel(**{k: float(prm.get(k, 0.0)) for k in FrfModel.__dataclass_fields__})
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"the plant entry has no usable 4th-order model ({exc})",
                         hint="run `labctl tf` again (it stores the model as role 'plant')"
                         ) from None
    if not (model.gain > 0 and model.pole_freq_hz > 0):
        raise InputError(f"the plant's gain {model.gain:g} and pole frequency "
                         f"{model.pole_freq_hz:g} Hz must be positive")
    w0 = abs(float(plant.get("bias_speed_rad_s") or 0.0))
    notes: list[str] = []
    K = model.gain
    dz = (0.0, 0.0)
    if friction is None:
        notes.append("no friction fit: friction left out of the prediction")
        return PlantModel(model, w0, math.nan, (-1.0, 1.0), (-K, K), model.real_pole_rad_s,
                          0.0, 0.0, 0.0, dz, cpr, tuple(notes))
    c0, c1, c2 = (float(friction[k]) for k in ("c0", "c1", "c2"))
    dz_raw = friction.get("dead_zone_u") or (0.0, 0.0)
    dz = (float(dz_raw[0]), float(dz_raw[1]))
    a = model.real_pole_rad_s
    J = (c1 + 2.0 * c2 * w0) / a if a > 0 and w0 > 0 else math.nan
    if not (math.isfinite(J) and J > 0):
        # without the drag pole J is unknown: the torque scale comes from K at u0 alone
        notes.append("no drag pole in the plant: J unknown, friction scaled by the dead zone")
        f0 = K * max(abs(dz[0]), abs(dz[1]))
        return PlantModel(model, w0, math.nan, (-1.0, 1.0), (-K, K), model.real_pole_rad_s,
                          0.0, f0, f0, dz, cpr, tuple(notes))
    grid_u: list[float] = []
    grid_a: list[float] = []
    if sweep is not None and len(sweep.get("u", ())) >= 3:
        u = np.asarray(sweep["u"], float)
        w = np.asarray(sweep["speed"], float)
        ok = np.isfinite(u) & np.isfinite(w) & (np.abs(w) > STOP_SPEED)
        if "steady" in sweep and len(sweep["steady"]) == len(u):
            ok &= np.asarray(sweep["steady"], bool)
        m = c0 * np.sign(w) + c1 * w + c2 * w * np.abs(w)
        # the stopped band has no torque reading: A = 0 at u = 0 closes it (linear through)
        pts = sorted(set(zip(u[ok].round(9), m[ok] / J, strict=True)) | {(0.0, 0.0)})
        grid_u = [p[0] for p in pts]
        grid_a = [float(p[1]) for p in pts]
        # passes up and down repeat u: average the duplicates
        uu, inv = np.unique(np.asarray(grid_u), return_inverse=True)
        aa = np.bincount(inv, weights=np.asarray(grid_a)) / np.bincount(inv)
        grid_u, grid_a = [float(v) for v in uu], [float(v) for v in aa]
        slope = np.gradient(aa, uu) if uu.size > 2 else np.array([K])
        k_u0 = float(np.interp(float(plant.get("u0") or 0.5), uu, slope))
        if not 0.5 < k_u0 / K < 2.0:
            notes.append(f"the swept torque curve's slope at u0 ({k_u0:.3g} rad/s^2) and the "
                         f"plant's gain K ({K:.3g}) disagree by more than 2x")
    if len(grid_u) < 3:
        notes.append("no swept points: A(u) = K u assumed")
        grid_u, grid_a = [-1.0, 1.0], [-K, K]
    f0 = c0 / J
    # breakaway = Coulomb: the sweep's dead zone only brackets the breakaway torque between
    # c0 and the torque of the first rotating point (a grid step, here often 2-3 x c0), too
    # coarse to be used; the emulated hand-tuned PID is predicted right with this choice
    fs = f0
    return PlantModel(model, w0, J, tuple(grid_u), tuple(grid_a), c1 / J, c2 / J, f0, fs, dz,
                      cpr, tuple(notes))


# ---------------------------------------------------------------------------- linear design

def settle_law(pm: PlantModel, rate_hz: float) -> dict[str, float]:
    """The settling law's parameters (``configure_rest`` fields and the Coulomb
    feed-forward ``deadzone``) from what the bench measured.

    The feed-forward is the Coulomb u itself (no margin); ``rest_still`` is long enough that a
    rotor moving one count per ``rest_still`` ticks coasts less than half a count on the
    Coulomb friction (``ceil(rate sqrt(q / (c0/J)))``, q one count); the braking curve
    decelerates at ``c0/J + dA/du BRAKE_U``; nudges ramp one Coulomb u per second, so the
    breakaway torque need not be known.
    """
    q = TWO_PI / pm.cpr
    uc = pm.coulomb_u()
    a_c = pm.coulomb
    return {"deadzone": uc, "rest_band": SETTLE_BAND_COUNTS * q,
            "rest_exit": SETTLE_EXIT_COUNTS * q,
            "rest_still": int(math.ceil(rate_hz * math.sqrt(q / a_c))),
            "nudge_rate": uc / SETTLE_NUDGE_S, "brake_decel": a_c + pm.small_signal_gain * BRAKE_U,
            "brake_u": BRAKE_U, "brake_hyst": BRAKE_HYST}


def pid_response(kp: float, ki: float, kd: float, wf: float, w: Any) -> np.ndarray:
    """C(i w) of ``kp + ki/s + kd s/(1 + s/w_f)`` (w in rad/s)."""
    s = 1j * np.asarray(w, float)
    return kp + ki / s + kd * s / (1.0 + s / wf)


def pid_for_crossover(g_wc: complex, wc: float, pm_deg: float, *, d_filter: float,
                      integral_ratio: float | None = None) -> tuple[float, float, float] | None:
    """PID gains putting the loop's crossover at ``wc`` with phase margin ``pm_deg``.

    Solves ``C(i wc) G(i wc) = exp(i(-pi + PM))`` for (kp, kd) with ``ki = kp wc /
    integral_ratio`` (0 if None) and the derivative filter ``d_filter`` (rad/s) fixed: two
    real linear equations.

    Parameters
    ----------
    g_wc : complex
        The plant (with any loop delay) at ``i wc``, rad per u.
    wc : float
        Crossover, rad/s.
    pm_deg : float
        Phase margin, degrees.

    Returns
    -------
    (kp, ki, kd) or None
        None if the solution needs a negative gain (the plant's phase at wc cannot be lifted
        to the target by this PID).
    """
    need = cmath.exp(1j * (-math.pi + math.radians(pm_deg))) / g_wc
    r2 = (wc / d_filter) ** 2
    beta = (wc / integral_ratio) if integral_ratio else 0.0
    # kp + kd wc^2/wf/(1+r2) = Re; -ki/wc + kd wc/(1+r2) = Im, ki = kp beta
    a = np.array([[1.0, wc * wc / d_filter / (1 + r2)], [-beta / wc, wc / (1 + r2)]])
    kp, kd = np.linalg.solve(a, [need.real, need.imag])
    ki = kp * beta
    if kp <= 0 or kd < 0:
        return None
    return float(kp), float(ki), float(kd)


@dataclass(frozen=True)
class StateSpace:
    """A continuous-time SISO system ``x' = A x + B u``, ``y = C x + D u`` (NumPy arrays)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: float

    @staticmethod
    def of_tf(num: Sequence[float], den: Sequence[float]) -> StateSpace:
        """The controllable canonical realisation of a proper ``num(s)/den(s)``
        (coefficients from the highest power)."""
        den_a = np.asarray(den, float)
        num_a = np.asarray(num, float) / den_a[0]
        den_a = den_a / den_a[0]
        n = den_a.size - 1
        num_a = np.concatenate([np.zeros(n + 1 - num_a.size), num_a])
        d = float(num_a[0])
        a = np.zeros((n, n))
        a[0, :] = -den_a[1:]
        a[1:, :-1] = np.eye(n - 1)
        b = np.zeros((n, 1))
        b[0, 0] = 1.0
        c = (num_a[1:] - d * den_a[1:]).reshape(1, n)
        return StateSpace(a, b, c, d)

    def then(self, other: StateSpace) -> StateSpace:
        """This system followed by ``other`` (series connection)."""
        n1, n2 = self.A.shape[0], other.A.shape[0]
        a = np.zeros((n1 + n2, n1 + n2))
        a[:n1, :n1] = self.A
        a[n1:, :n1] = other.B @ self.C
        a[n1:, n1:] = other.A
        b = np.vstack([self.B, other.B * self.D])
        c = np.hstack([other.D * self.C, other.C])
        return StateSpace(a, b, c, other.D * self.D)

    def closed_loop_poles(self) -> np.ndarray:
        """Poles of the unity negative feedback loop around this system, rad/s."""
        return np.linalg.eigvals(self.A - self.B @ self.C / (1.0 + self.D))


def loop_ss(model: FrfModel, kp: float, ki: float, kd: float, wf: float, rate_hz: float
            ) -> StateSpace:
    """The open loop ``C G e^{-s T/2}`` in state space, built as a series of first- and
    second-order factors (one polynomial of the whole loop spans ~20 decades of
    coefficients: its roots and its canonical realisation are unreliable here); the hold's
    delay as a first-order Pade approximant. (NumPy alone: python-control's import costs
    ~1 s of every ``labctl tune``; tests compare the poles with python-control's.)"""
    tf = StateSpace.of_tf
    # PID: (kd' s^2 + b1 s + b0) / (s (1 + s/wf)) with the filtered derivative
    if ki > 0:
        c = tf([kp / wf + kd, kp + ki / wf, ki], [1.0 / wf, 1.0, 0.0])
    else:
        c = tf([kp / wf + kd, kp], [1.0 / wf, 1.0])
    wp = TWO_PI * model.pole_freq_hz
    parts = [c, tf([model.gain], [1.0, 0.0]), tf([1.0], [1.0, model.real_pole_rad_s])]
    if model.has_zeros:
        wz = TWO_PI * model.zero_freq_hz
        parts.append(tf([wp * wp / (wz * wz), 2 * model.zero_damping * wz * wp * wp / (wz * wz),
                         wp * wp], [1.0, 2 * model.pole_damping * wp, wp * wp]))
    else:
        parts.append(tf([wp * wp], [1.0, 2 * model.pole_damping * wp, wp * wp]))
    if model.lag_rad_s > 0:
        parts.append(tf([model.lag_rad_s], [1.0, model.lag_rad_s]))
    delay = 0.5 / rate_hz + model.delay_s
    # first-order Pade (python-control's pade(delay, 1)): (1 - s d/2) / (1 + s d/2)
    parts.append(tf([-delay / 2.0, 1.0], [delay / 2.0, 1.0]))
    sys = parts[0]
    for p_ in parts[1:]:
        sys = sys.then(p_)
    return sys


def loop_response(model: FrfModel, kp: float, ki: float, kd: float, wf: float, rate_hz: float,
                  w: Any) -> np.ndarray:
    """L(i w) = C G e^{-i w T/2}, exact (no Pade), w in rad/s."""
    w = np.asarray(w, float)
    return (pid_response(kp, ki, kd, wf, w) * model.response(w / TWO_PI)
            * np.exp(-0.5j * w / rate_hz))


@dataclass(frozen=True)
class Margins:
    """Stability margins of one loop (python-control's ``margin`` algorithm) and its stability."""

    gain_margin_db: float
    phase_margin_deg: float
    phase_crossover_rad_s: float
    gain_crossover_rad_s: float
    stable: bool


def _grid() -> np.ndarray:
    return np.logspace(math.log10(1e-3 * TWO_PI), math.log10(TWO_PI * 500.0), 800)


def loop_margins(model: FrfModel, kp: float, ki: float, kd: float, wf: float,
                 rate_hz: float, *, fast: bool = False) -> Margins:
    """Margins of ``C G`` with python-control's ``margin`` algorithm (:func:`frd_margins`)
    on the loop's frequency response (800 log-spaced points, 1 mHz to 500 Hz), or with
    :func:`grid_margins` (``fast``: the screening of candidates; same numbers to ~0.1 dB,
    tested); ``stable`` from the eigenvalues of the closed loop (:func:`loop_ss`)."""
    w = _grid()
    w = w[w < math.pi * rate_hz]
    h = loop_response(model, kp, ki, kd, wf, rate_hz, w)
    if fast:
        gm, pm, wcg, wcp = grid_margins(h, w)
    else:
        gm, pm, wcg, wcp = frd_margins(h, w)
    poles = loop_ss(model, kp, ki, kd, wf, rate_hz).closed_loop_poles()
    stable = bool(np.all(poles.real < 0))
    gm_db = 20 * math.log10(gm) if gm and math.isfinite(gm) and gm > 0 else math.inf
    return Margins(float(gm_db), float(pm), float(wcg), float(wcp), stable)


def frd_margins(h: np.ndarray, w: np.ndarray) -> tuple[float, float, float, float]:
    """``(gm, pm_deg, w_phase_crossover, w_gain_crossover)`` of a loop response sampled at
    ``w`` (rad/s, increasing): python-control 0.10's ``margin(frd(h, w))``, step by step
    (its smoothing spline through the samples, Brent's method on the spline for the -180 deg
    and the unity-gain crossings, the crossing nearest 0 dB / 0 deg taken), without
    importing python-control (~1 s); tests compare the two."""
    from scipy.interpolate import splev, splprep
    from scipy.optimize import brentq

    tck, _ = splprep(u=w, x=[h.real, h.imag], w=1.0 / (np.abs(h) + 0.001), s=0.0,
                     k=3 if w.size > 3 else w.size - 1)

    def resp(x: Any) -> Any:
        re, im = splev(x, tck, der=0)
        return re + 1.0j * im

    def arg(x: Any) -> Any:
        return np.angle(-resp(x))

    def mod(x: Any) -> Any:
        return np.abs(resp(x)) - 1

    idx = np.where(np.diff(np.sign(arg(w))))[0]
    idx = idx[np.real(resp(w[idx])) <= 0]
    w_180 = np.array([brentq(arg, w[i], w[i + 1]) for i in idx])
    idx = np.where(np.diff(np.sign(mod(w))))[0]
    wc = np.array([brentq(mod, w[i], w[i + 1]) for i in idx])
    with np.errstate(all="ignore"):    # |L| = 0 gives an infinite margin
        gms = 1.0 / np.abs(resp(w_180)) if w_180.size else np.zeros(0)
    pms = np.remainder(np.angle(resp(wc), deg=True), 360.0) - 180.0 if wc.size \
        else np.zeros(0)
    if gms.size and not np.isinf(gms).all():
        with np.errstate(all="ignore"):
            lg = np.abs(np.log(gms))
        i_g = int(np.flatnonzero(lg == np.min(lg))[0])
        gm, wpc = float(gms[i_g]), float(w_180[i_g])
    else:
        gm, wpc = math.inf, math.nan
    if pms.size:
        i_p = int(np.flatnonzero(np.abs(pms) == np.amin(np.abs(pms)))[0])
        pm, wgc = float(pms[i_p]), float(wc[i_p])
    else:
        pm, wgc = math.inf, math.nan
    return gm, pm, wpc, wgc


def grid_margins(h: np.ndarray, w: np.ndarray) -> tuple[float, float, float, float]:
    """``(gm, pm_deg, w_phase_crossover, w_gain_crossover)`` of a loop response sampled at
    ``w`` (rad/s), by linear interpolation in log w between samples: the smallest gain
    margin over the -180 deg crossings (absolute, as python-control) and the smallest phase
    margin over the unity-gain crossings; inf/NaN where there is no crossing."""
    lw = np.log(w)
    mag = np.log(np.abs(h))
    ph = np.unwrap(np.angle(h))
    gm, wpc = math.inf, math.nan
    q = (ph + math.pi) / (2 * math.pi)       # integer at every -180 + k 360 deg
    k = np.floor(q)
    for i in np.flatnonzero(k[1:] != k[:-1]):
        level = max(k[i], k[i + 1])
        f = (level - q[i]) / (q[i + 1] - q[i])
        g = math.exp(-(mag[i] + f * (mag[i + 1] - mag[i])))
        if abs(math.log(g)) < abs(math.log(gm)) if math.isfinite(gm) else True:
            gm, wpc = g, math.exp(lw[i] + f * (lw[i + 1] - lw[i]))
    pm, wgc = math.inf, math.nan
    for i in np.flatnonzero(np.sign(mag[1:]) != np.sign(mag[:-1])):
        f = -mag[i] / (mag[i + 1] - mag[i])
        phase = ph[i] + f * (ph[i + 1] - ph[i])
        m = (math.degrees(phase) + 180.0 + 180.0) % 360.0 - 180.0
        if m < pm:
            pm, wgc = m, math.exp(lw[i] + f * (lw[i + 1] - lw[i]))
    return gm, pm, wpc, wgc


#: model fields sampled log-normally (positive by nature) / normally by :func:`margin_sigma`
LOG_FIELDS = ("gain", "pole_freq_hz", "zero_freq_hz", "real_pole_rad_s", "lag_rad_s")
LIN_FIELDS = ("pole_damping", "zero_damping", "delay_s")


def margin_sigma(pm: PlantModel, loop: Mapping[str, Any], sigma: Mapping[str, Any],
                 rate_hz: float, *, samples: int = 200, seed: int = 0,
                 delay_max_s: float = 0.1) -> tuple[float, float]:
    """Standard uncertainty of a loop's gain margin (dB) and phase margin (deg) from the
    plant fit's uncertainties, by Monte Carlo.

    The design model (:meth:`PlantModel.design_model`) is drawn ``samples`` times: each
    field with a standard uncertainty in ``sigma`` (the plant entry's, ``labctl tf``'s fit)
    independently, log-normally with that relative uncertainty for the positive ones
    (``LOG_FIELDS``; the small-signal gain and the rest drag pole take the fitted gain's and
    real pole's relative uncertainty; a relative uncertainty above 1 is taken as 1), normally
    for the dampings and the delay (the delay kept within the fit's own bounds, ``[0,
    delay_max_s]``: ``labctl tf`` fits it below one period of its highest frequency, and an
    unidentified delay can come with a sigma of seconds). The fit's correlations are not
    stored with the plant, so they are left out.
    Margins by :func:`grid_margins`; a margin that is infinite in some draws (no crossing)
    gives NaN.

    Returns
    -------
    (float, float)
        Standard deviations of the gain margin, dB, and of the phase margin, deg; NaN when
        nothing has an uncertainty.
    """
    base = pm.design_model()
    rel = {}
    for k in LOG_FIELDS + LIN_FIELDS:
        sg, v = sigma.get(k), getattr(pm.model, k)
        if isinstance(sg, (int, float)) and math.isfinite(sg) and sg > 0 and (
                k in LIN_FIELDS or v > 0):
            # a fit that leaves a positive field unidentified (sigma above its value, e.g. a
            # lag at the fit's bound) draws it within a factor e per sigma, not beyond
            rel[k] = float(sg) if k in LIN_FIELDS else min(float(sg) / v, 1.0)
    if not rel:
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    w = _grid()
    w = w[w < math.pi * rate_hz]
    wf = TWO_PI * float(loop["d_filter_hz"])
    gms, pms = [], []
    for _ in range(samples):
        draw = {}
        for k, r in rel.items():
            v0 = getattr(base, k)
            if k in LIN_FIELDS:
                v = v0 + r * rng.standard_normal()
                draw[k] = min(max(v, 0.0), delay_max_s) if k == "delay_s" else v
            elif v0 > 0:
                draw[k] = v0 * math.exp(r * rng.standard_normal())
        h = loop_response(replace(base, **draw), float(loop["kp"]), float(loop["ki"]),
                          float(loop["kd"]), wf, rate_hz, w)
        gm, pm_deg, _, _ = grid_margins(h, w)
        gms.append(20 * math.log10(gm) if math.isfinite(gm) and gm > 0 else math.nan)
        pms.append(pm_deg if math.isfinite(pm_deg) else math.nan)
    g, p_ = np.asarray(gms), np.asarray(pms)
    return (float(np.std(g)) if np.all(np.isfinite(g)) else math.nan,
            float(np.std(p_)) if np.all(np.isfinite(p_)) else math.nan)


# ---------------------------------------------------------------------------- prediction

@dataclass
class Prediction:
    """A predicted step response on the device's loop (t from the start of the run)."""

    t: np.ndarray
    ref: np.ndarray
    theta: np.ndarray
    u: np.ndarray
    metrics: StepMetrics
    step_time_s: float


@functools.lru_cache(maxsize=64)
def _torsion_discrete(model: FrfModel, T: float) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                            float]:
    """ZOH state space of the unit-DC-gain torsional filter F(s) for a step T (read-only
    arrays, cached: a design predicts tens of steps on a few models)."""
    from scipy.linalg import expm

    wp = TWO_PI * model.pole_freq_hz
    zp = model.pole_damping
    if model.zero_freq_hz > 0:
        wz = TWO_PI * model.zero_freq_hz
        zz = model.zero_damping
        d0 = wp * wp / (wz * wz)
        # F = d0 + (b1 s + b0)/(s^2 + 2 zp wp s + wp^2)
        b1 = d0 * (2 * zz * wz - 2 * zp * wp)
        b0 = d0 * wz * wz - d0 * wp * wp
    else:
        d0, b1, b0 = 0.0, 0.0, wp * wp
    a = np.array([[0.0, 1.0], [-wp * wp, -2 * zp * wp]])
    b = np.array([[0.0], [1.0]])
    m = np.zeros((3, 3))
    m[:2, :2] = a
    m[:2, 2:] = b
    e = expm(m * T)
    out = e[:2, :2].copy(), e[:2, 2].copy(), np.array([b0, b1])
    for a_ in out:
        a_.setflags(write=False)
    return (*out, d0)


def _count_bound(ad: np.ndarray, bd: np.ndarray, cvec: np.ndarray, d0: float,
                 x: tuple[float, float], theta_r: float) -> tuple[float, float] | None:
    """``(y_inf, amp)`` of the torsional filter's output with its input held at
    ``theta_r`` from state ``x``: every later output is within ``amp`` of ``y_inf`` (the
    modal decomposition, each mode's magnitude never grows); None if a mode does not decay.
    """
    xi = np.linalg.solve(np.eye(2) - ad, bd * theta_r)
    lam, v = np.linalg.eig(ad)
    if not np.all(np.abs(lam) < 1.0):
        return None
    coef = (cvec @ v) * np.linalg.solve(v, np.asarray(x) - xi)
    return float(cvec @ xi + d0 * theta_r), float(np.sum(np.abs(coef)))


#: ticks of the loop law run ahead per check of a speculated rest (:func:`simulate_step`)
_REST_CHUNK = 1000


def simulate_step(pm: PlantModel, loop: Mapping[str, Any], step_rad: float, *,
                  pre_s: float = 0.5, hold_s: float = 10.0, theta0_counts: float = 0.5,
                  rest_shortcut: bool = True) -> Prediction:
    """Predict one step on the FPGA's loop: the device law tick by tick (docs/protocol.md,
    0x20: P on the error, clamped or back-calculated integral, filtered derivative on the
    measurement, dead-zone compensation, output limits), the encoder's floor quantisation,
    and the nonlinear rigid body with friction behind the drive lag and the torsional filter.

    Parameters
    ----------
    pm : PlantModel
    loop : mapping
        LoopSettings fields (missing ones take the device's power-up defaults).
    step_rad : float
        The step, rad, applied at ``pre_s``.
    theta0_counts : float
        Starting angle in counts (fraction: where within a count the rotor rests).
    rest_shortcut : bool
        Once the rotor sticks after the step, run only the loop law ahead on the count it
        stands on, and keep that if the plant provably stays put under those drives (below);
        else go on tick by tick. The same result, bit for bit (tested), in a fraction of the
        time: most of a 15 s hold is spent at rest.

    Returns
    -------
    Prediction

    Notes
    -----
    The rest shortcut's proof, from a tick where the rotor is stuck (w = 0) after the step
    (the reference constant): with the count held, the law's drives u_k are what it would
    compute; the lagged acceleration is a convex combination of its last value and A(u_k),
    so the rotor stays stuck while ``max(|acc|, |A(u_k)|) <= stiction`` (checked with a
    1e-9 relative margin, far above the rounding of the recursion); the angle then stands
    still and the torsional filter's output converges to ``y_inf`` within the sum of its
    modes' magnitudes ``amp`` (:func:`_count_bound`): the count holds if that interval,
    widened by 1e-6 count, lies inside it.
    """
    from drivers import LoopSettings

    cfg = asdict(LoopSettings(**{k: v for k, v in loop.items() if k in LOOP_FIELDS}))
    rest = {k: v for k, v in loop.items() if k in REST_FIELDS}
    rate = float(cfg["rate_hz"])
    T = 1.0 / rate
    ticks = int(round((pre_s + hold_s) * rate))
    cpr = pm.cpr
    to_rad = TWO_PI / cpr
    # plant pieces
    m = pm.model
    lag = math.exp(-m.lag_rad_s * T) if m.lag_rad_s > 0 else 0.0
    ad, bd, cvec, d0 = _torsion_discrete(m, T)
    au, aa = list(pm.accel_u), list(pm.accel)
    n_a = len(au)
    b1, b2, f0, fs = pm.drag1, pm.drag2, pm.coulomb, pm.stiction
    theta_r = theta0_counts * to_rad      # rigid-body angle
    w = 0.0
    stuck = True
    # torsional filter at rest at theta_r: x = -A^-1 B theta_r
    xs = -np.linalg.solve(np.array([[0.0, 1.0], [-(TWO_PI * m.pole_freq_hz) ** 2,
                                                   -2 * m.pole_damping * TWO_PI
                                                   * m.pole_freq_hz]]),
                          np.array([0.0, 1.0])) * theta_r
    x1, x2 = float(xs[0]), float(xs[1])
    a11, a12, a21, a22 = (float(v) for v in ad.ravel())
    g1, g2 = float(bd[0]), float(bd[1])
    c_0, c_1 = float(cvec[0]), float(cvec[1])
    acc = 0.0
    y0 = c_0 * x1 + c_1 * x2 + d0 * theta_r
    counts0 = math.floor(y0 / to_rad)
    step_c = round(step_rad / to_rad)
    # the device's own law, state at rest on counts0 (the reference steps have no slope)
    law = LoopLaw({**cfg, "kff_v": 0.0, **rest, "count_rad": to_rad}, counts0 * to_rad)
    tick = law.tick
    t_out = np.empty(ticks)
    ref_out = np.empty(ticks)
    th_out = np.empty(ticks)
    u_out = np.empty(ticks)
    n_pre = int(round(pre_s * rate))
    # the rest shortcut (Notes): off without finite drags (w = 0 must give net = acc)
    next_try = n_pre if rest_shortcut and math.isfinite(b1) and math.isfinite(b2) \
        else ticks
    a_arr, u_arr = np.asarray(aa, float), np.asarray(au, float)
    i = 0
    while i < ticks:
        y = c_0 * x1 + c_1 * x2 + d0 * theta_r
        counts = math.floor(y / to_rad)
        ref = (counts0 + (step_c if i >= n_pre else 0)) * to_rad
        theta = counts * to_rad
        if stuck and i >= next_try:
            done, next_try, law = _rest_ahead(
                law, i, ticks, ref, theta, counts, acc, fs, to_rad, u_arr, a_arr,
                _count_bound(ad, bd, cvec, d0, (x1, x2), theta_r), u_out)
            tick = law.tick
            if done:
                t_out[i:] = np.arange(i, ticks) * T
                ref_out[i:], th_out[i:] = ref, theta
                break
        u = tick(ref - theta, theta)
        t_out[i], ref_out[i], th_out[i], u_out[i] = i * T, ref, theta, u
        # plant over one tick, u held: lag, rigid body with friction, torsional filter
        j = bisect_right(au, u) - 1
        if j < 0:
            target = aa[0]
        elif j >= n_a - 1:
            target = aa[-1]
        else:
            target = aa[j] + (aa[j + 1] - aa[j]) * (u - au[j]) / (au[j + 1] - au[j])
        acc = target + (acc - target) * lag
        net = acc - b1 * w - b2 * w * abs(w)
        if stuck:
            if abs(net) > fs:
                stuck = False
                w = (net - math.copysign(f0, net)) * T
        else:
            w_new = w + (net - math.copysign(f0, w)) * T
            if w_new * w < 0 or w_new == 0.0:
                w_new = 0.0
                stuck = abs(net) <= fs
            w = w_new
        theta_r += w * T
        n1 = a11 * x1 + a12 * x2 + g1 * theta_r
        x2 = a21 * x1 + a22 * x2 + g2 * theta_r
        x1 = n1
        i += 1
    t0 = n_pre * T
    sel = t_out >= t0
    th = th_out - th_out[0]
    ref_rel = ref_out - ref_out[0]
    y0 = float(np.interp(t0, t_out, th))
    met = step_metrics(t_out[sel] - t0, th[sel] - y0, step_c * to_rad, u=u_out[sel], cpr=cpr)
    return Prediction(t_out, ref_rel, th, u_out, met, t0)


def _rest_ahead(law: LoopLaw, i: int, ticks: int, ref: float, theta: float, counts: int,
                acc: float, stiction: float, q: float, grid_u: np.ndarray,
                grid_a: np.ndarray, bound: tuple[float, float] | None, u_out: np.ndarray
                ) -> tuple[bool, int, LoopLaw]:
    """The rest shortcut of :func:`simulate_step` from tick ``i`` (rotor stuck): the law
    run ahead on the held count (until the settling law rests: then its u_bias to the end),
    its drives written to ``u_out[i:]``, checked chunk by chunk.

    Returns
    -------
    (bool, int, LoopLaw)
        Whether the rest held to the end; the next tick to try again; the law to go on
        with (the one run ahead if the rest held, else a copy of its state at ``i``).
    """
    import copy

    if bound is None:
        return False, ticks, law
    y_inf, amp = bound
    widen = amp * (1.0 + 1e-9) + 1e-6 * q
    if not (counts * q <= y_inf - widen and y_inf + widen < (counts + 1) * q):
        return False, i + 50, law          # still ringing near a count's edge: later
    saved = copy.copy(law)
    tick = law.tick
    peak = abs(acc)
    e = ref - theta
    start, size = i, 16     # short chunks first: a rotor about to move costs little
    while start < ticks:
        stop = min(start + size, ticks)
        size = min(2 * size, _REST_CHUNK)
        for j in range(start, stop):
            u_out[j] = tick(e, theta)
            if law.resting:
                # the settling law at rest on a count that holds gives u_bias every tick
                # after (drivers/looplaw.py: FINE, no nudge inside the band, no new target)
                u_out[j + 1:] = u_out[j]
                stop = ticks
                break
        # the ends of the static curve held, as the tick-by-tick plant holds them
        peak = max(peak, float(np.max(np.abs(np.interp(u_out[start:stop], grid_u,
                                                      grid_a)))))
        if not peak * (1.0 + 1e-9) <= stiction:
            return False, stop, saved      # a drive that may break the rotor away
        start = stop
    return True, ticks, law


# ---------------------------------------------------------------------------- the design

@dataclass(frozen=True)
class TuneParams:
    """What the design aims at (SI units, rad; u in units of u).

    Attributes
    ----------
    crossover_hz : float, optional
        Stated crossover; None: chosen by predicted settling from ``crossover_grid``
        (fractions of the torsional pole frequency).
    phase_margin_deg : float
        Phase margin at the crossover (design plant).
    min_gain_margin_db, min_phase_margin_deg : float
        Required over the whole robustness set.
    d_filter_ratio : float
        Derivative filter corner = this times the crossover.
    integral_ratio : float
        ki = kp w_c / this (integral candidate).
    resonance_shift : float
        Robustness set: torsional frequencies scaled by 1 -+ this.
    compensation : str
        "auto" (by prediction), or one of COMPENSATIONS.
    step_rad, pre_s, hold_s : float
        The step the prediction (and --verify) uses.
    friction_check : float
        Candidates are ranked on the predicted step with the friction as measured and with
        it scaled by this (a bearing that wears; 1: nominal only). The scaled step is
        simulated only where it can change the choice (:func:`design`).
    max_overshoot_pct, max_error_counts : float
        Targets of the predicted response.
    rate_hz, u_limit : float
        Loop rate and output limit |u|.
    """

    crossover_hz: float | None = None
    phase_margin_deg: float = 60.0
    min_gain_margin_db: float = 6.0
    min_phase_margin_deg: float = 30.0
    d_filter_ratio: float = 6.0
    integral_ratio: float = 8.0
    resonance_shift: float = 0.2
    compensation: str = "auto"
    step_rad: float = math.pi / 2
    pre_s: float = 0.5
    hold_s: float = 15.0
    friction_check: float = 2.0
    max_overshoot_pct: float = 10.0
    max_error_counts: float = 2.0
    rate_hz: float = 1000.0
    u_limit: float = 1.0
    crossover_grid: tuple[float, ...] = (0.03, 0.04, 0.05, 0.065, 0.08, 0.1, 0.13, 0.16)

    def validate(self) -> None:
        if self.compensation not in ("auto", *COMPENSATIONS):
            raise InputError(f"--compensation {self.compensation!r}: use auto, "
                             + ", ".join(COMPENSATIONS))
        if self.crossover_hz is not None and not (0 < self.crossover_hz < self.rate_hz / 20):
            raise InputError(f"--crossover {self.crossover_hz:g} Hz must be in (0, "
                             f"{self.rate_hz / 20:g}) Hz (20 loop ticks per period)")
        if not 10 <= self.phase_margin_deg <= 85:
            raise InputError(f"--phase-margin {self.phase_margin_deg:g} deg must be in "
                             "[10, 85] deg")
        if not (0 < self.u_limit <= 1):
            raise InputError(f"u limit {self.u_limit:g} must be in (0, 1]")
        if self.step_rad == 0 or not math.isfinite(self.step_rad):
            raise InputError("--step-deg must be a nonzero finite angle")
        if self.hold_s <= 0 or self.pre_s < 0:
            raise InputError("--hold must be > 0 s and --pre >= 0 s")


@dataclass
class Candidate:
    """One design: loop settings, margins over the robustness set, predicted response."""

    compensation: str
    crossover_hz: float
    loop: dict[str, Any]
    margins: Margins
    worst_gain_margin_db: float
    worst_phase_margin_deg: float
    robust_stable: bool
    prediction: Prediction | None = None
    robust_margins: list[dict[str, Any]] = field(default_factory=list)
    friction_check: StepMetrics | None = None

    def rank(self, params: TuneParams) -> tuple[int, int, float]:
        """Targets missed by the nominal prediction, then by the one with the friction scaled
        by ``params.friction_check`` (the tie-break), then the nominal settling time."""
        if self.prediction is None:
            return (99, 99, math.inf)
        a = score(self.prediction.metrics, params)
        b = score(self.friction_check, params) if self.friction_check else (0, 0.0)
        return (a[0], b[0], a[1])

    @property
    def meets_margins(self) -> bool:
        return self.robust_stable

    def summary(self) -> dict[str, Any]:
        out = {"compensation": self.compensation, "crossover_hz": self.crossover_hz,
               "loop": dict(self.loop), "gain_margin_db": self.margins.gain_margin_db,
               "phase_margin_deg": self.margins.phase_margin_deg,
               "phase_crossover_rad_s": self.margins.phase_crossover_rad_s,
               "gain_crossover_rad_s": self.margins.gain_crossover_rad_s,
               "worst_gain_margin_db": self.worst_gain_margin_db,
               "worst_phase_margin_deg": self.worst_phase_margin_deg,
               "robust_stable": self.robust_stable, "robust_margins": self.robust_margins}
        if self.prediction is not None:
            out["predicted"] = asdict(self.prediction.metrics)
        if self.friction_check is not None:
            out["predicted_friction_check"] = asdict(self.friction_check)
        return out


def score(m: StepMetrics, params: TuneParams) -> tuple[int, float]:
    """Ranking of a step response: (targets missed, settling time or a penalty)."""
    missed = int(not (m.overshoot_pct <= params.max_overshoot_pct))
    missed += int(not (abs(m.steady_state_error_counts) <= params.max_error_counts))
    settle = m.settling_time_s if math.isfinite(m.settling_time_s) else 1e3
    missed += int(not math.isfinite(m.settling_time_s))
    return missed, settle


def candidate(pm: PlantModel, params: TuneParams, wc_hz: float, compensation: str, *,
              fast: bool = False) -> Candidate | None:
    """Design one candidate at crossover ``wc_hz``; None if the PID cannot reach it.
    ``fast``: margins by :func:`grid_margins` (screening) instead of :func:`frd_margins`."""
    wc = TWO_PI * wc_hz
    wf = params.d_filter_ratio * wc
    model = pm.design_model()
    g = complex(model.response(wc_hz)[()]) * cmath.exp(-1j * wc * 0.5 / params.rate_hz)
    ratio = params.integral_ratio if compensation == "integral" else None
    gains = pid_for_crossover(g, wc, params.phase_margin_deg, d_filter=wf,
                              integral_ratio=ratio)
    if gains is None:
        return None
    kp, ki, kd = gains
    if compensation == "deadzone" and not pm.coulomb > 0:
        return None          # no friction measured: nothing for the settling law to cancel
    loop = {"rate_hz": params.rate_hz, "kp": kp, "ki": ki, "kd": kd,
            "d_filter_hz": wf / TWO_PI, "antiwindup": 1, "kaw": 0.0,
            "u_min": -params.u_limit, "u_max": params.u_limit, "deadzone": 0.0,
            "dz_band": 0.05, "kff_v": 0.0, "u_bias": 0.0}
    if compensation == "deadzone":
        loop.update(settle_law(pm, params.rate_hz))
    nominal = loop_margins(model, kp, ki, kd, wf, params.rate_hz, fast=fast)
    robust: list[dict[str, Any]] = []
    if not (nominal.stable and nominal.gain_margin_db >= params.min_gain_margin_db):
        return Candidate(compensation, wc_hz, loop, nominal, nominal.gain_margin_db,
                         nominal.phase_margin_deg, False)
    k_lo = pm.model.gain / pm.small_signal_gain
    for gs in sorted({k_lo, 1.0}):
        for rs in (1 - params.resonance_shift, 1.0, 1 + params.resonance_shift):
            mg = nominal if (gs, rs) == (1.0, 1.0) else loop_margins(
                pm.design_model(gs, rs), kp, ki, kd, wf, params.rate_hz, fast=fast)
            robust.append({"gain_scale": gs, "resonance_scale": rs, **asdict(mg)})
    worst_gm = min(r["gain_margin_db"] for r in robust)
    worst_pm = min(r["phase_margin_deg"] for r in robust)
    ok = all(r["stable"] for r in robust) and worst_gm >= params.min_gain_margin_db \
        and worst_pm >= params.min_phase_margin_deg
    return Candidate(compensation, wc_hz, loop, nominal, worst_gm, worst_pm, ok,
                     robust_margins=robust)


@dataclass
class Design:
    """Result of :func:`design`: the chosen candidate and every one considered."""

    chosen: Candidate
    candidates: list[Candidate]
    plant: PlantModel
    params: TuneParams
    notes: list[str] = field(default_factory=list)

    @property
    def loop(self) -> dict[str, Any]:
        return dict(self.chosen.loop)

    def controller_entry(self) -> dict[str, Any]:
        """The bench-state role ``controller``: the LoopSettings fields and the design."""
        c = self.chosen
        return {**{k: c.loop[k] for k in (*LOOP_FIELDS, *REST_FIELDS) if k in c.loop},
                "method": "labctl tune",
                "compensation": c.compensation, "crossover_hz": c.crossover_hz,
                "gain_margin_db": c.margins.gain_margin_db,
                "phase_margin_deg": c.margins.phase_margin_deg,
                "worst_gain_margin_db": c.worst_gain_margin_db,
                "worst_phase_margin_deg": c.worst_phase_margin_deg,
                "predicted": asdict(c.prediction.metrics) if c.prediction else None}

    def summary(self) -> dict[str, Any]:
        return {"chosen": self.chosen.summary(),
                "candidates": [{k: v for k, v in c.summary().items() if k != "robust_margins"}
                               for c in self.candidates],
                "plant_model": self.plant.describe(), "params": asdict(self.params),
                "notes": list(self.notes)}


def design(pm: PlantModel, params: TuneParams,
           progress: Callable[[str], None] | None = None) -> Design:
    """Design the controller: candidates over crossovers and compensations, margins over the
    robustness set, predicted steps; the best by :func:`score` among those with margins.

    Raises
    ------
    InputError
        No crossover gives the required margins (the message says what limits it).
    """
    params.validate()
    say = progress or (lambda _m: None)
    fp = pm.model.pole_freq_hz
    grid = (params.crossover_hz,) if params.crossover_hz else tuple(
        round(r * fp, 4) for r in params.crossover_grid)
    comps = COMPENSATIONS if params.compensation == "auto" else (params.compensation,)
    cands: list[Candidate] = []
    for comp in comps:
        for wc in grid:
            c = candidate(pm, params, wc, comp, fast=True)
            if c is None:
                continue
            if c.meets_margins:
                c.prediction = simulate_step(pm, c.loop, params.step_rad, pre_s=params.pre_s,
                                             hold_s=params.hold_s)
                m = c.prediction.metrics
                say(f"{comp} at {wc:g} Hz: predicted overshoot {m.overshoot_pct:.1f} %, "
                    f"settling {m.settling_time_s:.2f} s, error "
                    f"{m.steady_state_error_counts:.1f} counts")
            cands.append(c)
    usable = [c for c in cands if c.meets_margins and c.prediction is not None]
    if not usable:
        worst = max(cands, key=lambda c: c.worst_gain_margin_db, default=None)
        detail = (f"; best worst-case gain margin {worst.worst_gain_margin_db:.1f} dB at "
                  f"{worst.crossover_hz:g} Hz" if worst else "")
        raise InputError("no crossover meets the margins over the robustness set"
                         + detail, hint="lower --crossover or --phase-margin, or relax "
                         "--min-gain-margin")
    # the friction check only breaks ties among the candidates that miss the fewest targets
    # nominally (the rank's first key): no other can be chosen, whatever it would say, and
    # each check is a whole simulated step (~0.3 s)
    if params.friction_check > 1:
        fewest = min(score(c.prediction.metrics, params)[0]  # type: ignore[union-attr]
                     for c in usable)
        for c in usable:
            if score(c.prediction.metrics, params)[0] == fewest:  # type: ignore[union-attr]
                c.friction_check = simulate_step(
                    pm.scaled(friction=params.friction_check), c.loop, params.step_rad,
                    pre_s=params.pre_s, hold_s=params.hold_s).metrics
    best = min(usable, key=lambda c: c.rank(params))
    # the reported margins of the chosen design: python-control's margin algorithm
    final = candidate(pm, params, best.crossover_hz, best.compensation)
    if final is not None:
        final.prediction, final.friction_check = best.prediction, best.friction_check
        cands[cands.index(best)] = best = final
    notes = list(pm.notes)
    if score(best.prediction.metrics, params)[0]:   # type: ignore[union-attr]
        notes.append("no candidate is predicted to meet every target; the closest is stored")
    elif best.rank(params)[0]:
        notes.append(f"the design is predicted to miss a target with the friction x "
                     f"{params.friction_check:g}")
    return Design(best, cands, pm, params, notes)


def best_per_compensation(d: Design) -> dict[str, Candidate]:
    """The best predicted candidate of each compensation (what ``--choose measured`` runs)."""
    out: dict[str, Candidate] = {}
    for c in d.candidates:
        if c.prediction is None:
            continue
        cur = out.get(c.compensation)
        if cur is None or c.rank(d.params) < cur.rank(d.params):
            out[c.compensation] = c
    return out


def sweep_points_of(run_record: Any) -> dict[str, np.ndarray] | None:
    """The ``points`` stream (u, speed, steady) of a sweep run record, or None."""
    try:
        pts = run_record.data("points")
    except Exception:   # noqa: BLE001 - any unreadable sweep: the fallback A = K u
        return None
    if "u" not in pts or "speed" not in pts:
        return None
    return {k: np.asarray(pts[k]) for k in ("u", "speed", "steady") if k in pts}


def measured_rows(labels: Sequence[str], metrics: Sequence[StepMetrics]) -> list[dict[str, Any]]:
    """Rows of a comparison table (JSON-able)."""
    return [{"controller": lab, **asdict(m)} for lab, m in zip(labels, metrics, strict=True)]
