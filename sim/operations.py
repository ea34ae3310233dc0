"""The emulated FPGA's long operations: sensor and encoder captures, loop runs, modulation.

A long operation (docs/protocol.md section 5) is a generator stepping the plant; each
``yield`` is a point where the serving loop may pause it to answer ``status`` or ``abort``.
:meth:`Operation.run_slice` resumes it for a bounded time; the device
(:mod:`sim.fpga_device`) starts, ends and reports operations. The operation bodies reach the
device only through :class:`Host`.
"""

from __future__ import annotations

import math
import operator
import os
import time
from collections.abc import Callable, Generator, Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from drivers import protocol as P
from drivers.looplaw import LoopLaw
from sim.control_path import PathForces
from sim.plant import BATCH_S, MAX_DT, Plant, PlantParams

ST = P.Status
OpBody = Generator[None, None, None]

#: new devices take the bulk paths: encoder logs kept as NumPy columns, set_drive ramps
#: evaluated for many steps at once, captures batched in the kernel between the frequency
#: tracker's windows, the tracker's window on Python scalars and idle time jumped once the
#: plant is settled (sim.fpga_device.Device.fast). False (or ``LABCTL_EMULATOR_FAST=0`` in
#: the environment): the step-by-step paths these replace, the reference of
#: tests/test_emulator_fast.py
FAST = os.environ.get("LABCTL_EMULATOR_FAST", "1") != "0"
#: the bulk paths stop this far (s) before the tracker's next window, so that no step of a
#: batch reaches it (the step that does runs the old way, then the window)
HOOK_MARGIN = 1e-9


