"""The emulated FPGA's long operations: sensor and encoder captures, loop runs, modulation.

A long operation (docs/protocol.md section 5) is a generator stepping the plant; each
``yield`` is a point where the serving loop may pause it to answer ``status`` or ``abort``.
:meth:`Operation.run_slice` resumes it for a bounded time; the device
(:mod:`sim.fpga_device`) starts, ends and reports operations. The operation bodies reach the
device only through :class:`Host`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Generator
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from drivers import protocol as P
from drivers.looplaw import LoopLaw
from sim.control_path import PathForces
from sim.plant import MAX_DT, Plant, PlantParams

ST = P.Status
OpBody = Generator[None, None, None]


def ns(t: float) -> int:
    """Device time ``t`` (s) as the wire's clock_ns (ns, never negative)."""
    return max(0, int(round(t * 1e9)))


@dataclass
class Operation:
    """A long operation and the data it keeps until the next one starts."""

    op_id: int
    cmd: P.Command
    seq: int
    t_start: float
    duration: float
    records: int
    gen: OpBody | None = None
    state: P.OpState = P.OpState.RUNNING
    status: ST = ST.OK
    data: list = field(default_factory=list)
    wall_start: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)
    #: its generator is executing (it cannot be closed from inside itself)
    stepping: bool = False

    @property
    def running(self) -> bool:
        return self.state == P.OpState.RUNNING

    def end(self, status: ST) -> None:
        """Stop the generator and record the final state for ``status``."""
        if self.gen is not None and not self.stepping:
            self.gen.close()
        self.gen = None
        self.status = status
        self.state = {ST.OK: P.OpState.DONE, ST.ABORTED: P.OpState.ABORTED}.get(
            status, P.OpState.FAILED)

    def run_slice(self, device_time: Callable[[], float], target: float, deadline: float
                  ) -> ST | None:
        """Resume the generator until it ends, the device time reaches ``target`` (s) or
        ``time.perf_counter()`` reaches ``deadline``.

        Returns the status the operation must end with when its generator returned or
        raised (an emulator bug: ``INTERNAL``, the error kept in ``extra``), else None.
        """
        gen = self.gen
        assert gen is not None
        self.stepping = True
        try:
            for _ in gen:
                if not self.running:
                    return None
                if device_time() >= target or time.perf_counter() >= deadline:
                    return None
        except Exception as exc:  # an emulator bug: end the op, keep serving
            self.extra["error"] = f"{type(exc).__name__}: {exc}"
            self.gen = None
            return ST.INTERNAL
        finally:
            self.stepping = False
        if not self.running:
            return None
        self.gen = None
        return self.extra.get("end_status", ST.OK)


class Host(Protocol):
    """What an operation body uses of the device."""

    plant: Plant
    prm: PlantParams
    #: the ``configure_loop`` settings
    loop: dict[str, Any]
    #: the path coordinate the loop drives
    u: float
    #: the last encoder reading, counts (held while the signal is lost)
    last_counts: int

    def ramp_step(self) -> None:
        """Advance a running ``set_drive`` ramp to the present time."""

    def apply_drive(self) -> None:
        """Evaluate the drive now (may end the operation ``AMP_FAULT``)."""

    def encoder_lost(self, op: Operation) -> None:
        """The encoder signal went: outputs off, ``op`` ends ``ENCODER_LOST``."""

    def enter_path_drive(self) -> PathForces:
        """Switch the drive to the path at u; the path's modal forces."""


def sensor_capture(host: Host, op: Operation, n_periods: int, repeats: int) -> OpBody:
    """``capture_sensors``: ``repeats`` demodulations over ``n_periods`` drive periods."""
    for _ in range(repeats):
        x = yield from host.plant.capture_iter(n_periods, before_step=host.ramp_step)
        op.data.extend(complex(v) for v in x)


def encoder_capture(host: Host, op: Operation, rate: float, n: int) -> OpBody:
    """``capture_encoder``: ``n`` (time ns, counts) records at ``rate`` Hz."""
    plant = host.plant
    cpr2pi = host.prm.cpr / (2.0 * math.pi)
    beta = host.prm.beta
    t0 = plant.t
    per = math.ceil(rate * MAX_DT - 1e-9)     # samples per physics step
    j = 0
    while j < n:
        if not plant.encoder_ok:
            host.encoder_lost(op)
            return
        t_a = plant.t
        th_a = (1.0 - beta) * plant.th1 + beta * plant.th2
        if per <= 1:
            # one sample, then the interval to the next in steps <= MAX_DT
            op.data.append((ns(t_a), math.floor(th_a * cpr2pi)))
            j += 1
            t_next = t0 + j / rate
            while t_next - plant.t > 1e-12:
                host.ramp_step()
                plant.step(min(MAX_DT, t_next - plant.t))
                yield
            continue
        # several samples per step: the integrator's own trajectory is linear in
        # time within a step (theta += omega_new dt), so interpolate on it
        m = min(per, n - j)
        t_b = t0 + (j + per) / rate
        host.ramp_step()
        plant.step(t_b - t_a)
        th_b = (1.0 - beta) * plant.th1 + beta * plant.th2
        ts = t0 + (j + np.arange(m)) / rate
        th = th_a + (th_b - th_a) / (t_b - t_a) * (ts - t_a)
        op.data.extend(zip(np.rint(ts * 1e9).astype(np.int64).tolist(),
                           np.floor(th * cpr2pi).astype(np.int64).tolist(),
                           strict=True))
        j += m
        yield


