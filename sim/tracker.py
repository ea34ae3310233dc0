"""The FPGA's frequency tracker (capability ``track``): holds the ring at its calibrated
operating point while the doublet drifts (docs/protocol.md, ``configure_tracking``;
docs/tracking.md explains the method).

Every detector window (``n_periods`` drive periods) the device projects the three sensor
phasors X onto the doublet's two modal coordinates, ``m_j = sum_r w_jr X_r``, and compares
each with what the host's reference predicts for the drive the FPGA outputs now,
``p_j = sum_r b_jr d_r`` (``d_r = a_r e^{-i phi_r}``), passed through the mode's own envelope
lag (``p~' = -lambda_j (p~ - p)``, ``lambda_j = 2 pi hbw_j (1 + i detune_j)``, so a drive
step is no false detuning). Near resonance the mode responds as ``1/(1 + i delta_j)``,
``delta_j = (f - f_j)/hbw_j``, so the phase of ``rho_j = m_j / p~_j`` gives the mode's
detuning relative to the reference's, ``delta_j = tan(atan(detune_j) - arg rho_j)``, and the
frequency error ``e_j = hbw_j (delta_j - detune_j)`` (Hz): positive when the drive is above
the calibrated operating point relative to the (drifted) modes. Both modes' estimates are
the same error whatever u is; their mean weighted by ``|p~_j|^2`` is the detector output.

Loop (type 2, one update per window of T s): ``rate += -ki e T`` (clamped to the slew),
``f += clip((-kp e + rate) T, +- slew T)``. Loss of lock: the frequency would leave
``ref_hz +- range_hz``, or the response ``sqrt(sum |m|^2 / sum |p~|^2)`` falls below
``min_ratio``; the device then turns the outputs off (an operation ends ``TRACK_LOST``).
"""

from __future__ import annotations

import cmath
import math
from typing import Any

import numpy as np

from drivers import protocol as P

#: RMS drive (fraction of full scale) below which the tracker waits (no update)
MIN_DRIVE = 0.02
#: largest detector phase used, rad: beyond it the tangent is clipped (the loop still
#: pushes the right way; the lock range is what bounds the frequency)
MAX_PHASE = 1.4
#: a mode whose predicted response is below this fraction of the other's is left out
MIN_MODE = 0.05


