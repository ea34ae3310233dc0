"""The emulated bench's physics: ring doublet, actuators, sensors, film, rotor, encoder.

Everything is planted from the ``[emulator]`` section of the bench TOML (docs/bench.md,
"The emulator's physics", explains each choice and default). Conventions are those of docs/waves.md:
``x(t) = Re(X e^{iwt})``, actuator r at ``theta_r = 2 pi (r-1)/n`` drives
``g_r F_r cos(w t - phi_r - lag_r)`` (phasor ``g_r F_r e^{-i(phi_r + lag_r)}``),
``w(theta) = Re{A_f e^{i(wt - k theta)} + A_b e^{i(wt + k theta)}}`` in physical metres,
angles and torques positive toward +theta.

Model, in the order a drive signal travels:

* **Ring** (slow-phasor / envelope dynamics). The working doublet's two modes have shapes
  ``cos k(theta - psi)`` and ``sin k(theta - psi)`` (orientation psi), natural frequencies
  ``f_1 = f_0 - split/2``, ``f_2 = f_0 + split/2`` (plus an optional linear drift) and one Q.
  Mode j obeys ``x'' + 2 zeta w_j x' + w_j^2 x = b Re(Q_j e^{iwt})``; with
  ``x = Re(X e^{iwt})`` and X slow, ``X' = -lambda_j (X - X_ss)``,
  ``lambda_j = (w_j^2 - w^2 + 2 i zeta w_j w)/(2 i w + 2 zeta w_j)`` (~ ``zeta w_j - i(w_j - w)``
  near resonance: the modal time constant ``1/(zeta w_j)``) and
  ``X_ss = G_j Q_j``, ``G_j = g_m 2 zeta w_j^2/(w_j^2 - w^2 + 2 i zeta w_j w)`` (``-i g_m`` at
  resonance). It is discretised exactly for a drive held over each step:
  ``X(t + dt) = X_ss + (X - X_ss) e^{-lambda dt}``. ``Q_j`` is the T-normalised projection of
  the applied force phasors on the mode shape (``sqrt(2/n) sum_r cos k(theta_r - psi) p_r``),
  so with psi = 0, no split, at resonance ``(C, S) = -i g_m (T p)_{c,s}``: the plain modal
  model of :mod:`labctl.core.waves` times ``-i g_m`` (``g_m`` = ``ring.modal_gain_m``).
  The uniform mode (k = 0, own frequency and Q) follows the same envelope law with
  ``Q_0 = sqrt(1/n) sum p_r``. The k-1 and k+1 doublets are far from resonance, so they
  respond quasi-statically: ``(C_m, S_m) = c_m g_m (T_m p)``, ``c_m`` = ``ring.contamination``.
* **Sensors** above the actuators read the surface (all modes above) with a fixed per-sensor
  gain error and complex Gaussian noise of rms ``noise_m / sqrt(N)`` for an N-period capture
  (white noise: ``E|X_noise|^2 = 4 sigma^2 / M`` for M samples). The capture's signal part is
  the exact time average of the envelope over the capture window.
* **Film** (:func:`sim.film.film_forces`) and **levitation**: quasi-static gap
  ``F_L(h) = m g``. The film's vertical stiffness ``-dF_L/dh ~ 2 m g / h`` makes the rotor's
  heave mode ``sqrt(2 g / h)/(2 pi)`` ~ 70-160 Hz for h = 20-100 um, far above the 3.7 Hz
  torsional mode and the rotation, so the gap follows the wave amplitude at once. Below
  ``rotor.touchdown_gap_m`` the rotor rests on the stator: contact friction
  ``mu_c (m g - F_L) r_eff`` (Coulomb with sticking) acts on the disk.
* **Rotor**: two inertias. J1 (the disk, where the film's torque M, the viscous drag c1
  and the aerodynamic drag c2 act) is joined by a compliant hub (stiffness k_t, damping
  c_t) to J2 (bearing inner race, axle, encoder magnet), which carries the bearing's
  Coulomb friction c0 and breakaway torque (stiction). At steady speed w this is Eq. 29:
  ``c0 sign(w) + c1 w + c2 sign(w) w^2 = M``. The encoder reads the angle at the fraction
  beta along the (massless) hub compliance, ``theta_enc = (1 - beta) theta1 + beta theta2``:
  ``theta_enc/M = ((1-beta) J2 s^2 + c_t s + k_t) / (s^2 (J1 J2 s^2 + c_t J s + k_t J))``,
  a double integrator, the pole pair ``w_p^2 = k_t J/(J1 J2)`` and the zero pair
  ``w_z^2 = k_t/((1 - beta) J2)``: beta = 0 (collocated, encoder on the disk) puts the zeros
  below the poles (a notch then a peak), beta -> 1 (encoder on the hub) removes them, and
  in between they lie above the poles (peak, then attenuation, then the zeros). The
  default puts them above (8 Hz vs 3.7 Hz): the paper's "attenuated ... adding some phase
  delay" (docs/bench.md). ``torsion.*`` keys give the frequencies; J1, J2, k_t, c_t and beta
  follow. Integration: the linear part (k_t, c_t, c1) is discretised exactly for inputs held
  over each step (<= 1 ms, the loop's own zero-order hold); the film torque, c2 drag and
  the Coulomb frictions are inputs held over the step; sticking by the zero-crossing rule.
* **Encoder**: ``floor(theta_enc 2^bits / 2 pi)`` counts, multi-turn.

Stepping. :meth:`Plant._step_py` (with :meth:`Plant._update_film` and :meth:`Plant._rotor`)
is the specification of one step. The C kernel ``sim._plant`` (sim/_plant.c) performs the same
arithmetic in the same order, bit for bit (tests/test_plant_kernel.py), for N steps per call
with the inputs held: :meth:`Plant.step`, :meth:`Plant.steps`, :meth:`Plant.advance`,
:meth:`Plant.capture_iter` and :meth:`Plant.encoder_grid` use it when it is built and
:attr:`Plant.kernel` is on (:func:`kernel_available`; ``LABCTL_PLANT_KERNEL=0`` in the
environment turns it off for a process), else the Python steps. With the kernel on, the
position loop (sim.operations.loop_run) also runs its ticks in the kernel, many per call
(:attr:`Plant.loop_kernel`; the Python loop law of drivers/looplaw.py is the specification).
"""

from __future__ import annotations

import cmath
import functools
import math
import os
from collections.abc import Callable, Generator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from labctl.core.config import check_emulator
from labctl.core.errors import InputError
from labctl.core.waves import actuator_angles

G_ACCEL = 9.80665
#: largest physics step, s (the loop rate sets smaller ones)
MAX_DT = 1e-3
#: largest step while fast-forwarding idle time, s
IDLE_DT = 5e-3
#: grid of the last, partial step of :meth:`Plant.advance`, s
ADVANCE_GRID = 1e-5
#: longest stretch of emulated time a long operation steps in the kernel between two of its
#: yields (the points where the device may answer a request), s; an operation paced to the
#: wall clock yields after every step instead (sim.operations)
BATCH_S = 0.1

try:
    from sim._plant import PlantState as _StateBase

    _KERNEL_BUILT = True