def loop_run(host: Host, op: Operation, ticks: int, every: int, t_ref: np.ndarray,
             c_ref: np.ndarray, mod: tuple[float, float, float, bool] | None) -> OpBody:
    """The position loop (``run_loop``), or open/closed modulation (``modulate``).

    Each tick: read the encoder, compute u, drive the path at u for one tick, log a
    (time ns, reference counts, counts, u) record every ``every`` ticks.

    Parameters
    ----------
    ticks, every : int
        Loop ticks to run; log one record every ``every`` ticks.
    t_ref, c_ref : ndarray
        Piecewise-linear reference: times (s from the start) and counts.
    mod : (u0, amp_u, freq_hz, closed_loop) or None
        Modulation u0 + amp_u sin(2 pi freq_hz t): the whole u (open loop) or added to the
        loop's u_raw around the held reference (closed loop); None for ``run_loop``.
    """
    plant, prm, cfg = host.plant, host.prm, host.loop
    forces = host.enter_path_drive()
    q1t, q2t, q0t = forces.q1, forces.q2, forces.q0
    uf0, inv_du, nf, risky = forces.u_first, forces.inv_du, forces.n, forces.risky
    rate = cfg["rate_hz"]
    T = 1.0 / rate
    nsub = max(1, math.ceil(T / MAX_DT - 1e-9))
    dts = T / nsub
    cpr = prm.cpr
    to_rad = 2.0 * math.pi / cpr
    cpr2pi = cpr / (2.0 * math.pi)
    b = prm.beta
    closed = mod is None or mod[3]
    u0 = mod[0] if mod else 0.0
    um = mod[1] if mod else 0.0
    wm = 2.0 * math.pi * mod[2] if mod else 0.0
    tr = t_ref.tolist()
    cr = c_ref.tolist()
    nref = len(tr)
    seg = 0
    law = LoopLaw(cfg, math.floor(((1.0 - b) * plant.th1 + b * plant.th2) * cpr2pi)
                  * to_rad)
    tick = law.tick
    t0 = plant.t
    data = op.data
    for i in range(ticks):
        t = i * T
        enc_ok = plant.encoder_ok
        if enc_ok:
            counts = math.floor(((1.0 - b) * plant.th1 + b * plant.th2) * cpr2pi)
            host.last_counts = counts
        else:
            counts = host.last_counts
            if closed:
                host.encoder_lost(op)
                return
        if mod is not None and not closed:
            u = u0 + um * math.sin(wm * t)
            u = -1.0 if u < -1.0 else (1.0 if u > 1.0 else u)
            ref_c = 0.0
        else:
            # piecewise-linear reference: segment containing t (steps: equal times)
            while seg + 1 < nref and tr[seg + 1] <= t:
                seg += 1
            if seg + 1 < nref:
                ta, tb = tr[seg], tr[seg + 1]
                slope = (cr[seg + 1] - cr[seg]) / (tb - ta)
                ref_c = cr[seg] + slope * (t - ta)
            else:
                slope = 0.0
                ref_c = cr[seg]
            theta = counts * to_rad
            u = tick(ref_c * to_rad - theta, theta, slope * to_rad,
                     u0 + um * math.sin(wm * t) if mod is not None else 0.0)
        host.u = u
        x = (u - uf0) * inv_du
        j = int(x)
        if j < 0:
            j, w = 0, 0.0
        elif j >= nf - 1:
            j, w = nf - 2, 1.0
        else:
            w = x - j
        plant.q = (q1t[j] + w * (q1t[j + 1] - q1t[j]), q2t[j] + w * (q2t[j + 1] - q2t[j]),
                   q0t[j] + w * (q0t[j + 1] - q0t[j]))
        if risky:
            host.apply_drive()      # evaluates currents; may end the op AMP_FAULT
            if not op.running:
                return
        if i % every == 0:
            data.append((ns(t0 + t), int(round(ref_c)), counts, u))
        for _ in range(nsub):
            plant.step(dts)
        yield