class Tracker:
    """The tracker's state and arithmetic (device side), from a ``configure_tracking``.

    Parameters
    ----------
    fields : mapping
        The decoded request fields.
    n : int
        Sensors = drive channels of the device.
    freq_hz : float
        The drive frequency when tracking starts, Hz.
    """

    def __init__(self, fields: Any, n: int, freq_hz: float) -> None:
        coefs = fields["coefs"]
        self.w = (np.asarray(coefs["w_re"], float)
                  + 1j * np.asarray(coefs["w_im"], float)).reshape(2, n)
        self.b = (np.asarray(coefs["b_re"], float)
                  + 1j * np.asarray(coefs["b_im"], float)).reshape(2, n)
        self.ref = float(fields["ref_hz"])
        self.range = float(fields["range_hz"])
        self.slew = float(fields["slew_hz_per_s"])
        self.kp = float(fields["kp"])
        self.ki = float(fields["ki"])
        self.n_periods = int(fields["n_periods"])
        self.min_ratio = float(fields["min_ratio"])
        self.hbw = (float(fields["hbw1_hz"]), float(fields["hbw2_hz"]))
        self.detune = (float(fields["detune1"]), float(fields["detune2"]))
        self.state = P.TrackState.WAITING
        self.reason = P.TrackLoss.NONE
        self.freq = float(freq_hz)
        self.rate = 0.0
        self.error = math.nan
        self.ratio = math.nan
        self.updates = 0
        self.p_model = np.zeros(2, complex)
        self.t_last: float | None = None
        # the per-window constants of update() as Python scalars: with n = 3 sensors and two
        # modes, complex arithmetic on scalars costs a fraction of NumPy's per-call overhead
        self._w_rows = [row.tolist() for row in self.w]
        self._b_rows = [row.tolist() for row in self.b]
        self._lam = [2 * math.pi * self.hbw[j] * complex(1.0, self.detune[j]) for j in (0, 1)]
        self._atan_detune = [math.atan(self.detune[j]) for j in (0, 1)]
        self._pm = [0j, 0j]

    def period_s(self) -> float:
        """The detector window at the present frequency, s."""
        return self.n_periods / self.freq

    def reset_model(self) -> None:
        """The outputs went off: the modelled response decays to zero from now."""
        self.p_model[:] = 0.0
        self._pm = [0j, 0j]
        self.t_last = None

    def update(self, t: float, x: Any, amp: Any, phase: Any, outputs: bool) -> float:
        """One detector window ending at device time ``t`` (s) with sensor phasors ``x``
        (m) and the drive the FPGA outputs (amplitudes, phases; sequences of n); returns the
        new drive frequency (Hz). Sets :attr:`state` ``LOST`` on a loss of lock (the
        frequency is then left where it was).

        The arithmetic of :meth:`update_reference` on Python scalars (the device calls this
        every window, ~27 times per second of bench time): the same results to rounding
        (tests/test_emulator_fast.py).
        """
        dt = self.period_s() if self.t_last is None else max(t - self.t_last, 0.0)
        self.t_last = t
        if not outputs:
            self.reset_model()
            self.state = P.TrackState.WAITING
            return self.freq
        amp = [float(a) for a in amp]
        d = [a * cmath.exp(-1j * float(ph)) for a, ph in zip(amp, phase, strict=True)]
        pm = self._pm
        mags = [0.0, 0.0]
        for j in (0, 1):
            p = sum(bb * dd for bb, dd in zip(self._b_rows[j], d, strict=True))
            pm[j] = p + (pm[j] - p) * cmath.exp(-self._lam[j] * dt)
            mags[j] = abs(pm[j])
        self.p_model[0], self.p_model[1] = pm
        if math.sqrt(sum(a * a for a in amp) / len(amp)) < MIN_DRIVE:
            self.state = P.TrackState.WAITING
            return self.freq
        xs = [complex(v) for v in x]
        m = [sum(ww * xx for ww, xx in zip(self._w_rows[j], xs, strict=True)) for j in (0, 1)]
        top = max(mags)
        if top <= 0.0:
            self.state = P.TrackState.WAITING
            return self.freq
        self.state = P.TrackState.TRACKING
        num = den = 0.0
        for j in (0, 1):
            if mags[j] < MIN_MODE * top:
                continue
            a = self._atan_detune[j] - cmath.phase(m[j] / pm[j])
            a = max(-MAX_PHASE, min(MAX_PHASE, a))
            e_j = self.hbw[j] * (math.tan(a) - self.detune[j])
            wgt = mags[j] ** 2
            num += wgt * e_j
            den += wgt
        e = num / den
        self.error = e
        self.ratio = math.sqrt((abs(m[0]) ** 2 + abs(m[1]) ** 2) / (mags[0] ** 2 + mags[1] ** 2))
        return self._loop(e, dt)

    def update_reference(self, t: float, x: np.ndarray, amp: np.ndarray, phase: np.ndarray,
                         outputs: bool) -> float:
        """:meth:`update` in NumPy: the tracker as first written (the reference the
        fast-path tests compare with; ``sim.operations.FAST = False`` selects it)."""
        dt = self.period_s() if self.t_last is None else max(t - self.t_last, 0.0)
        self.t_last = t
        if not outputs:
            self.reset_model()
            self.state = P.TrackState.WAITING
            return self.freq
        d = amp * np.exp(-1j * phase)
        p = self.b @ d
        for j in range(2):
            lam = 2 * math.pi * self.hbw[j] * complex(1.0, self.detune[j])
            self.p_model[j] = p[j] + (self.p_model[j] - p[j]) * cmath.exp(-lam * dt)
        self._pm = self.p_model.tolist()
        if math.sqrt(float(np.mean(amp * amp))) < MIN_DRIVE:
            self.state = P.TrackState.WAITING
            return self.freq
        m = self.w @ x
        mag = np.abs(self.p_model)
        top = float(mag.max())
        if top <= 0.0:
            self.state = P.TrackState.WAITING
            return self.freq
        self.state = P.TrackState.TRACKING
        num = den = 0.0
        for j in range(2):
            if mag[j] < MIN_MODE * top:
                continue
            a = math.atan(self.detune[j]) - cmath.phase(m[j] / self.p_model[j])
            a = max(-MAX_PHASE, min(MAX_PHASE, a))
            e_j = self.hbw[j] * (math.tan(a) - self.detune[j])
            wgt = float(mag[j]) ** 2
            num += wgt * e_j
            den += wgt
        e = num / den
        self.error = e
        self.ratio = math.sqrt(float(np.sum(np.abs(m) ** 2)) / float(np.sum(mag ** 2)))
        self._pm = self.p_model.tolist()
        return self._loop(e, dt)

    def _loop(self, e: float, dt: float) -> float:
        """The loop's update from the detector output ``e`` (Hz) over ``dt`` (s)."""
        self.updates += 1
        if self.ratio < self.min_ratio:
            self.state, self.reason = P.TrackState.LOST, P.TrackLoss.AMPLITUDE
            return self.freq
        self.rate = max(-self.slew, min(self.slew, self.rate - self.ki * e * dt))
        step = (self.rate - self.kp * e) * dt
        step = max(-self.slew * dt, min(self.slew * dt, step))
        f = self.freq + step
        if abs(f - self.ref) > self.range:
            self.state, self.reason = P.TrackState.LOST, P.TrackLoss.RANGE
            return self.freq
        self.freq = f
        return f

    def status(self) -> dict[str, Any]:
        """The ``track_status`` reply fields (without the frequency of an idle tracker)."""
        return dict(state=int(self.state), reason=int(self.reason), freq_hz=self.freq,
                    error_hz=self.error if math.isfinite(self.error) else 0.0,
                    rate_hz_per_s=self.rate,
                    ratio=self.ratio if math.isfinite(self.ratio) else 0.0,
                    updates=self.updates, ref_hz=self.ref)