except ImportError:  # not compiled: the same state as plain attributes, Python steps only
    _KERNEL_BUILT = False

    class _StateBase:  # type: ignore[no-redef]
        """Stand-in for ``sim._plant.PlantState`` (the attributes live in the instance)."""

        t: float
        th1: float
        w1: float
        th2: float
        w2: float
        gap: float
        torque: float
        contact_torque: float
        stuck1: bool
        stuck2: bool

#: new plants step with the C kernel when it is built (tests and benchmarks may switch it)
USE_KERNEL = os.environ.get("LABCTL_PLANT_KERNEL", "1") != "0"


def kernel_available() -> bool:
    """True when the compiled plant kernel ``sim._plant`` can be imported."""
    return _KERNEL_BUILT


@dataclass(frozen=True)
class PlantParams:
    """Every planted number of the plant, in SI units (built by :func:`plant_params`)."""

    n: int
    k: int
    r_in: float
    r_out: float
    nominal_freq: float
    gains: tuple[float, ...]
    lags: tuple[float, ...]                 # rad
    f1: float                               # Hz, first doublet mode at t = 0
    f2: float
    zeta: float
    psi: float                              # rad (mechanical)
    modal_gain: float                       # m
    fu: float
    zeta_u: float
    contamination: tuple[float, float]
    drift: float                            # Hz/s
    sensor_gains: tuple[float, ...]
    noise_m: float
    cpr: int
    amp_gain_v: float
    amp_v_max: float
    amp_a_per_v: float
    overcurrent_a: float
    mass: float
    inertia: float
    c0: float
    stiction: float
    c1: float
    c2: float
    theta0: float
    touchdown_gap: float
    contact_mu: float
    j1: float
    j2: float
    k_t: float
    c_t: float
    beta: float
    pole_freq: float
    pole_damping: float
    zero_freq: float
    mu_air: float
    p_a: float
    seed: int
    stator: dict[str, Any] = field(default_factory=dict)

    @property
    def zero_damping(self) -> float:
        """Damping ratio of the complex zero pair (0 if there is none)."""
        if self.beta >= 1.0:
            return 0.0
        return self.c_t / (2.0 * math.sqrt(self.k_t * (1.0 - self.beta) * self.j2))

    def describe(self) -> dict[str, Any]:
        """The planted parameters as plain JSON-able values."""
        out = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "stator"}
        out["zero_damping"] = self.zero_damping
        return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}


def plant_params(params: dict[str, Any], stator: dict[str, Any]) -> PlantParams:
    """Planted parameters from an ``EmulatorSpec.params`` dict (defaults filled by the
    schema) and the bench's ``[stator]`` table.

    Raises
    ------
    InputError
        From :func:`labctl.core.config.check_emulator`, the bench file's validator: a
        combination the schema cannot check key by key (e.g. a zero frequency the two-inertia
        model cannot produce, stiction below Coulomb friction).
    """
    check_emulator(params, stator)
    ring, sens, amp = params["ring"], params["sensors"], params["amplifiers"]
    rot, tor, film = params["rotor"], params["torsion"], params["film"]
    n = int(stator.get("n", 3))
    k = int(stator.get("k", 11))
    act = params.get("actuators", {})
    gains = tuple(float(g) for g in act.get("gains", [1.0] * n))
    lags = tuple(math.radians(float(x)) for x in act.get("phase_lags_deg", [0.0] * n))
    seed = int(params.get("seed", 0))
    f0 = float(stator.get("nominal_freq_Hz", 28000.0)) + ring["freq_offset_Hz"]
    f1, f2 = f0 - ring["split_Hz"] / 2.0, f0 + ring["split_Hz"] / 2.0
    rng = np.random.default_rng([seed, 1])
    sensor_gains = tuple(float(x) for x in 1.0 + ring_draw(rng, n) * sens["gain_error"])
    J = float(rot["inertia_kg_m2"])
    ratio = float(tor["inertia_ratio"])
    j1, j2 = J * (1.0 - ratio), J * ratio
    wp = 2.0 * math.pi * tor["pole_freq_Hz"]
    k_t = wp * wp * j1 * j2 / J
    c_t = 2.0 * tor["pole_damping"] * math.sqrt(k_t * j1 * j2 / J)
    fz = float(tor["zero_freq_Hz"])
    if fz == 0.0:
        beta = 1.0
    else:  # >= 0: check_emulator refused a zero the two-inertia model cannot produce
        wz = 2.0 * math.pi * fz
        beta = 1.0 - k_t / (wz * wz * j2)
    return PlantParams(
        n=n, k=k, r_in=float(stator.get("r_in_m", 0.05)), r_out=float(stator.get("r_out_m", 0.075)),
        nominal_freq=float(stator.get("nominal_freq_Hz", 28000.0)), gains=gains, lags=lags,
        f1=f1, f2=f2, zeta=0.5 / ring["q_factor"], psi=math.radians(ring["orientation_deg"]),
        modal_gain=float(ring["modal_gain_m"]), fu=float(ring["uniform_freq_Hz"]),
        zeta_u=0.5 / ring["uniform_q"],
        contamination=(float(ring["contamination"][0]), float(ring["contamination"][1])),
        drift=float(ring["drift_Hz_per_s"]), sensor_gains=sensor_gains,
        noise_m=float(sens["noise_m"]), cpr=1 << int(sens["encoder_bits"]),
        amp_gain_v=float(amp["gain_V"]), amp_v_max=float(amp["v_max_V"]),
        amp_a_per_v=float(amp["current_A_per_V"]), overcurrent_a=float(amp["overcurrent_A"]),
        mass=float(rot["mass_kg"]), inertia=J, c0=float(rot["c0_Nm"]),
        stiction=float(rot["stiction_Nm"]), c1=float(rot["c1_Nms"]), c2=float(rot["c2_Nms2"]),
        theta0=float(rot["initial_angle_rad"]), touchdown_gap=float(rot["touchdown_gap_m"]),
        contact_mu=float(rot["contact_friction"]), j1=j1, j2=j2, k_t=k_t, c_t=c_t, beta=beta,
        pole_freq=float(tor["pole_freq_Hz"]), pole_damping=float(tor["pole_damping"]),
        zero_freq=fz, mu_air=float(film["viscosity_Pa_s"]), p_a=float(film["ambient_Pa"]),
        seed=seed, stator=dict(stator))


def ring_draw(rng: np.random.Generator, n: int) -> np.ndarray:
    """n standard normal draws (one per sensor), the planted gain errors' shape."""
    return rng.standard_normal(n)


#: film tables are built at drive-frequency nodes this far apart (relative) and blended
#: linearly in between: the gap and torque are smooth in frequency (through the squeeze
#: number), so the blend's error is second order: levitated, ~1e-5 relative, up to 6e-4 at
#: the one P where the film model steps out of its solver table (tests/test_plant.py)
FILM_NODE_STEP = 0.01