class EncoderLog:
    """The records of a ``capture_encoder`` as NumPy columns: (time ns, counts) int64.

    Appended to in blocks (:meth:`add`) or one record at a time (:meth:`append`); reads
    take column slices (:meth:`columns`). Iterating gives ``(t_ns, counts)`` tuples of
    ints, as the list of tuples it replaces (the step-by-step path keeps that list).
    """

    def __init__(self) -> None:
        self._parts: list[tuple[np.ndarray, np.ndarray]] = []
        self._one: list[tuple[int, int]] = []
        self._n = 0
        self._cols: tuple[np.ndarray, np.ndarray] | None = None

    def __len__(self) -> int:
        return self._n

    def _flush(self) -> None:
        if self._one:
            t, c = zip(*self._one, strict=True)
            self._parts.append((np.array(t, np.int64), np.array(c, np.int64)))
            self._one = []

    def add(self, t_ns: np.ndarray, counts: np.ndarray) -> None:
        """Append records: times (ns) and counts, int64 arrays of one length."""
        self._flush()
        self._parts.append((t_ns, counts))
        self._n += len(t_ns)
        self._cols = None

    def append(self, rec: tuple[int, int]) -> None:
        """Append one ``(t_ns, counts)`` record."""
        self._one.append(rec)
        self._n += 1
        self._cols = None

    def columns(self, lo: int = 0, hi: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Records ``lo:hi``: (times ns, counts) int64 arrays (views of the log)."""
        if self._cols is None:
            self._flush()
            if self._parts:
                t = np.concatenate([a for a, _ in self._parts])
                c = np.concatenate([b for _, b in self._parts])
            else:
                t = c = np.zeros(0, np.int64)
            self._parts = [(t, c)]
            self._cols = (t, c)
        t, c = self._cols
        return t[lo:hi], c[lo:hi]

    def __getitem__(self, k: slice) -> list[tuple[int, int]]:
        t, c = self.columns(k.start or 0, k.stop)
        return list(zip(t.tolist(), c.tolist(), strict=True))

    def __iter__(self) -> Iterator[tuple[int, int]]:
        return iter(self[0:self._n])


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
    #: the ``configure_rest`` loop fields (rest band)
    rest: dict[str, Any]
    #: ``configure_rest.settle_s``: a run_loop ends after resting this long (0: never early)
    settle_s: float
    #: the path coordinate the loop drives
    u: float
    #: the last encoder reading, counts (held while the signal is lost)
    last_counts: int
    #: ground-truth samples (plant time s, encoder angle rad, disk angle rad, u), one per
    #: logged loop record, when a test asks for them (None: not recorded); never on the wire
    truth_trace: list[tuple[float, float, float, float]] | None
    #: the running ``set_drive`` ramp (None: none, the drive is held between commands)
    ramp: Any
    #: long operations are paced to the wall clock (step by step: no batches of steps)
    realtime: bool
    #: the bulk paths (:data:`FAST`) are on
    fast: bool

    def ramp_step(self) -> None:
        """Advance a running ``set_drive`` ramp to the present time."""

    def ramp_drive(self, ts: list[float]) -> tuple[np.ndarray, np.ndarray, int]:
        """The running ramp's drive at the step start times ``ts`` (s) in one pass: the
        modal forces (K x 3) and actuator inputs of each step, and how many steps from the first
        may take them (the step where the ramp ends or a current would trip, and those
        after it, must go through :meth:`ramp_step`)."""

    def apply_drive(self) -> None:
        """Evaluate the drive now (may end the operation ``AMP_FAULT``)."""

    def encoder_lost(self, op: Operation) -> None:
        """The encoder signal went: outputs off, ``op`` ends ``ENCODER_LOST``."""

    def enter_path_drive(self) -> PathForces:
        """Switch the drive to the path at u; the path's modal forces."""


def sensor_capture(host: Host, op: Operation, n_periods: int, repeats: int) -> OpBody:
    """``capture_sensors``: ``repeats`` demodulations over ``n_periods`` drive periods."""
    def held() -> bool:
        # batches of steps: the drive is held (no ramp) and the operation is not paced
        return host.ramp is None and not host.realtime

    for _ in range(repeats):
        x = yield from host.plant.capture_iter(n_periods, before_step=host.ramp_step,
                                               held=held)
        op.data.extend(complex(v) for v in x)


def encoder_capture(host: Host, op: Operation, rate: float, n: int) -> OpBody:
    """``capture_encoder``: ``n`` (time ns, counts) records at ``rate`` Hz."""
    plant = host.plant
    cpr2pi = host.prm.cpr / (2.0 * math.pi)
    beta = host.prm.beta
    t0 = plant.t
    per = math.ceil(rate * MAX_DT - 1e-9)     # samples per physics step
    fast = host.fast and not host.realtime
    if fast:
        op.data = EncoderLog()
    j = 0
    while j < n:
        if not plant.encoder_ok:
            host.encoder_lost(op)
            return
        if fast:
            # batches up to the tracker's next window (none: the whole batch); the interval
            # that reaches the window runs the step-by-step way below, then the window
            limit = _before_hook(plant, t0, rate, j, per)
            if limit > 0:
                hook, plant.hook = plant.hook, None   # no step of the batch reaches it
                try:
                    if host.ramp is None and plant.batches:
                        k = _encoder_batch(plant, op, t0, rate, j, n, per, cpr2pi, limit)
                    elif host.ramp is not None:
                        k = _encoder_ramp_batch(host, op, t0, rate, j, n, per, cpr2pi, limit)
                    else:
                        k = j
                finally:
                    plant.hook = hook
                if k > j:
                    j = k
                    yield
                    continue
        elif host.ramp is None and not host.realtime and plant.batches:
            # no ramp: the drive is held, so the kernel steps a batch of samples exactly as
            # the loop below does (the same steps), one yield per batch (not when paced to
            # the wall clock: a batch would run ahead of it)
            j = _encoder_batch(plant, op, t0, rate, j, n, per, cpr2pi)
            yield
            continue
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
        _add_records(op, np.rint(ts * 1e9).astype(np.int64), np.floor(th * cpr2pi).astype(np.int64))
        j += m
        yield


def _add_records(op: Operation, t_ns: np.ndarray, counts: np.ndarray) -> None:
    """Append encoder records (int64 columns) to ``op.data``: an :class:`EncoderLog` (the
    bulk path) or the list of tuples."""
    if isinstance(op.data, EncoderLog):
        op.data.add(t_ns, counts)
    else:
        op.data.extend(zip(t_ns.tolist(), counts.tolist(), strict=True))


def _before_hook(plant: Plant, t0: float, rate: float, j: int, per: int) -> int:
    """How many sample intervals (``per <= 1``) or blocks (``per > 1``) of an encoder
    capture from sample ``j`` end before the plant's hook (the tracker's next window), with
    :data:`HOOK_MARGIN` to spare; a large number when there is no hook."""
    if plant.hook is None:
        return 1 << 62
    x = (plant.hook_next - HOOK_MARGIN - t0) * rate - j
    if per <= 1:
        # interval k ends at t0 + (k + 1)/rate
        return max(0, math.ceil(x) - 1)
    return max(0, math.ceil(x / per) - 1)


def _encoder_batch(plant: Plant, op: Operation, t0: float, rate: float, j: int, n: int,
                   per: int, cpr2pi: float, limit: int = 1 << 62) -> int:
    """Samples ``j..`` of an encoder capture (at most :data:`BATCH_S` of them, at most
    ``limit`` intervals or blocks) from :meth:`Plant.encoder_grid`, appended to ``op.data``
    as the sample loop of :func:`encoder_capture` computes them (the same arithmetic,
    vectorised); returns the next sample index."""
    if per <= 1:
        m = min(n - j, max(1, int(BATCH_S * rate)), limit)
        t, th, _ = plant.encoder_grid(t0, rate, j, m, per)
        _add_records(op, np.maximum(np.rint(t * 1e9), 0.0).astype(np.int64),
                     np.floor(th * cpr2pi).astype(np.int64))
        return j + m
    blocks = min(-(-(n - j) // per), max(1, int(BATCH_S * rate / per)), limit)
    t_a, th_a, th_b = plant.encoder_grid(t0, rate, j, blocks, per)
    assert th_b is not None
    return _block_records(op, t0, rate, j, n, per, cpr2pi, t_a, th_a, th_b)


def _block_records(op: Operation, t0: float, rate: float, j: int, n: int, per: int,
                   cpr2pi: float, t_a: np.ndarray, th_a: np.ndarray, th_b: np.ndarray) -> int:
    """The records of blocks of ``per`` samples from sample ``j``, each block one step from
    plant time ``t_a`` (angle ``th_a``) to ``t0 + (j + per)/rate`` (angle ``th_b``),
    appended to ``op.data``; returns the next sample index."""
    blocks = len(t_a)
    # each block: interpolate linearly between its two ends (see encoder_capture)
    t_b = t0 + (j + per * np.arange(blocks) + per) / rate
    slope = (th_b - th_a) / (t_b - t_a)
    k = np.arange(j, min(n, j + blocks * per))
    b = (k - j) // per
    ts = t0 + k / rate
    th = th_a[b] + slope[b] * (ts - t_a[b])
    _add_records(op, np.rint(ts * 1e9).astype(np.int64), np.floor(th * cpr2pi).astype(np.int64))
    return int(k[-1]) + 1


#: the kernel's ``ramp_run`` (sim/_plant.c); None where the kernel is not built: the ramps
#: then step one kernel call per step
_RAMP_RUN: Callable[..., int] | None
try:
    from sim._plant import ramp_run as _RAMP_RUN
except ImportError:
    _RAMP_RUN = None


def ramp_steps(plant: Plant, q: np.ndarray, dts: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """Step ``plant`` once by each of ``dts`` (s) with the modal forces of that step
    (``q``, K x 3 complex), as :meth:`Plant.steps` (``dt``, 1) after setting ``plant.q``
    would, step by step; returns the encoder angle (rad) and the plant time (s) after each
    step. With the kernel (where :attr:`Plant.batches` holds: nothing changes its film or
    frequency between the steps) all but the first step, which binds them, go in one call
    of the kernel's ``ramp_run``."""
    n = len(dts)
    enc, tout = np.empty(n), np.empty(n)
    b = plant.prm.beta
    b1 = 1.0 - b
    ql = q.tolist()
    k = 0
    batched = plant.batches and _RAMP_RUN is not None
    qa = np.ascontiguousarray(q, complex).view(np.float64).reshape(-1) if batched else None
    da = np.asarray(dts, float)
    while k < n:
        # one step the ordinary way: the first (binds the kernel) and any step whose
        # rotor discretisation the kernel lacks (Plant.steps hands it over)
        plant.q = tuple(ql[k])
        plant.steps(dts[k], 1)
        enc[k], tout[k] = b1 * plant.th1 + b * plant.th2, plant.t
        k += 1
        if batched and k < n:
            assert qa is not None and _RAMP_RUN is not None
            k += _RAMP_RUN(plant, plant.x, qa[6 * k:], da[k:], plant.freq > 0.0, enc[k:],
                           tout[k:])
    if n:
        plant.q = tuple(ql[n - 1])
    return enc, tout


def _encoder_ramp_batch(host: Host, op: Operation, t0: float, rate: float, j: int, n: int,
                        per: int, cpr2pi: float, limit: int) -> int:
    """Samples ``j..`` of an encoder capture while a ``set_drive`` ramp runs (at most
    :data:`BATCH_S` of them, at most ``limit`` intervals or blocks): the steps of the
    sample loop of :func:`encoder_capture`, planned first (their start times as the plant
    accumulates them), their drive evaluated in one pass (:meth:`Host.ramp_drive`), then
    stepped with it (:func:`ramp_steps`). Whole intervals (blocks) only: the one where the ramp ends
    or a current would trip is left to the sample loop. Returns the next sample index."""
    plant = host.plant
    b = host.prm.beta
    b1 = 1.0 - b
    t = plant.t
    ts: list[float] = []
    dts: list[float] = []
    ends: list[int] = []          # steps planned up to the end of each interval (block)
    if per <= 1:
        for k in range(j + 1, j + min(n - j, max(1, int(BATCH_S * rate)), limit) + 1):
            t_next = t0 + k / rate
            while t_next - t > 1e-12:
                dt = min(MAX_DT, t_next - t)
                ts.append(t)
                dts.append(dt)
                t += dt
            ends.append(len(ts))
    else:
        blocks = min(-(-(n - j) // per), max(1, int(BATCH_S * rate / per)), limit)
        for i in range(blocks):
            dt = t0 + (j + per * i + per) / rate - t
            ts.append(t)
            dts.append(dt)
            t += dt
            ends.append(len(ts))
    q, inputs, ok = host.ramp_drive(ts)
    # whole intervals (blocks) only: those whose steps all take the bulk drive
    done = 0
    while done < len(ends) and ends[done] <= ok:
        done += 1
    if done == 0:
        return j
    last = ends[done - 1]
    t_start, th_start = plant.t, b1 * plant.th1 + b * plant.th2
    enc, tout = ramp_steps(plant, q[:last], dts[:last])
    plant.inputs = inputs[last - 1]                     # as apply_drive left them
    # the state at each interval's (block's) start: after the step before it
    tl, el = tout.tolist(), enc.tolist()
    starts = [0] + ends[:done - 1]
    t_a = [tl[i - 1] if i else t_start for i in starts]
    th_a = np.array([el[i - 1] if i else th_start for i in starts])
    if per <= 1:
        _add_records(op, np.array([ns(t) for t in t_a], np.int64),
                     np.floor(th_a * cpr2pi).astype(np.int64))
        return j + done
    th_b = enc[np.array(ends[:done]) - 1]
    return _block_records(op, t0, rate, j, n, per, cpr2pi, np.array(t_a), th_a, th_b)


class LoopTicker:
    """One tick of the FPGA's position loop on the plant: read the encoder, compute u with
    the loop law, drive the path at u for one tick. Used by ``run_loop``/``modulate`` and by
    the device while it holds a finished loop (``EndMode.HOLD``)."""

    def __init__(self, host: Host, law: LoopLaw | None = None) -> None:
        plant, prm, cfg = host.plant, host.prm, host.loop
        self.host, self.plant = host, plant
        self.forces = host.enter_path_drive()
        self.T = 1.0 / cfg["rate_hz"]
        self.nsub = max(1, math.ceil(self.T / MAX_DT - 1e-9))
        self.dts = self.T / self.nsub
        self.to_rad = 2.0 * math.pi / prm.cpr
        self.cpr2pi = prm.cpr / (2.0 * math.pi)
        self.beta = prm.beta
        self.law = law if law is not None else LoopLaw(
            {**cfg, **host.rest, "count_rad": self.to_rad}, self.counts() * self.to_rad)

    def counts(self) -> int:
        """The encoder now (counts, multi-turn)."""
        b, plant = self.beta, self.plant
        return math.floor(((1.0 - b) * plant.th1 + b * plant.th2) * self.cpr2pi)

    def read(self) -> int | None:
        """The encoder, or None if its signal is lost (the last reading is kept)."""
        if not self.plant.encoder_ok:
            return None
        c = self.counts()
        self.host.last_counts = c
        return c

    def control(self, ref_c: float, counts: int, slope_c: float, extra: float) -> float:
        """u from the loop law for reference ``ref_c`` (counts), slope (counts/s)."""
        theta = counts * self.to_rad
        return self.law.tick(ref_c * self.to_rad - theta, theta, slope_c * self.to_rad, extra)

    def drive(self, u: float) -> bool:
        """Drive the path at ``u`` for one tick; False if the drive ended (amplifier fault)."""
        host, f = self.host, self.forces
        host.u = u
        x = (u - f.u_first) * f.inv_du
        j = int(x)
        if j < 0:
            j, w = 0, 0.0
        elif j >= f.n - 1:
            j, w = f.n - 2, 1.0
        else:
            w = x - j
        q1, q2, q0 = f.q1, f.q2, f.q0
        self.plant.q = (q1[j] + w * (q1[j + 1] - q1[j]), q2[j] + w * (q2[j + 1] - q2[j]),
                        q0[j] + w * (q0[j + 1] - q0[j]))
        if f.risky:
            host.apply_drive()      # evaluates currents; may end the drive AMP_FAULT
        return True

    def step(self) -> None:
        """Advance the plant by one tick (``nsub`` steps, one kernel call)."""
        self.plant.steps(self.dts, self.nsub)


#: the :class:`~drivers.looplaw.LoopLaw` slots in the order the loop kernel
#: (``sim._plant``'s ``_kloop``/``_ltick``) reads and writes them as float64 (bools 0/1, ints
#: as exact doubles): the same names as ``LoopLaw.__slots__`` (tests/test_loop_kernel.py)
LAW_FIELDS = ("T", "kp", "ki", "kd", "kaw", "aw", "a", "u_lo", "u_hi", "dzd", "dzb", "kff",
              "bias", "integ", "deriv", "theta_prev", "last_u", "last_udz", "rest_in",
              "rest_out", "resting", "still", "still_n", "nrate", "fine", "nudging", "n_theta",
              "n_dir", "n_u", "n_fail", "n_need", "ref_prev", "acoast", "ubrake", "v", "k", "ka",
              "th_a", "q", "bhys", "braking")
#: the law state a tick changes, with its Python type (the settings are never written back)
_LAW_STATE = (("integ", float), ("deriv", float), ("theta_prev", float), ("last_u", float),
              ("last_udz", float), ("resting", bool), ("still", int), ("fine", bool),
              ("nudging", bool), ("n_theta", float), ("n_dir", float), ("n_u", float),
              ("n_fail", int), ("n_need", float), ("ref_prev", float), ("v", float),
              ("k", int), ("ka", int), ("th_a", float), ("braking", bool))
_LAW_STATE_AT = tuple((LAW_FIELDS.index(name), name, kind) for name, kind in _LAW_STATE)
_law_get = operator.attrgetter(*LAW_FIELDS)


def law_pack(law: LoopLaw) -> np.ndarray:
    """The law's slots as the kernel's float64 buffer (:data:`LAW_FIELDS` order)."""
    return np.array(_law_get(law), float)


def law_unpack(law: LoopLaw, buf: np.ndarray) -> None:
    """Write the state the kernel changed in ``buf`` back into ``law`` (Python types)."""
    vals = buf.tolist()
    for at, name, kind in _LAW_STATE_AT:
        setattr(law, name, kind(vals[at]))


class LoopLog:
    """A loop operation's log: ``(time ns, reference counts, counts, u)`` records in
    preallocated arrays, which the loop kernel fills in place, read in bulk
    (:meth:`columns`). Records the Python ticks append wait in a list until the next
    kernel call or read moves them into the arrays, in order."""

    def __init__(self, capacity: int) -> None:
        self.ints = np.zeros((max(1, capacity), 3), np.int64)   # t_ns, ref_counts, counts
        self.u = np.zeros(max(1, capacity))
        self.n = 0
        self._pending: list[tuple[int, int, int, float]] = []

    def __len__(self) -> int:
        return self.n + len(self._pending)

    def append(self, rec: tuple[int, int, int, float]) -> None:
        """One record from a Python tick."""
        self._pending.append(rec)

    def reserve(self, more: int) -> None:
        """Room for ``more`` records after the present ones (the pending ones moved in)."""
        self.flush(more)

    def flush(self, more: int = 0) -> None:
        """Move the pending records into the arrays (growing them to hold ``more``)."""
        k = len(self._pending)
        need = self.n + k + more
        if need > len(self.u):
            size = max(need, 2 * len(self.u))
            ints, u = np.zeros((size, 3), np.int64), np.zeros(size)
            ints[:self.n], u[:self.n] = self.ints[:self.n], self.u[:self.n]
            self.ints, self.u = ints, u
        if k:
            self.ints[self.n:self.n + k] = [r[:3] for r in self._pending]
            self.u[self.n:self.n + k] = [r[3] for r in self._pending]
            self.n += k
            self._pending = []

    def columns(self, lo: int, hi: int) -> dict[str, np.ndarray]:
        """Records ``lo:hi`` as the ``read_loop_log`` block's columns (views)."""
        self.flush()
        ints = self.ints[lo:hi]
        return {"t_ns": ints[:, 0], "ref_counts": ints[:, 1], "counts": ints[:, 2],
                "u": self.u[lo:hi]}

    def __getitem__(self, sl: slice) -> list[tuple[int, int, int, float]]:
        c = self.columns(*sl.indices(len(self))[:2])
        return list(zip(*(c[k].tolist() for k in ("t_ns", "ref_counts", "counts", "u")),
                        strict=True))

    def __iter__(self) -> Iterator[tuple[int, int, int, float]]:
        return iter(self[0:len(self)])


#: layout of the kernel's run constants (``_kloop``'s ``run``, sim/_plant.c R_*)
_R = {k: i for i, k in enumerate(
    ("T", "to_rad", "cpr2pi", "beta", "u0", "um", "wm", "mode", "dts", "nsub", "every", "t0",
     "settle", "t_last", "hook", "hook_next", "u_first", "inv_du", "last_j", "ring", "nref"))}
_R_RING, _R_HOOK, _R_HOOK_NEXT = _R["ring"], _R["hook"], _R["hook_next"]
#: the kernel's carried state (``io``): tick, segment, rested, records, ref, u, counts, q
_IO_LEN = 13
#: ``_kloop``'s returns
_K_DONE, _K_HOOK, _K_SETTLED, _K_PYTHON = 0, 1, 2, 3


class _LoopKernel:
    """Stretches of :func:`loop_run`'s ticks in the plant kernel (``_kloop``): the same
    ticks, in C, many per call. The Python tick of :func:`loop_run` is its specification."""

    def __init__(self, ticker: LoopTicker, every: int, tr: list[float], cr: list[float],
                 mod: tuple[float, float, float, bool] | None, settle_ticks: int,
                 t0: float, log: LoopLog, trace: list | None) -> None:
        f, plant = ticker.forces, ticker.plant
        self.ticker, self.plant, self.log, self.trace = ticker, plant, log, trace
        self.every = every
        # the fine path's modal forces as rows (q1, q2, q0 as re, im): the same values
        self.forces = np.ascontiguousarray(
            np.array([f.q1, f.q2, f.q0], complex).T).view(np.float64)
        self.ref = np.array(tr + cr, float)
        mode = 0 if mod is None else (1 if mod[3] else 2)
        run = np.zeros(len(_R))
        vals = dict(T=ticker.T, to_rad=ticker.to_rad, cpr2pi=ticker.cpr2pi, beta=ticker.beta,
                    u0=mod[0] if mod else 0.0, um=mod[1] if mod else 0.0,
                    wm=2.0 * math.pi * mod[2] if mod else 0.0, mode=mode, dts=ticker.dts,
                    nsub=ticker.nsub, every=every, t0=t0, settle=settle_ticks,
                    t_last=tr[-1], u_first=f.u_first, inv_du=f.inv_du, last_j=f.n - 2,
                    nref=len(tr))
        for k, v in vals.items():
            run[_R[k]] = v
        self.run = run
        self.io = np.zeros(_IO_LEN)
        self.closed = mod is None or mod[3]
        self._tr: np.ndarray | None = None     # truth samples, rows as the log's
        # the law's state lives in this buffer while stretch follows stretch (packing and
        # unpacking it costs as much as ~50 ticks in C); sync() hands it back to the law
        self._lawb = law_pack(ticker.law)
        self._in_c = False

    def sync(self) -> None:
        """Write the law's state from the kernel's buffer back into the LoopLaw (before a
        Python tick, and when the run ends: a held loop goes on from it)."""
        if self._in_c:
            law_unpack(self.ticker.law, self._lawb)
            self._in_c = False

    def usable(self) -> bool:
        """The kernel can run the next ticks exactly as the Python tick would: the plant's
        kernel is on with a ring that does not drift, the encoder reads, the path cannot trip
        an amplifier (the device must then check every tick), the plant's hook (the frequency
        tracker) falls between ticks, and the law divides by a non-zero dz_band."""
        plant, law = self.plant, self.ticker.law
        return (plant.loop_kernel and plant.kernel and not plant.prm.drift
                and not (plant.freq > 0.0 and plant._film is None) and plant.encoder_ok
                and not self.ticker.forces.risky
                and (plant.hook is None or self.ticker.nsub == 1)
                and (not self.closed or law.rest_in > 0.0 or law.dzb != 0.0))

    def ticks(self, i: int, i_end: int, seg: int, rested: int, ref_c: float
              ) -> tuple[int, int, int, int, float]:
        """Ticks ``i .. i_end - 1`` (fewer when the plant's hook is due, the run settles or a
        tick needs Python); returns ``(status, next tick, seg, rested, ref_c)``."""
        plant, ticker, log, run, io = self.plant, self.ticker, self.log, self.run, self.io
        if not self._in_c:
            self._lawb = law_pack(ticker.law)
            self._in_c = True
        lawb = self._lawb
        plant.loop_prepare(ticker.dts)
        run[_R_RING] = plant.freq > 0.0
        if plant.hook is not None:
            run[_R_HOOK], run[_R_HOOK_NEXT] = 1.0, plant.hook_next
        else:
            run[_R_HOOK] = 0.0
        log.reserve((i_end - i) // self.every + 2)
        io[:7] = (i, seg, rested, log.n, ref_c, ticker.host.u, ticker.host.last_counts)
        trace = self.trace
        tr = None
        if trace is not None:
            if self._tr is None or len(self._tr) != len(log.u):
                self._tr = np.zeros((len(log.u), 4))
            tr = self._tr
        n0 = log.n
        args = (plant.x, plant.q, lawb, run, self.forces, self.ref, io, log.ints, log.u, tr,
                i_end)
        status = plant._kloop(*args)
        if status < 0:               # it lacks the rotor discretisation for the step
            plant._kadd_mats(ticker.dts)
            status = plant._kloop(*args)
        v = io.tolist()
        i_next = int(v[0])
        log.n = int(v[3])
        if trace is not None and tr is not None and log.n > n0:
            trace.extend(map(tuple, tr[n0:log.n].tolist()))
        if i_next > i:
            plant.q = (complex(v[7], v[8]), complex(v[9], v[10]), complex(v[11], v[12]))
            ticker.host.u = v[5]
            ticker.host.last_counts = int(v[6])
        return status, i_next, int(v[1]), int(v[2]), v[4]


def loop_run(host: Host, op: Operation, ticks: int, every: int, t_ref: np.ndarray,
             c_ref: np.ndarray, mod: tuple[float, float, float, bool] | None,
             law: LoopLaw | None = None) -> OpBody:
    """The position loop (``run_loop``), or open/closed modulation (``modulate``).

    Each tick: read the encoder, compute u, drive the path at u for one tick, log a
    (time ns, reference counts, counts, u) record every ``every`` ticks (into a
    :class:`LoopLog`, ``op.data``, set up at once).

    Parameters
    ----------
    ticks, every : int
        Loop ticks to run; log one record every ``every`` ticks.
    t_ref, c_ref : ndarray
        Piecewise-linear reference: times (s from the start) and counts.
    mod : (u0, amp_u, freq_hz, closed_loop) or None
        Modulation u0 + amp_u sin(2 pi freq_hz t): the whole u (open loop) or added to the
        loop's u_raw around the held reference (closed loop); None for ``run_loop``.
    law : LoopLaw, optional
        The state to continue (a held loop); default a fresh law from the settings.

    With ``host.settle_s`` > 0 a ``run_loop`` ends early once the reference has reached its
    last point and the loop has rested for ``settle_s``. The loop's state and last
    reference stay in ``op.extra`` (``ticker``, ``ref_counts``) for a hold. Stretches of
    ticks run in the plant kernel (``_LoopKernel``) when it can run them exactly as the
    Python tick here does (:attr:`sim.plant.Plant.loop_kernel`), else tick by tick here.
    """
    op.data = LoopLog(-(-ticks // every) + 1)
    return _loop_body(host, op, ticks, every, t_ref, c_ref, mod, law)


def _loop_body(host: Host, op: Operation, ticks: int, every: int, t_ref: np.ndarray,
               c_ref: np.ndarray, mod: tuple[float, float, float, bool] | None,
               law: LoopLaw | None) -> OpBody:
    """The generator of :func:`loop_run`."""
    ticker = LoopTicker(host, law)
    plant, T = host.plant, ticker.T
    closed = mod is None or mod[3]
    u0 = mod[0] if mod else 0.0
    um = mod[1] if mod else 0.0
    wm = 2.0 * math.pi * mod[2] if mod else 0.0
    tr = t_ref.tolist()
    cr = c_ref.tolist()
    nref = len(tr)
    seg = 0
    settle_ticks = (int(round(host.settle_s / T)) if mod is None and host.settle_s > 0
                    else 0)
    rested = 0
    t_last = tr[-1]
    op.extra["ticker"] = ticker
    t0 = plant.t
    data = op.data
    trace = host.truth_trace
    ref_c = float(cr[0])
    # the tick's parts inlined (LoopTicker.read, control, drive, step: the same arithmetic),
    # and a yield every `per_yield` ticks: at 1 kHz the Python around the kernel's step is
    # the loop's cost (one tick at a time when paced to the wall clock)
    law = ticker.law
    tick = law.tick
    to_rad, cpr2pi, b = ticker.to_rad, ticker.cpr2pi, ticker.beta
    b1 = 1.0 - b
    f = ticker.forces
    q1, q2, q0 = f.q1, f.q2, f.q0
    u_first, inv_du, last_j, risky = f.u_first, f.inv_du, f.n - 2, f.risky
    steps, dts, nsub = plant.steps, ticker.dts, ticker.nsub
    per_yield = 1 if host.realtime else max(1, int(BATCH_S / T))
    open_loop = mod is not None and not closed
    # between two yields nothing changes the film or the frequency (the device refuses
    # drive commands while an operation runs): after Plant.steps has checked them at the
    # first tick of a stretch, the kernel is called directly (-1: it lacked a discretisation)
    krun = plant._krun if plant.batches else None
    x_env, ring, fresh = plant.x, plant.freq > 0.0, True
    kern = _LoopKernel(ticker, every, tr, cr, mod, settle_ticks, t0, data, trace) \
        if plant.loop_kernel and plant.kernel else None
    i = 0
    try:
        while i < ticks:
            if kern is not None and kern.usable():
                # the ticks up to the next yield in C (they end early for the tracker's hook,
                # the settle end, or a tick that needs the Python below)
                stop = min(ticks, (i // per_yield + 1) * per_yield)
                status, i, seg, rested, ref_c = kern.ticks(i, stop, seg, rested, ref_c)
                op.extra["ref_counts"] = ref_c
                if status == _K_HOOK or status == _K_SETTLED:
                    plant._run_hook()
                    if status == _K_SETTLED:
                        return
                if i == stop and i % per_yield == 0:
                    yield
                fresh = True
                if status != _K_PYTHON:
                    continue
            if kern is not None:
                kern.sync()              # a Python tick next: the law from the kernel's state
            t = i * T
            if not plant.encoder_ok:
                counts = host.last_counts
                if closed:
                    host.encoder_lost(op)
                    return
            else:
                counts = math.floor((b1 * plant.th1 + b * plant.th2) * cpr2pi)
                host.last_counts = counts
            if open_loop:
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
            # drive the path at u for the tick (LoopTicker.drive)
            host.u = u
            x = (u - u_first) * inv_du
            j = int(x)
            if j < 0:
                j, w = 0, 0.0
            elif j > last_j:
                j, w = last_j, 1.0
            else:
                w = x - j
            plant.q = q = (q1[j] + w * (q1[j + 1] - q1[j]), q2[j] + w * (q2[j + 1] - q2[j]),
                           q0[j] + w * (q0[j + 1] - q0[j]))
            if risky:
                host.apply_drive()      # evaluates currents; may end the drive AMP_FAULT
                if not op.running:
                    return
            if i % every == 0:
                # ns(t0 + t) and int(round(ref_c)): t0 + t >= 0, and round() of a float is an int
                data.append((round((t0 + t) * 1e9), round(ref_c), counts, u))
                if trace is not None:
                    trace.append((plant.t, plant.encoder_angle, plant.th1, u))
            op.extra["ref_counts"] = ref_c
            if settle_ticks and t >= t_last:
                rested = rested + 1 if law.resting else 0
                if rested >= settle_ticks:
                    if i % every:
                        data.append((round((t0 + t) * 1e9), round(ref_c), counts, u))
                        if trace is not None:
                            trace.append((plant.t, plant.encoder_angle, plant.th1, u))
                    steps(dts, nsub)
                    return
            if fresh or krun is None or risky:
                steps(dts, nsub)          # checks the kernel's bindings (or steps in Python)
                x_env, fresh = plant.x, False
            elif krun(x_env, q, dts, nsub, ring) < 0:
                steps(dts, nsub)
            if i % per_yield == per_yield - 1:
                yield
                fresh = True
            i += 1
    finally:
        if kern is not None:
            kern.sync()          # the law gets its state back: a hold goes on from it