class FilmTable:
    """Quasi-static gap and film torque as functions of the wave's squared amplitudes.

    Built (:meth:`build`) from :func:`sim.film.film_forces` (so a replacement of that function
    changes the plant) on a grid of ``P = |A_f|^2 + |A_b|^2`` (log-spaced) and gaps, for one
    drive frequency: for each P the equilibrium gap ``F_L(h, P) = m g`` (or touch-down), the
    torque per unit ``D = |A_f|^2 - |A_b|^2`` there, and the contact normal force.
    Forward and backward waves are assumed to add in the torque as ``D/P`` times the
    pure-forward torque at the same P: exact for the second-order surrogate and for pure
    travelling waves of either direction. :func:`film_table_at` gives the table at any
    frequency, blended from cached node tables.
    """

    N_P = 481
    LOG_P_MIN = math.log(1e-20)      # A_rms = 0.01 nm
    LOG_P_MAX = math.log(1e-8)       # A_rms = 100 um

    def __init__(self, freq_hz: float, gap: np.ndarray, torque_per_p: np.ndarray,
                 contact: np.ndarray, r_eff: float) -> None:
        self.freq = float(freq_hz)
        self.logp = _LOGP
        self.dlogp = _DLOGP
        # the three columns as the rows of one array: a blend is three array operations
        self._stack = np.vstack([np.asarray(gap, float), np.asarray(torque_per_p, float),
                                 np.asarray(contact, float)])
        self._arrays = (self._stack[0], self._stack[1], self._stack[2])
        self.r_eff = r_eff

    # lists: the plant's per-step Python lookup indexes them (faster than NumPy scalars);
    # made when first read: the kernel reads the arrays, and a frequency tracker blends a
    # new table every detector window
    @functools.cached_property
    def gap(self) -> list[float]:
        """Equilibrium gap per P node, m."""
        return self._arrays[0].tolist()

    @functools.cached_property
    def torque_per_p(self) -> list[float]:
        """Film torque per unit D per P node (torque = this * D), N m / m^2."""
        return self._arrays[1].tolist()

    @functools.cached_property
    def contact(self) -> list[float]:
        """Contact friction torque per P node, N m."""
        return self._arrays[2].tolist()

    @classmethod
    def build(cls, prm: PlantParams, freq_hz: float, n_gaps: int = 33,
              refine: int = 3) -> FilmTable:
        """Solve the gap equilibrium ``F_L(h, P) = m g`` on the P grid at ``freq_hz``.

        Lift falls with the gap at fixed P: each P's root is bracketed on ``n_gaps``
        log-spaced gaps (touch-down to 5 mm), interpolated log-linearly, then refined by
        ``refine`` regula-falsi steps on ``log F_L(log h)``, vectorised over P (one film
        evaluation of the 481 P each), and the torque is evaluated at the root: gap and
        torque within 2e-6 relative of a 4000-gap grid's (tests/test_plant.py checks 1e-5
        against 1000 gaps), in ~0.1 s; a 260-gap grid interpolated log-linearly took 0.27 s
        and was 8e-4 off in the gap, 2e-3 in the torque.
        """
        from sim.film import film_forces

        def forces(h: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            lift, torque = film_forces(amp[rows], 0.0, h, prm.stator, freq_hz=float(freq_hz),
                                       mu=prm.mu_air, p_a=prm.p_a)
            return np.asarray(lift, float), np.asarray(torque, float)

        logp = np.linspace(cls.LOG_P_MIN, cls.LOG_P_MAX, cls.N_P)
        amp = np.exp(logp / 2.0)
        gaps = np.geomspace(prm.touchdown_gap, 5e-3, n_gaps)
        lift, torque = film_forces(amp[:, None], 0.0, gaps[None, :], prm.stator,
                                   freq_hz=float(freq_hz), mu=prm.mu_air, p_a=prm.p_a)
        lift = np.asarray(lift, float)
        torque = np.asarray(torque, float)
        weight = prm.mass * G_ACCEL
        above = lift >= weight          # (P, h): lift enough at this gap (lift falls with h)
        h_eq = np.full(cls.N_P, gaps[-1])
        t_eq = torque[:, -1].copy()
        normal = np.zeros(cls.N_P)
        down = ~above[:, 0]             # touch-down: not enough lift even at contact
        h_eq[down], t_eq[down] = gaps[0], torque[down, 0]
        normal[down] = weight - lift[down, 0]
        rows = np.flatnonzero(above[:, 0] & ~above.all(axis=1))
        if rows.size:
            j = np.argmin(above[rows], axis=1)            # first gap without enough lift
            lw = math.log(weight)
            x0, x1 = np.log(gaps[j - 1]), np.log(gaps[j])
            f0 = np.log(lift[rows, j - 1]) - lw           # >= 0
            f1 = np.log(np.maximum(lift[rows, j], 1e-300)) - lw   # < 0
            x = x0 - f0 * (x1 - x0) / (f1 - f0)
            for _ in range(refine):
                fx = np.log(np.maximum(forces(np.exp(x), rows)[0], 1e-300)) - lw
                left = fx >= 0                            # the root is right of x
                x0, f0 = np.where(left, x, x0), np.where(left, fx, f0)
                x1, f1 = np.where(left, x1, x), np.where(left, f1, fx)
                x = np.where(f1 != f0, x0 - f0 * (x1 - x0) / (f1 - f0 + (f1 == f0)), x)
            h_eq[rows] = np.exp(x)
            t_eq[rows] = forces(h_eq[rows], rows)[1]
        r_eff = 2.0 / 3.0 * (prm.r_out ** 3 - prm.r_in ** 3) / (prm.r_out ** 2 - prm.r_in ** 2)
        return cls(freq_hz, h_eq, t_eq / np.exp(logp), prm.contact_mu * r_eff * normal, r_eff)

    @classmethod
    def blend(cls, a: FilmTable, b: FilmTable, freq_hz: float) -> FilmTable:
        """Linear interpolation in frequency between the tables ``a`` and ``b``."""
        w = (freq_hz - a.freq) / (b.freq - a.freq) if b.freq != a.freq else 0.0
        g, t, c = (1.0 - w) * a._stack + w * b._stack     # elementwise: row by row alike
        return cls(freq_hz, g, t, c, a.r_eff)

    def lookup(self, p: float) -> tuple[float, float, float]:
        """``(gap_m, torque per unit D (N m / m^2), contact friction torque N m)`` at P."""
        if p <= 1e-20:
            return self.gap[0], self.torque_per_p[0], self.contact[0]
        x = (math.log(p) - self.LOG_P_MIN) / self.dlogp
        if x >= self.N_P - 1:
            return self.gap[-1], self.torque_per_p[-1], self.contact[-1]
        i = int(x)
        w = x - i
        g, t, c = self.gap, self.torque_per_p, self.contact
        return (g[i] + w * (g[i + 1] - g[i]), t[i] + w * (t[i + 1] - t[i]),
                c[i] + w * (c[i + 1] - c[i]))


#: the film tables' grid of log P and its step (one for every table: read-only)
_LOGP = np.linspace(FilmTable.LOG_P_MIN, FilmTable.LOG_P_MAX, FilmTable.N_P)
_LOGP.flags.writeable = False
_DLOGP = float(_LOGP[1] - _LOGP[0])


#: rotor discretisations (Phi, Gamma) by rotor parameters and step (ns), process-wide
_ROTOR_CACHE: dict[tuple, tuple] = {}


def expm_small(a: np.ndarray) -> np.ndarray:
    """Matrix exponential of a small dense matrix: scaling and squaring with Taylor terms.

    Scaled to an infinity norm <= 1/2, 20 Taylor terms leave a truncation below 1e-25 of
    the scaled norm, so the result is exact to rounding times the 2^s squarings (agrees with
    ``scipy.linalg.expm`` to 1e-13 relative on the rotor's matrices, tests/test_plant.py).
    Here, not scipy's, because importing scipy.linalg costs each bench command ~0.4 s.
    """
    a = np.asarray(a, dtype=float)
    norm = float(np.max(np.sum(np.abs(a), axis=1))) if a.size else 0.0
    s = max(0, math.ceil(math.log2(norm / 0.5))) if norm > 0.5 else 0
    x = a / 2.0**s
    eye = np.eye(a.shape[0])
    out = eye.copy()
    for k in range(20, 0, -1):       # Horner: I + x/1 (I + x/2 (I + ... x/20))
        out = eye + (x @ out) / k
    for _ in range(s):
        out = out @ out
    return out


#: node tables, shared by every plant of this process with the same film-relevant
#: parameters (tests and benchmarks build many plants of one bench)
_NODE_TABLES: dict[tuple, FilmTable] = {}


#: the last parameters' film key, as (the parameters object, its key), replaced whole (a
#: frequency tracker asks for a new table every detector window, and the key sorts the
#: stator's table)
_last_film_key: tuple[Any, tuple] = (None, ())


def _film_key(prm: PlantParams) -> tuple:
    global _last_film_key
    last = _last_film_key
    if last[0] is prm:
        return last[1]
    st = prm.stator
    key = (prm.touchdown_gap, prm.mass, prm.mu_air, prm.p_a, prm.contact_mu, prm.r_in,
           prm.r_out, prm.nominal_freq, tuple(sorted((k, repr(v)) for k, v in st.items())))
    _last_film_key = (prm, key)
    return key


def film_table_at(prm: PlantParams, freq_hz: float) -> FilmTable:
    """The film table at ``freq_hz``: a blend of the node tables bracketing it (nodes at
    ``nominal_freq (1 + FILM_NODE_STEP)^n``, each built once per process)."""
    step = math.log1p(FILM_NODE_STEP)
    x = math.log(freq_hz / prm.nominal_freq) / step
    n = math.floor(x)
    key = _film_key(prm)
    nodes = []
    for m in (n, n + 1):
        f = prm.nominal_freq * math.exp(m * step)
        if m == 0:
            f = prm.nominal_freq
        node = _NODE_TABLES.get((key, m))
        if node is None:
            if len(_NODE_TABLES) > 256:
                _NODE_TABLES.clear()
            node = _NODE_TABLES[(key, m)] = FilmTable.build(prm, f)
        nodes.append(node)
    if x == n:
        return nodes[0]
    return FilmTable.blend(nodes[0], nodes[1], freq_hz)


#: rotor discretisations one plant keeps for its kernel (rows of sim._plant's ``mats``)
_KERNEL_MATS = 8
#: the kernel's film binding before the first (no film table is this)
_UNBOUND = object()
#: the stepped state (members of the kernel's base type)
_STEPPED = ("t", "th1", "w1", "th2", "w2", "gap", "torque", "contact_torque", "stuck1",
            "stuck2")


class Plant(_StateBase):
    """State and time stepping of the emulated bench's physics (not thread-safe).

    The device (:mod:`sim.fpga_device`) sets the actuator inputs with :meth:`set_inputs` (or
    interpolated modal forces with :meth:`set_modal_forces`) and the drive frequency with
    :meth:`set_frequency`, then advances time with :meth:`step` / :meth:`steps` /
    :meth:`advance`, reads the encoder with :meth:`encoder_counts` and integrates sensor
    captures with :meth:`capture`. :meth:`truth` is the ground truth for tests.

    The stepped state (``t``, ``th1``, ``w1``, ``th2``, ``w2``, ``stuck1``, ``stuck2``,
    ``gap``, ``torque``, ``contact_torque``) lives in the C base ``sim._plant.PlantState``
    when it is built, so the kernel reads it without Python attribute traffic; ``x`` (the
    envelopes) and ``q`` (the modal forces) stay Python objects.

    Parameters
    ----------
    prm : PlantParams
        The planted parameters.
    kernel : bool, optional
        Step with the C kernel (default :data:`USE_KERNEL`, and only if it is built). The
        attribute :attr:`kernel` may be switched at any time: both paths step the same state.
    """

    def __init__(self, prm: PlantParams, kernel: bool | None = None) -> None:
        self.prm = prm
        #: step with the C kernel (sim._plant); False: the Python specification
        self.kernel = _KERNEL_BUILT and (USE_KERNEL if kernel is None else bool(kernel))
        #: with :attr:`kernel` on, the position loop runs stretches of ticks in the kernel
        #: (sim.operations.loop_run); False: tick by tick in Python (the loop law of
        #: drivers.looplaw) around one kernel call per tick
        self.loop_kernel = True
        # the kernel's buffers (sim/_plant.c has the layouts): constants + film table (bound
        # per table), envelope coefficients (G, lambda, exp(-lambda dt), dt) for the
        # frequency _kfreq (NaN: recomputed every step, the ring drifts), rotor
        # discretisations by step in ns (-1: empty row)
        self._kfilm: object = _UNBOUND
        self._kfreq = math.nan if prm.drift else -1.0
        self._kcoef = np.full(19, math.nan)
        self._kmats = np.full((_KERNEL_MATS, 25), -1.0)
        self._kmat_next = 0
        n, k = prm.n, prm.k
        th = actuator_angles(n)
        a, b = math.sqrt(2.0 / n), math.sqrt(1.0 / n)
        kp = k * prm.psi
        rows = [a * np.cos(k * th - kp), a * np.sin(k * th - kp), np.full(n, b)]
        for m in (k - 1, k + 1):
            rows += [a * np.cos(m * th), a * np.sin(m * th)]
        applied = np.asarray(prm.gains) * np.exp(-1j * np.asarray(prm.lags))
        #: actuator inputs -> modal forces (mode 1, mode 2, uniform, c/s of k-1, c/s of k+1)
        self.force_matrix = np.vstack(rows) * applied[None, :]
        self._force3 = self.force_matrix[:3]      # modes 1, 2, uniform (set_inputs, per step)
        self._cos_kpsi, self._sin_kpsi = math.cos(kp), math.sin(kp)
        self._th = th
        #: the mode shapes at the sensors (cos/sin of k, k-1, k+1 times theta_r): constants
        #: of every capture (sensor_phasors)
        self._sensor_trig = list(zip(*(f(m * th).tolist() for m in (k, k - 1, k + 1)
                                       for f in (np.cos, np.sin)), strict=True))
        self._sensor_gains = np.asarray(prm.sensor_gains)
        self.rng = np.random.default_rng([prm.seed, 2])
        self.t = 0.0
        self.freq = 0.0
        self.inputs = np.zeros(n, complex)    # actuator input phasors (after amplifiers)
        self.q = (0j, 0j, 0j)                 # modal forces of modes 1, 2, uniform
        self.x = [0j, 0j, 0j]                 # envelopes of modes 1, 2, uniform (m)
        self.th1 = self.th2 = prm.theta0
        self.w1 = self.w2 = 0.0
        self.stuck1 = False                   # disk held by contact friction
        self.stuck2 = True                    # bearing stuck (starts at rest)
        self.encoder_ok = True
        self._film: FilmTable | None = None
        self._coef: tuple | None = None       # per-frequency envelope coefficients
        self._coef_key: tuple[float, float] | None = None
        self._rotor_dt = -1.0
        self._advance_carry = 0.0             # s of advance() not yet stepped (< 5 us)
        self._rotor_mats: tuple = ()
        self.gap = prm.touchdown_gap
        self.torque = 0.0
        self.contact_torque = 0.0
        #: a device function called whenever plant time passes ``hook_next`` (then every
        #: ``hook_period`` s): the FPGA's frequency tracker; None: none
        self.hook: Callable[[], None] | None = None
        self.hook_period = 0.0
        self.hook_next = math.inf
        self._update_film()

    # the stepped state lives in the C base type, outside __dict__: copies and pickles carry
    # it explicitly, and a copy binds its own kernel buffers on its first step
    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_stepped"] = {k: getattr(self, k) for k in _STEPPED}
        state["_kfilm"] = None
        state["hook"] = None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        state = dict(state)
        stepped = state.pop("_stepped")
        self.__dict__.update(state)
        for k, v in stepped.items():
            setattr(self, k, v)
        self._kfilm = _UNBOUND

    # ------------------------------------------------------------------ inputs

    def set_hook(self, fn: Callable[[], None] | None, period_s: float = 0.0) -> None:
        """Call ``fn()`` every ``period_s`` of plant time from now (after the step that
        reaches it; None removes it). Steps then stop at the hook's times."""
        self.hook = fn
        self.hook_period = float(period_s)
        self.hook_next = self.t + period_s if fn is not None else math.inf

    def _run_hook(self) -> None:
        if self.hook is not None and self.t >= self.hook_next - 1e-12:
            nxt = self.hook_next + self.hook_period
            self.hook_next = nxt if nxt > self.t else self.t + self.hook_period
            self.hook()

    def set_frequency(self, freq_hz: float) -> None:
        """Drive frequency (phase-continuous: the envelopes carry over), Hz."""
        self.freq = float(freq_hz)
        self._coef_key = None
        if self.freq > 0 and (self._film is None or self._film.freq != self.freq):
            self._film = film_table_at(self.prm, self.freq)

    def prepare_film(self, freq_hz: float) -> None:
        """Build (or find cached) the film tables around ``freq_hz``: the first drive at
        that frequency then costs nothing."""
        film_table_at(self.prm, freq_hz * (1.0 + 0.5 * FILM_NODE_STEP))

    def modal_forces(self, inputs: Any) -> np.ndarray:
        """Modal forces (7 complex: modes 1, 2, uniform, k-1 c/s, k+1 c/s) of actuator
        input phasors (fractions of full scale, after the amplifiers)."""
        return self.force_matrix @ np.asarray(inputs, complex)

    def set_inputs(self, inputs: Any) -> None:
        """Actuator input phasors ``a_r e^{-i phi_r}`` actually reaching the actuators."""
        self.inputs = np.asarray(inputs, complex).copy()
        q = (self._force3 @ self.inputs).tolist()
        self.q = (q[0], q[1], q[2])

    def set_modal_forces(self, q1: complex, q2: complex, q0: complex, inputs: Any = None
                         ) -> None:
        """Fast path for the loop: modal forces already interpolated (``inputs`` for the
        contamination modes, if known)."""
        self.q = (q1, q2, q0)
        if inputs is not None:
            self.inputs = inputs

    # ------------------------------------------------------------------ dynamics

    def _coefficients(self, dt: float) -> tuple:
        """(G_j, exp(-lambda_j dt)) for the three envelope modes at the present frequency."""
        prm = self.prm
        if not prm.drift and self._coef_key is not None and self._coef_key[0] == dt:
            return self._coef  # type: ignore[return-value]
        shift = prm.drift * self.t
        key = (dt, round(shift, 6) if prm.drift else 0.0)
        if key == self._coef_key:
            return self._coef  # type: ignore[return-value]
        w = 2.0 * math.pi * self.freq
        out = []
        for f, z in ((prm.f1 + shift, prm.zeta), (prm.f2 + shift, prm.zeta),
                     (prm.fu + shift, prm.zeta_u)):
            wj = 2.0 * math.pi * f
            den = wj * wj - w * w + 2j * z * wj * w
            g = prm.modal_gain * 2.0 * z * wj * wj / den
            lam = den / (2j * w + 2.0 * z * wj)
            out.append((g, cmath.exp(-lam * dt), lam))
        self._coef = tuple(out)
        self._coef_key = key
        return self._coef

    def _update_film(self) -> None:
        x1, x2 = self.x[0], self.x[1]
        p = 0.5 * (x1.real * x1.real + x1.imag * x1.imag + x2.real * x2.real
                   + x2.imag * x2.imag)
        d = (x1 * x2.conjugate()).imag
        if self._film is None:
            self.gap, self.torque, self.contact_torque = self.prm.touchdown_gap, 0.0, 0.0
            if p > 0:
                self._film = film_table_at(self.prm, self.freq or self.prm.nominal_freq)
            else:
                # no wave at all: resting on the stator with the full weight
                r_eff = 2.0 / 3.0 * (self.prm.r_out ** 3 - self.prm.r_in ** 3) / (
                    self.prm.r_out ** 2 - self.prm.r_in ** 2)
                self.contact_torque = self.prm.contact_mu * self.prm.mass * G_ACCEL * r_eff
                return
        ft = self._film
        if p <= 1e-20:
            self.gap, self.torque, self.contact_torque = ft.gap[0], 0.0, ft.contact[0]
            return
        x = (math.log(p) - ft.LOG_P_MIN) / ft.dlogp
        if x >= ft.N_P - 1:
            gap, tp, contact = ft.lookup(p)
            self.gap, self.torque, self.contact_torque = gap, tp * d, contact
            return
        i = int(x)
        w = x - i
        g, t, c = ft.gap, ft.torque_per_p, ft.contact
        self.gap = g[i] + w * (g[i + 1] - g[i])
        self.torque = (t[i] + w * (t[i + 1] - t[i])) * d
        self.contact_torque = c[i] + w * (c[i + 1] - c[i])

    def step(self, dt: float) -> None:
        """Advance everything by ``dt`` s (<= :data:`MAX_DT`, or <= :data:`IDLE_DT` when the
        drive is constant) with the inputs held: :meth:`_step_py`, in the C kernel when
        :attr:`kernel` is on."""
        self.steps(dt, 1)

    def steps(self, dt: float, n: int) -> None:
        """``n`` steps of ``dt`` s with the inputs held (``n`` times :meth:`step`, one kernel
        call)."""
        # the common case first: kernel bound to this film and frequency, rotor
        # discretisation at hand (-1: it is not)
        if (self.hook is None and self.kernel and self._kfilm is self._film
                and self._kfreq == self.freq
                and self._krun(self.x, self.q, dt, n, self.freq > 0.0) >= 0):
            return
        self._kernel_run(dt, n)

    def _kernel_run(self, dt: float, n: int, acc: np.ndarray | None = None,
                    inputs: np.ndarray | None = None, enc: np.ndarray | None = None) -> None:
        """:meth:`steps` through whatever the kernel needs first (film binding, envelope
        coefficients, rotor discretisation), or the Python steps when it is off.

        ``acc``/``inputs``: the capture accumulators of :meth:`capture_iter` (float64,
        ``a1, a2, a0`` then the inputs' sum; the inputs as float64); ``enc``: the encoder
        angle after each step (rad, >= n float64).
        """
        if self.hook is not None:
            i = 0
            while i < n:
                m = n - i if self.hook is None else \
                    min(n - i, max(1, math.ceil((self.hook_next - self.t) / dt - 1e-9)))
                self._kernel_steps(dt, m, acc, inputs, None if enc is None else enc[i:i + m])
                i += m
                self._run_hook()
            return
        self._kernel_steps(dt, n, acc, inputs, enc)

    def _kernel_steps(self, dt: float, n: int, acc: np.ndarray | None = None,
                      inputs: np.ndarray | None = None, enc: np.ndarray | None = None
                      ) -> None:
        """:meth:`_kernel_run` without the hook."""
        if not self.kernel or (self.freq > 0.0 and self._film is None):
            if acc is not None or enc is not None:
                raise RuntimeError("capture accumulators and angle records need the kernel")
            for _ in range(n):
                self._step_py(dt)
            return
        if self.freq > 0.0 and self.prm.drift:
            # the coefficients follow the drifting ring: recomputed (in Python, as the
            # specification keys them) before every step
            if self._kfilm is not self._film:
                self._kbind_film()
            for i in range(n):
                self._kset_coef(self._coefficients(dt), dt)
                self._krun_mats(dt, 1, acc, inputs, None if enc is None else enc[i:i + 1])
            return
        self._kernel_prepare(dt)
        self._krun_mats(dt, n, acc, inputs, enc)

    def _kernel_prepare(self, dt: float) -> None:
        """Bind the kernel to the present film table and hand it the envelope coefficients
        of the present frequency (G and lambda; it computes ``exp(-lambda dt)`` for any
        step itself, as :meth:`_coefficients`)."""
        if self._kfilm is not self._film:
            self._kbind_film()
        if not self.prm.drift and self._kfreq != self.freq:
            if self.freq > 0.0:
                self._kset_coef(self._coefficients(dt), dt)
            self._kfreq = self.freq

    def loop_prepare(self, dt: float) -> None:
        """Ready the kernel for loop ticks of steps ``dt`` (s): the film binding and the
        envelope coefficients, as :meth:`steps` checks them before a kernel call
        (sim.operations.loop_run's kernel stretches; a rotor discretisation the kernel lacks
        it reports, and :meth:`_kadd_mats` supplies it)."""
        if self._kfilm is not self._film or self._kfreq != self.freq:
            self._kernel_prepare(dt)

    @property
    def batches(self) -> bool:
        """Multi-step kernel calls reproduce the Python steps (:meth:`encoder_grid`): the
        kernel is on and the ring does not drift (its coefficients then change with t)."""
        return (self.kernel and not self.prm.drift and self.hook is None
                and not (self.freq > 0.0 and self._film is None))

    def _krun_mats(self, dt: float, n: int, acc: np.ndarray | None,
                   inputs: np.ndarray | None, enc: np.ndarray | None) -> None:
        """One kernel call; the rotor discretisation for ``dt`` supplied if it lacks it."""
        ring = self.freq > 0.0
        if self._krun(self.x, self.q, dt, n, ring, acc, inputs, enc) < 0:
            self._kadd_mats(dt)
            self._krun(self.x, self.q, dt, n, ring, acc, inputs, enc)

    def _kbind_film(self) -> None:
        """Bind the kernel to the present film table (constants + its three columns)."""
        prm, ft = self.prm, self._film
        head = [prm.k_t, prm.c_t, prm.c1, prm.c2, prm.c0, prm.stiction, prm.beta]
        if ft is None:               # no drive yet: the rotor only (contact friction held)
            cfg = np.array(head + [0.0, 1.0, 0.0])
        else:
            cfg = np.concatenate([head + [ft.LOG_P_MIN, ft.dlogp, float(ft.N_P)],
                                  *ft._arrays])
        self._kcfg = cfg             # the kernel holds its buffer; kept alive here too
        self._kbind(cfg, self._kcoef, self._kmats)
        self._kfilm = ft

    def _kset_coef(self, coef: tuple, dt: float) -> None:
        """Hand :meth:`_coefficients` (computed for ``dt``) to the kernel."""
        c = self._kcoef
        for j, (g, e, lam) in enumerate(coef):
            c[6 * j:6 * j + 6] = (g.real, g.imag, lam.real, lam.imag, e.real, e.imag)
        c[18] = dt

    def _kadd_mats(self, dt: float) -> None:
        """Hand the rotor discretisation for ``dt`` (:meth:`_rotor_matrices`) to the kernel,
        in place of the oldest one it has."""
        phi, gam = self._rotor_matrices(dt)
        row = self._kmats[self._kmat_next]
        row[0] = round(dt * 1e9)     # the key of _rotor_matrices, matched in the kernel
        row[1:17] = phi
        row[17:25] = gam
        self._kmat_next = (self._kmat_next + 1) % _KERNEL_MATS

    def _step_py(self, dt: float) -> None:
        """One step of ``dt`` s with the inputs held: the specification of :meth:`step`
        (exact envelope update, film lookup, rotor step, time)."""
        if self.freq > 0.0:
            (g1, e1, _), (g2, e2, _), (g0, e0, _) = self._coefficients(dt)
            q1, q2, q0 = self.q
            x = self.x
            s1, s2, s0 = g1 * q1, g2 * q2, g0 * q0
            x[0] = s1 + (x[0] - s1) * e1
            x[1] = s2 + (x[1] - s2) * e2
            x[2] = s0 + (x[2] - s0) * e0
            self._update_film()
        self._rotor(dt, self.torque, self.contact_torque)
        self.t += dt

    def _rotor_matrices(self, dt: float) -> tuple:
        """Exact zero-order-hold discretisation of the linear two-inertia rotor for ``dt``.

        State ``(theta1, w1, theta2, w2)``; the linear part holds the hub spring k_t, its
        damping c_t and the disk's viscous drag c1; inputs are the torques on the disk
        (film, c2 drag, contact friction) and on the hub (bearing friction), held over the
        step. Returns the 16 entries of Phi and the 8 of Gamma as flat float tuples.
        """
        if dt == self._rotor_dt:
            return self._rotor_mats
        prm = self.prm
        # keyed by the step in whole nanoseconds: steps that differ by rounding (t_next - t)
        # share one discretisation (the step is then exact to 0.5 ns), and plants of one
        # rotor share them all (tests build hundreds)
        key = (prm.j1, prm.j2, prm.k_t, prm.c_t, prm.c1, round(dt * 1e9))
        out = _ROTOR_CACHE.get(key)
        if out is None:
            j1, j2, k, c = prm.j1, prm.j2, prm.k_t, prm.c_t
            m = np.zeros((6, 6))
            m[0, 1] = m[2, 3] = 1.0
            m[1, :4] = [-k / j1, -(c + prm.c1) / j1, k / j1, c / j1]
            m[3, :4] = [k / j2, c / j2, -k / j2, -c / j2]
            m[1, 4] = 1.0 / j1
            m[3, 5] = 1.0 / j2
            e = expm_small(m * (key[-1] * 1e-9))
            out = (tuple(float(v) for v in e[:4, :4].ravel()),
                   tuple(float(v) for v in e[:4, 4:].ravel()))
            if len(_ROTOR_CACHE) > 4096:
                _ROTOR_CACHE.clear()
            _ROTOR_CACHE[key] = out
        self._rotor_dt, self._rotor_mats = dt, out
        return out

    def _rotor(self, dt: float, m: float, contact: float) -> None:
        """One step of the rotor: film torque ``m`` on the disk, contact friction torque
        ``contact`` (> 0 when touched down), bearing friction on the hub.

        Sticking (Coulomb friction with breakaway): a held inertia gets the input that
        cancels its acceleration at the start of the step and is put back in place after
        it; a moving one whose speed changes sign within the step stops there.
        """
        prm = self.prm
        phi, gam = self._rotor_matrices(dt)
        th1, w1, th2, w2 = self.th1, self.w1, self.th2, self.w2
        spring = prm.k_t * (th1 - th2) + prm.c_t * (w1 - w2)
        # disk: film torque and c2 drag as held inputs (c1 and the hub are in Phi)
        u1 = m - prm.c2 * w1 * abs(w1)
        hold1 = False
        if contact > 0.0:
            if self.stuck1 or w1 == 0.0:
                net = u1 - spring - prm.c1 * w1
                if abs(net) <= contact:
                    hold1 = True
                    u1 = spring + prm.c1 * w1
                else:
                    self.stuck1 = False
                    u1 -= math.copysign(contact, net)
            else:
                u1 -= math.copysign(contact, w1)
        else:
            self.stuck1 = False
        # hub: bearing Coulomb friction, breakaway torque
        hold2 = False
        if self.stuck2 or w2 == 0.0:
            if abs(spring) <= prm.stiction:
                hold2 = True
                u2 = -spring
            else:
                self.stuck2 = False
                u2 = -math.copysign(prm.c0, spring)
        else:
            u2 = -math.copysign(prm.c0, w2)
        n1 = phi[0] * th1 + phi[1] * w1 + phi[2] * th2 + phi[3] * w2 + gam[0] * u1 + gam[1] * u2
        v1 = phi[4] * th1 + phi[5] * w1 + phi[6] * th2 + phi[7] * w2 + gam[2] * u1 + gam[3] * u2
        n2 = phi[8] * th1 + phi[9] * w1 + phi[10] * th2 + phi[11] * w2 + gam[4] * u1 + gam[5] * u2
        v2 = (phi[12] * th1 + phi[13] * w1 + phi[14] * th2 + phi[15] * w2 + gam[6] * u1
              + gam[7] * u2)
        if hold1:
            n1, v1 = th1, 0.0
            self.stuck1 = True
        elif contact > 0.0 and w1 != 0.0 and v1 * w1 < 0.0 and abs(
                m - prm.k_t * (n1 - n2) - prm.c_t * (v1 - v2)) <= contact:
            v1 = 0.0
            self.stuck1 = True
        if hold2:
            n2, v2 = th2, 0.0
            self.stuck2 = True
        elif w2 != 0.0 and v2 * w2 < 0.0 and abs(
                prm.k_t * (n1 - n2) + prm.c_t * v1) <= prm.stiction:
            v2 = 0.0                  # friction stopped it within the step and holds it
            self.stuck2 = True
        else:
            self.stuck2 = False
        self.th1, self.w1, self.th2, self.w2 = n1, v1, n2, v2

    def advance(self, duration: float, max_dt: float = MAX_DT) -> None:
        """Advance by ``duration`` s with the inputs held, in steps of at most ``max_dt``."""
        duration += self._advance_carry
        self._advance_carry = 0.0
        if duration <= 0:
            self._advance_carry = duration
            return
        # whole steps of max_dt, then the rest on a 10 us grid (the sub-grid part carries
        # over to the next call): arbitrary idle intervals reuse a few hundred rotor
        # discretisations instead of computing one each (a matrix exponential, ~0.2 ms)
        n = math.floor(duration / max_dt + 1e-9)
        if n:
            self.steps(max_dt, n)
        rest = duration - n * max_dt
        q = round(rest / ADVANCE_GRID) * ADVANCE_GRID
        if q > 0:
            self.step(q)
        self._advance_carry = rest - q

    # ------------------------------------------------------------------ readings

    @property
    def encoder_angle(self) -> float:
        """Angle the encoder reads (rad, +theta positive): ``(1-beta) theta1 + beta theta2``."""
        b = self.prm.beta
        return (1.0 - b) * self.th1 + b * self.th2

    def encoder_counts(self) -> int:
        """Encoder reading, multi-turn counts: ``floor(theta_enc cpr / 2 pi)``."""
        return math.floor(self.encoder_angle * self.prm.cpr / (2.0 * math.pi))

    def surface(self, x: tuple[complex, complex, complex] | None = None,
                inputs: Any = None) -> tuple[complex, complex, complex, np.ndarray]:
        """Physical (C, S) of the k doublet, the uniform amplitude and the contamination
        (C, S) of k-1 and k+1 (array of 4), for envelopes ``x`` and actuator ``inputs``."""
        x1, x2, x0 = self.x if x is None else x
        c, s = self._cos_kpsi, self._sin_kpsi
        C = x1 * c - x2 * s
        S = x1 * s + x2 * c
        q = self.modal_forces(self.inputs if inputs is None else inputs).tolist()
        cm, g = self.prm.contamination, self.prm.modal_gain
        # Python complex arithmetic: the same products as NumPy's, without its per-scalar cost
        cont = np.array([g * (cm[0] * q[3]), g * (cm[0] * q[4]), g * (cm[1] * q[5]),
                         g * (cm[1] * q[6])])
        return C, S, x0, cont

    def sensor_phasors(self, C: complex, S: complex, x0: complex, cont: np.ndarray
                       ) -> np.ndarray:
        """Noise-free surface phasors at the sensors (above the actuators), m."""
        c0, c1, c2, c3 = cont.tolist()
        # per sensor in Python complex arithmetic: the same products and sums, in the same
        # order, as the NumPy expression over the sensors, without its per-operation cost
        return np.array([C * ck + S * sk + x0 + c0 * cm + c1 * sm + c2 * cp + c3 * sp
                         for ck, sk, cm, sm, cp, sp in self._sensor_trig])

    def capture(self, n_periods: int, max_dt: float = MAX_DT) -> np.ndarray:
        """Integrate one sensor capture of ``n_periods`` drive periods (advancing time).

        Returns the complex amplitudes ``X_r = (2/M) sum_j x_r(t_j) e^{-i w t_j}`` of the n
        sensors (m): the exact time average of the envelope over the window (a drive held
        over each step), through the sensor gains, plus complex Gaussian noise with
        ``E|X_noise|^2 = noise_m^2 / n_periods`` (white sensor noise).
        """
        it = self.capture_iter(n_periods, max_dt)
        while True:
            try:
                next(it)
            except StopIteration as stop:
                return stop.value

    def capture_iter(self, n_periods: int, max_dt: float = MAX_DT,
                     before_step: Callable[[], None] | None = None,
                     held: Callable[[], bool] | None = None
                     ) -> Generator[None, None, np.ndarray]:
        """Generator form of :meth:`capture`: yields after every physics step (in the kernel:
        after every batch of steps, at most :data:`BATCH_S` of them), returns the sensor
        phasors. ``before_step()`` is called before each step (the device's ramps);
        ``held()`` (optional) is True while ``before_step`` would change nothing (no ramp
        running): the steps then run in batches without it."""
        if self.freq <= 0:
            raise InputError("sensor capture without a drive frequency")
        duration = n_periods / self.freq
        n = max(1, math.ceil(duration / max_dt - 1e-9))
        dt = duration / n
        if not self.kernel or self._film is None:
            sums = yield from self._capture_steps_py(n, dt, before_step)
            return self._capture_result(sums, duration, n_periods)
        # the accumulators of _capture_steps_py as float64: a1, a2, a0, then the inputs' sum
        acc = np.zeros(6 + 2 * self.prm.n)
        batch = max(1, int(BATCH_S / dt))
        i = 0
        while i < n:
            if before_step is None or (held is not None and held()):
                m = min(batch, n - i)
            else:
                before_step()
                m = 1
            inputs = np.ascontiguousarray(self.inputs, complex).view(np.float64)
            self._kernel_run(dt, m, acc, inputs)
            i += m
            yield
        a = acc[:6].view(complex)
        sums = (complex(a[0]), complex(a[1]), complex(a[2]), acc[6:].view(complex))
        return self._capture_result(sums, duration, n_periods)

    def _capture_steps_py(self, n: int, dt: float, before_step: Callable[[], None] | None
                          ) -> Generator[None, None, tuple]:
        """The specification of a capture's steps: ``n`` steps of ``dt`` (a yield after each),
        accumulating the exact time integrals of the envelopes and of the inputs; returns
        ``(a1, a2, a0, acc_in)``."""
        a1 = a2 = a0 = 0j
        acc_in = np.zeros(self.prm.n, complex)
        for _ in range(n):
            if before_step is not None:
                before_step()
            (g1, e1, l1), (g2, e2, l2), (g0, e0, l0) = self._coefficients(dt)
            q1, q2, q0 = self.q
            x1, x2, x0 = self.x
            # int_0^dt (s + (x - s) e^{-lam t}) dt = s dt + (x - s)(1 - e^{-lam dt})/lam
            s1, s2, s0 = g1 * q1, g2 * q2, g0 * q0
            a1 += s1 * dt + (x1 - s1) * (1.0 - e1) / l1
            a2 += s2 * dt + (x2 - s2) * (1.0 - e2) / l2
            a0 += s0 * dt + (x0 - s0) * (1.0 - e0) / l0
            acc_in += self.inputs * dt
            self._step_py(dt)
            self._run_hook()
            yield
        return a1, a2, a0, acc_in

    def _capture_result(self, sums: tuple, duration: float, n_periods: int) -> np.ndarray:
        """Sensor phasors (m) from a capture's integrals ``(a1, a2, a0, acc_in)`` over
        ``duration`` s: the mean envelopes through the surface, sensor gains, noise."""
        a1, a2, a0, acc_in = sums
        mean = (a1 / duration, a2 / duration, a0 / duration)
        C, S, x0m, cont = self.surface(mean, acc_in / duration)
        clean = self.sensor_phasors(C, S, x0m, cont) * self._sensor_gains
        sigma = self.prm.noise_m / math.sqrt(2.0 * n_periods)
        noise = sigma * (self.rng.standard_normal(self.prm.n)
                         + 1j * self.rng.standard_normal(self.prm.n))
        return clean + noise

    def encoder_grid(self, t0: float, rate: float, j: int, m: int, per: int,
                     max_dt: float = MAX_DT) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """The stepping of an encoder capture (:func:`sim.operations.encoder_capture`) from
        sample ``j`` of the grid ``t0 + j/rate`` (s), in the kernel (needs :attr:`batches`).

        ``per <= 1``: ``m`` samples, each the plant time (s) and encoder angle (rad) before
        the steps (of at most ``max_dt``) to the next sample time; returns ``(t, angle,
        None)``. ``per > 1``: ``m`` blocks of ``per`` samples, each one step from the block's
        start to ``t0 + (j + per)/rate``; returns ``(t_start, angle_start, angle_end)``.
        """
        if not self.batches:
            raise RuntimeError("encoder_grid needs the kernel and a ring that does not drift")
        self._kernel_prepare(max_dt)
        ring = self.freq > 0.0
        out_t, out_th = np.empty(m), np.empty(m)
        out_thb = np.empty(m) if per > 1 else None
        done, pending = 0, False
        while True:
            k, pending, need = self._kgrid(
                self.x, self.q, ring, t0, rate, j + done * max(per, 1), m - done, per, pending,
                max_dt, out_t[done:], out_th[done:],
                None if out_thb is None else out_thb[done:])
            done += k
            if not need:              # a step always lasts > 0: 0 means it finished
                return out_t, out_th, out_thb
            self._kadd_mats(need)

    def waves(self) -> tuple[complex, complex]:
        """True ``(A_f, A_b)`` of the k wave now, physical metres."""
        C, S, _, _ = self.surface()
        return (C + 1j * S) / 2.0, (C - 1j * S) / 2.0

    def truth(self) -> dict[str, Any]:
        """Ground truth: the true state now and the planted parameters."""
        prm = self.prm
        C, S, x0, cont = self.surface()
        a_f, a_b = (C + 1j * S) / 2.0, (C - 1j * S) / 2.0
        shift = prm.drift * self.t
        return {
            "time_s": self.t,
            "freq_hz": self.freq,
            "A_f": complex(a_f), "A_b": complex(a_b),
            "C": complex(C), "S": complex(S), "uniform": complex(x0),
            "contamination": [complex(c) for c in cont],
            "sensor_phasors_clean": [complex(v) for v in self.sensor_phasors(C, S, x0, cont)],
            "modal_freqs_hz": [prm.f1 + shift, prm.f2 + shift],
            "uniform_freq_hz": prm.fu + shift,
            "gap_m": self.gap,
            "touched_down": self.gap <= prm.touchdown_gap * (1 + 1e-9),
            "film_torque_Nm": self.torque,
            "contact_friction_Nm": self.contact_torque,
            "angle_rad": self.encoder_angle,
            "disk_angle_rad": self.th1, "hub_angle_rad": self.th2,
            "speed_rad_s": (1.0 - prm.beta) * self.w1 + prm.beta * self.w2,
            "disk_speed_rad_s": self.w1, "hub_speed_rad_s": self.w2,
            "bearing_stuck": self.stuck2,
            "encoder_counts": self.encoder_counts(),
            "encoder_ok": self.encoder_ok,
            "actuator_inputs": [complex(v) for v in self.inputs],
            "params": prm.describe(),
        }
