"""The emulated FPGA board: the protocol's state machine, driving the plant.

:class:`Device` is the device side of docs/protocol.md, independent of any byte stream:
:meth:`Device.handle` takes one request message (a frame payload that passed its CRC) and
returns the messages to send back; :meth:`Device.poll` advances a running long operation by
a slice of computation and checks the watchdog. :mod:`sim.emulator` moves the bytes.

Time. The device clock is the plant's emulated time. Idle time (no long operation running)
passes at the wall-clock rate: every request first brings the plant up to date with the
wall time elapsed since the last one (``idle="frozen"`` skips that, for deterministic
tests). A long operation runs in emulated time: as fast as the computer allows
(``realtime=False``), or paced to the wall clock (``realtime=True``). Its wall-clock
computing time is not added to the clock afterwards. The watchdog counts wall-clock time
since the last request frame, also while a long operation runs (capability
``op_watchdog``: an expiry ends the operation ``WATCHDOG``); ``[emulator.firmware]
op_watchdog = false`` emulates a firmware that holds it during operations.

Long operations (:mod:`sim.operations`) are generators stepping the plant;
:meth:`Device.poll` resumes the running one for at most a time budget, so the serving loop
keeps answering ``status``/``abort`` between slices. One operation at a time; the state
machine of protocol section 5. The amplifiers are :mod:`sim.amplifier_rack`, the loaded
control path :mod:`sim.control_path`.
"""

from __future__ import annotations

import cmath
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from drivers import codec as C
from drivers import protocol as P
from drivers.looplaw import POWER_UP, REST_OFF
from sim import operations
from sim.amplifier_rack import AmplifierRack
from sim.control_path import LoadedPath, PathForces, path_forces
from sim.operations import (
    HOOK_MARGIN,
    EncoderLog,
    LoopLog,
    LoopTicker,
    OpBody,
    Operation,
    encoder_capture,
    loop_run,
    ns,
    sensor_capture,
)
from sim.plant import BATCH_S, IDLE_DT, MAX_DT, Plant, PlantParams, plant_params
from sim.tracker import Tracker

ST = P.Status
MODEL = "labctl-emu"
FIRMWARE = "sim-1.0"
#: protocol 1.0's capabilities; ``[emulator.firmware] loop_rest`` adds ``CAP_LOOP_REST``,
#: ``op_watchdog`` ``CAP_OP_WATCHDOG``
CAPABILITIES = P.CAP_DRIVE | P.CAP_SENSORS | P.CAP_ENCODER | P.CAP_LOOP | P.CAP_AMPLIFIER
#: longest long operation, device time, s
MAX_OP_S = 3600.0
#: idle time is stepped in stretches this long (s) until the plant is settled, then jumped
SETTLE_S = 0.05
#: settled: the envelopes and the film the same to this, relative, a stretch apart (they
#: converge to their held-drive values to the last bits)
SETTLE_TOL = 1e-12
#: settled: the rotor's speeds and twist the same to this, relative, a stretch apart (a
#: turning rotor's steady speed wanders at ~1e-10 from the rounding of its growing angles;
#: at 1e-8 per stretch the speed left to settle moves the angle by well under a count)
SETTLE_TOL_ROTOR = 1e-8


class Refused(Exception):
    """A request the device answers with an error status (internal control flow)."""

    def __init__(self, status: ST, detail: str) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail


class Device:
    """The emulated FPGA board (and its amplifier rack) on one port.

    Parameters
    ----------
    params : dict
        ``EmulatorSpec.params`` (the ``[emulator]`` section, defaults filled).
    stator : dict
        The bench's ``[stator]`` table.
    serial : str
        Serial number reported by ``identify`` (the bench id), at most 16 ASCII bytes.
    realtime : bool
        Pace long operations to the wall clock.
    idle : {"wall", "frozen"}
        Whether idle time passes (at the wall-clock rate) or stands still.
    clock : callable
        Wall clock, s (monotonic); injectable for tests.
    """

    def __init__(self, params: dict[str, Any], stator: dict[str, Any], serial: str, *,
                 realtime: bool = False, idle: str = "wall",
                 clock: Callable[[], float] = time.monotonic) -> None:
        if idle not in ("wall", "frozen"):
            raise ValueError(f"idle must be 'wall' or 'frozen', got {idle!r}")
        self.prm: PlantParams = plant_params(params, stator)
        self.plant = Plant(self.prm)
        # the film at the nominal frequency now, not in the first set_frequency (whose
        # reply would wait ~1 s for it: longer than a host's reply timeout)
        self.plant.prepare_film(self.prm.nominal_freq)
        self.serial = serial[:16]
        self.realtime = realtime
        self.idle = idle
        self.clock = clock
        #: the bulk paths (sim.operations.FAST when the device is built)
        self.fast = operations.FAST
        n = self.prm.n
        self.n = n
        # drive
        self.freq = 0.0
        self.outputs = False
        self.drive_mode = P.DriveMode.DIRECT
        self.amp_cmd = np.zeros(n)
        self.phase_cmd = np.zeros(n)
        self.ramp: tuple[float, float, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None \
            = None
        self.path: LoadedPath | None = None
        self.u = 0.0
        self.loop = dict(POWER_UP)
        self.loop_rest = bool(params.get("firmware", {}).get("loop_rest", True))
        firmware = params.get("firmware", {})
        self.op_watchdog = bool(firmware.get("op_watchdog", True))
        self.track = bool(firmware.get("track", True))
        self.capabilities = (CAPABILITIES | (P.CAP_LOOP_REST if self.loop_rest else 0)
                             | (P.CAP_OP_WATCHDOG if self.op_watchdog else 0)
                             | (P.CAP_TRACK if self.track else 0))
        #: the frequency tracker (None: off) and the state of the last one (track_status)
        self.tracker: Tracker | None = None
        self.track_last: dict[str, Any] | None = None
        self._track_rng = np.random.default_rng([self.prm.seed, 3])
        self._track_inputs: np.ndarray | None = None
        self._track_cont = (0j, 0j, 0j, 0j)
        self.rest: dict[str, Any] = dict(REST_OFF)
        self.end_mode = P.EndMode.KEEP
        self.settle_s = 0.0
        #: a finished loop still closed on its last reference (EndMode.HOLD), and the idle
        #: time (s) not yet ticked
        self.holding: tuple[LoopTicker, float] | None = None
        self._hold_carry = 0.0
        # watchdog
        self.watchdog_s = 2.0
        self.watchdog_tripped = False
        now = clock()
        self.last_rx = now
        self.wall_sync = now
        # amplifier rack, encoder
        self.rack = AmplifierRack.from_params(self.prm, params.get("faults", {}))
        self.plant.encoder_ok = not bool(params.get("faults", {}).get("encoder_lost", False))
        # long operations
        self.op: Operation | None = None
        self._op_counter = 0
        self._events: list[bytes] = []
        self.last_counts = self.plant.encoder_counts()
        self.truth_trace: list[tuple[float, float, float, float]] | None = None
        self.stats: dict[str, int] = {"requests": 0, "errors": 0, "ops": 0}

    # ================================================================== time

    @property
    def now_ns(self) -> int:
        return ns(self.plant.t)

    @property
    def op_running(self) -> bool:
        return self.op is not None and self.op.running

    def sync(self, wall: float | None = None) -> None:
        """Bring idle time up to ``wall`` (no-op while an operation runs or when frozen)."""
        wall = self.clock() if wall is None else wall
        if self.op_running:
            return
        dt = wall - self.wall_sync
        self.wall_sync = max(self.wall_sync, wall)
        if dt <= 0 or self.idle == "frozen":
            return
        self._advance_idle(dt)

    def idle_for(self, duration_s: float) -> None:
        """Let ``duration_s`` of idle time pass now (a held loop ticks, a ramp runs), as the
        wall clock would: how a test with frozen idle lets the bench settle. No-op while an
        operation runs."""
        if not self.op_running and duration_s > 0:
            self._advance_idle(float(duration_s))

    def _advance_idle(self, duration: float) -> None:
        plant = self.plant
        if self.holding is not None:
            duration = self._advance_hold(duration)
        while self.ramp is not None and duration > 1e-12:
            if self.fast:
                left = self._idle_ramp_steps(duration)
                if left < duration:
                    duration = left
                    self._end_ramp_if_done()
                    continue
            dt = min(MAX_DT, duration)
            self.apply_drive()
            plant.step(dt)
            duration -= dt
            self._end_ramp_if_done()
        if duration > 1e-12:
            self.apply_drive()
            max_dt = IDLE_DT if duration > 1.0 else MAX_DT
            if self.fast:
                self._advance_settled(duration, max_dt)
            else:
                plant.advance(duration, max_dt)

    def _idle_ramp_steps(self, duration: float) -> float:
        """The steps of :meth:`_advance_idle`'s ramp loop (``min(MAX_DT, left)`` each) while
        the ramp runs, up to :data:`sim.plant.BATCH_S` of them and not up to the tracker's
        next window, their drive from :meth:`ramp_drive` in one pass; returns the idle time
        left (``duration`` itself when no step could go this way)."""
        plant = self.plant
        assert self.ramp is not None
        end = self.ramp[0] + self.ramp[1] - 1e-12
        stop = plant.hook_next - HOOK_MARGIN if plant.hook is not None else math.inf
        t, left = plant.t, duration
        ts: list[float] = []
        dts: list[float] = []
        lefts: list[float] = []
        while left > 1e-12 and t < end and len(ts) < int(BATCH_S / MAX_DT):
            dt = min(MAX_DT, left)
            if t + dt >= stop:
                break
            ts.append(t)
            dts.append(dt)
            t += dt
            left -= dt
            lefts.append(left)
        if not ts:
            return duration
        qs, inputs, ok = self.ramp_drive(ts)
        if ok == 0:
            return duration
        hook, plant.hook = plant.hook, None        # no step reaches the window
        try:
            operations.ramp_steps(plant, qs[:ok], dts[:ok])
        finally:
            plant.hook = hook
        plant.inputs = inputs[ok - 1]
        return lefts[ok - 1]

    def _advance_settled(self, duration: float, max_dt: float) -> None:
        """:meth:`Plant.advance` over ``duration`` s with the drive held, at a cost that does
        not grow with it: stepped in stretches of :data:`SETTLE_S` until one leaves the
        plant settled (:meth:`_settled`), the rest then jumped in one go, whole steps of
        ``max_dt``: the envelopes by their exact solution for a held drive, the rotor at
        rest or turning at its constant speed; the last partial stretch is stepped. The
        tracker's windows (a hook) and a drifting ring (it never settles) step the whole
        interval."""
        plant = self.plant
        if plant.hook is not None or self.prm.drift:
            plant.advance(duration, max_dt)
            return
        while duration > 2 * SETTLE_S:
            before = self._settle_state()
            plant.advance(SETTLE_S, max_dt)
            duration -= SETTLE_S
            if self._settled(before, self._settle_state()):
                n = math.floor((duration - SETTLE_S) / max_dt)
                if n > 0:
                    jump = n * max_dt
                    if plant.freq > 0.0:
                        # X(t + T) = X_ss + (X - X_ss) e^{-lambda T}, X_ss = G Q (sim.plant)
                        x = plant.x
                        for j, (g, _e, lam) in enumerate(plant._coefficients(max_dt)):
                            ss = g * plant.q[j]
                            x[j] = ss + (x[j] - ss) * cmath.exp(-lam * jump)
                    # both inertias turn at the one steady speed (their own speeds differ
                    # by the torsional pair's rounding noise: over a long jump that would
                    # twist the hub), the momentum-weighted mean of theirs
                    prm = self.prm
                    turn = (prm.j1 * plant.w1 + prm.j2 * plant.w2) / (prm.j1 + prm.j2) * jump
                    plant.t += jump
                    plant.th1 += turn
                    plant.th2 += turn
                    duration -= jump
                break
        plant.advance(duration, max_dt)

    def _settle_state(self) -> tuple:
        p = self.plant
        x1, x2 = p.x[0], p.x[1]
        power = 0.5 * (abs(x1) ** 2 + abs(x2) ** 2)
        return (tuple(p.x), power, p.w1, p.w2, p.th1 - p.th2, p.gap, p.torque,
                p.contact_torque, p.stuck1, p.stuck2, abs(p.th1) + abs(p.th2))

    @staticmethod
    def _settled(a: tuple, b: tuple) -> bool:
        """Two :meth:`_settle_state` snapshots a stretch apart show a settled plant: the
        film the same to :data:`SETTLE_TOL` relative, the speeds and the hub's twist to
        :data:`SETTLE_TOL_ROTOR`, the frictions' sticking unchanged, and the envelopes the
        same to :data:`SETTLE_TOL` too, or so small that the film is at its floor (no wave:
        its torque is exactly zero) at both."""
        def same(u: complex | float, v: complex | float, tol: float = SETTLE_TOL) -> bool:
            return abs(u - v) <= tol * max(abs(u), abs(v))

        ring = (all(same(u, v) for u, v in zip(a[0], b[0], strict=True))
                or (a[1] <= 1e-20 and b[1] <= 1e-20))
        # the twist is a difference of two angles: it carries their rounding (~1e-16 of
        # each per step, a random walk), which grows as they do
        twist = abs(a[4] - b[4]) <= SETTLE_TOL_ROTOR * max(abs(a[4]), abs(b[4])) + 1e-14 * b[10]
        return (ring and twist and same(a[2], b[2], SETTLE_TOL_ROTOR)
                and same(a[3], b[3], SETTLE_TOL_ROTOR)
                and all(same(u, v) for u, v in zip(a[5:8], b[5:8], strict=True))
                and a[8:10] == b[8:10])

    def _advance_hold(self, duration: float) -> float:
        """Tick the held loop over ``duration`` s of idle time; returns the time left over
        when the hold ended on the way (encoder lost, amplifier fault), else 0."""
        assert self.holding is not None
        ticker, ref = self.holding
        total = self._hold_carry + duration
        n = int(total / ticker.T)
        self._hold_carry = total - n * ticker.T
        for i in range(n):
            counts = ticker.read()
            if counts is None or not self.outputs:
                if counts is None:
                    self.outputs_off()
                self.holding = None
                return (n - i) * ticker.T
            ticker.drive(ticker.control(ref, counts, 0.0, 0.0))
            if not self.outputs:
                self.holding = None
                return (n - i) * ticker.T
            ticker.step()
        return 0.0

    def end_hold(self, zero: bool = True) -> None:
        """End a held loop (a drive command or an operation came): u to 0 unless the
        command sets the drive itself."""
        if self.holding is None:
            return
        self.holding = None
        self._hold_carry = 0.0
        if zero:
            self.u = 0.0
            self.apply_drive()

    # ================================================================== drive

    def _commanded(self) -> tuple[np.ndarray, np.ndarray]:
        """Amplitudes and phases the FPGA outputs now (before outputs/amplifiers)."""
        if self.drive_mode == P.DriveMode.PATH and self.path is not None:
            return self.path.at(self.u)
        if self.ramp is not None:
            t0, dur, a0, p0, a1, p1 = self.ramp
            w = min(1.0, max(0.0, (self.plant.t - t0) / dur))
            # phases along the shorter arc
            dp = (p1 - p0 + np.pi) % (2 * np.pi) - np.pi
            return a0 + w * (a1 - a0), p0 + w * dp
        return self.amp_cmd, self.phase_cmd

    def _end_ramp_if_done(self) -> None:
        if self.ramp is not None and self.plant.t >= self.ramp[0] + self.ramp[1] - 1e-12:
            self.ramp = None
            self.apply_drive()      # the target itself, not the last step's ramp value

    def channel_mask(self) -> np.ndarray:
        """1 for channels whose force reaches the ring (outputs on, rack on, no fault)."""
        return self.rack.mask(self.outputs)

    def apply_drive(self) -> None:
        """Evaluate the drive now and hand the actuator inputs to the plant."""
        amp, ph = self._commanded()
        self._check_current(amp)
        inputs = self.channel_mask() * amp * np.exp(-1j * ph)
        self.plant.set_inputs(inputs)

    def _check_current(self, amp: np.ndarray) -> None:
        hit = self.rack.over_limit(amp, self.outputs)
        if hit:
            for r in hit:
                self.rack.over_current[r] = True
            self._amp_fault_event()

    def _amp_fault_event(self) -> None:
        """A fault appeared: the channel stopped; an operation that drives ends AMP_FAULT."""
        op = self.op
        if op is not None and op.running and op.cmd.name in ("modulate", "run_loop"):
            self._finish(ST.AMP_FAULT)
        amp, ph = self._commanded()
        self.plant.set_inputs(self.channel_mask() * amp * np.exp(-1j * ph))

    def outputs_off(self) -> None:
        """Drive outputs off (the emergency stop)."""
        self.holding = None
        self.outputs = False
        self.apply_drive()

    def enter_path_drive(self) -> PathForces:
        """Drive the path at u from now on (a loop starts); the path's modal forces on a fine
        grid of u with the present channel mask (a fault later ends the loop, so they hold
        for the whole run)."""
        assert self.path is not None
        self.drive_mode = P.DriveMode.PATH
        self.ramp = None
        return path_forces(self.path, self.channel_mask(), self.plant.force_matrix,
                           lambda amp: bool(self.rack.over_limit(amp, self.outputs)))

    def ramp_step(self) -> None:
        """Advance a running ``set_drive`` ramp to the present time."""
        if self.ramp is not None:
            self.apply_drive()
            self._end_ramp_if_done()

    def ramp_drive(self, ts: list[float]) -> tuple[np.ndarray, np.ndarray, int]:
        """The running ramp's drive at step start times ``ts`` (s), in one pass: what
        :meth:`ramp_step` would hand the plant before each of those steps.

        Returns the modal forces (K x 3: modes 1, 2, uniform) and actuator inputs (K x n) of
        each step and ``ok``: the steps ``ts[:ok]`` may take them; the first step that starts
        where the ramp ends (the device then switches to the target) or whose drive would
        trip a channel's current, and every later one, must go through :meth:`ramp_step`.
        """
        assert self.ramp is not None
        t0, dur, a0, p0, a1, p1 = self.ramp
        tt = np.asarray(ts, float)
        ok = int(np.searchsorted(tt >= t0 + dur - 1e-12, True))  # ts ascend
        tt = tt[:ok]
        w = np.minimum(1.0, np.maximum(0.0, (tt - t0) / dur))[:, None]
        dp = (p1 - p0 + np.pi) % (2 * np.pi) - np.pi
        amp = a0 + w * (a1 - a0)
        ph = p0 + w * dp
        rack = self.rack
        # AmplifierRack.over_limit for every step: the channels that pass a current
        on = self.outputs and rack.enabled
        live = np.array([on and not rack._latched(r) for r in range(self.n)])
        carry = np.array([not rack.dead[r] for r in range(self.n)])
        cur = np.where(carry, np.where(live, amp * rack.gain_v, 0.0) * rack.a_per_v, 0.0)
        hit = np.flatnonzero((cur > rack.overcurrent_a).any(axis=1))
        if hit.size:
            ok = int(hit[0])
        inputs = self.channel_mask() * amp[:ok] * np.exp(-1j * ph[:ok])
        # the per-step product of Plant.set_inputs, in the same order (not a matrix product,
        # whose blocked sums round differently)
        q = np.einsum("kr,jr->kj", inputs, self.plant._force3)
        return q, inputs, ok

    # ================================================================== requests

    def handle(self, payload: bytes, wall: float | None = None) -> list[bytes]:
        """Process one request message; return the messages to send (reply, events)."""
        wall = self.clock() if wall is None else wall
        self.last_rx = wall      # every frame that passed its CRC restarts the watchdog
        self.sync(wall)
        self.stats["requests"] += 1
        out: list[bytes] = []
        try:
            req = C.decode_request(payload)
        except P.RequestError as exc:
            self.stats["errors"] += 1
            if exc.seq is not None and exc.command_id is not None:
                out.append(C.encode_error(exc.command_id, exc.seq, self.now_ns, exc.status,
                                          exc.detail))
            return out
        name = req.name
        try:
            fields = getattr(self, "_cmd_" + name)(req, payload)
            out.append(C.encode_reply(name, req.seq, self.now_ns, **(fields or {})))
        except Refused as exc:
            self.stats["errors"] += 1
            out.append(C.encode_reply(name, req.seq, self.now_ns, exc.status,
                                      f"{name}: {exc.detail}"))
        except Exception as exc:  # a bug in the emulator must not kill the link
            self.stats["errors"] += 1
            out.append(C.encode_reply(name, req.seq, self.now_ns, ST.INTERNAL,
                                      f"{name}: {type(exc).__name__}: {exc}"))
        out.extend(self.take_events())
        return out

    def take_events(self) -> list[bytes]:
        ev, self._events = self._events, []
        return ev

    def _not_busy(self) -> None:
        if self.op_running:
            assert self.op is not None
            raise Refused(ST.BUSY, f"{self.op.cmd.name} (op {self.op.op_id}) is running")

    # ---------------------------------------------------------------- general

    def _cmd_identify(self, req: P.Message, payload: bytes) -> dict:
        return dict(model=MODEL, serial=self.serial, firmware=FIRMWARE,
                    proto_major=P.PROTOCOL_MAJOR, proto_minor=P.PROTOCOL_MINOR,
                    capabilities=self.capabilities, n_channels=self.n, n_sensors=self.n,
                    encoder_cpr=self.prm.cpr)

    def _cmd_status(self, req: P.Message, payload: bytes) -> dict:
        op = self.op
        return dict(
            outputs_enabled=self.outputs, drive_mode=int(self.drive_mode),
            ramping=self.ramp is not None, freq_hz=self.freq, u=float(self.u),
            path_points=self.path.n_points if self.path else 0,
            path_crc=self.path.crc if self.path else 0, encoder_ok=self.plant.encoder_ok,
            watchdog_s=self.watchdog_s, watchdog_tripped=self.watchdog_tripped,
            op_state=int(op.state) if op else 0, op_cmd=op.cmd.id if op else 0,
            op_id=op.op_id if op else 0, op_seq=op.seq if op else 0,
            op_status=int(op.status) if op else 0,
            op_records=len(op.data) if op else 0,
            op_t_start_ns=ns(op.t_start) if op else 0)

    def _cmd_set_watchdog(self, req: P.Message, payload: bytes) -> None:
        self.watchdog_s = float(req["timeout_s"])

    def _cmd_abort(self, req: P.Message, payload: bytes) -> dict:
        self.end_hold()
        op = self.op
        running = self.op_running
        if running:
            self._finish(ST.ABORTED)
        return dict(op_id=op.op_id if op else 0, was_running=running)

    # ---------------------------------------------------------------- drive

    def _cmd_set_frequency(self, req: P.Message, payload: bytes) -> None:
        self._not_busy()
        self.end_hold()
        self.freq = float(req["freq_hz"])
        self.plant.set_frequency(self.freq)
        if self.tracker is not None:
            self.tracker.freq = self.freq

    def _cmd_set_drive(self, req: P.Message, payload: bytes) -> None:
        self._not_busy()
        self.end_hold(zero=False)
        ch = req["channels"]
        if len(ch) != self.n:
            raise Refused(ST.BAD_VALUE, f"{len(ch)} channel records, the device has {self.n}")
        amp = np.asarray(ch["amplitude"], float).copy()
        ph = np.asarray(ch["phase_rad"], float).copy()
        ramp = float(req["ramp_s"])
        if ramp > 0:
            a0, p0 = self._commanded()
            self.ramp = (self.plant.t, ramp, np.array(a0, float), np.array(p0, float), amp, ph)
        else:
            self.ramp = None
        self.amp_cmd, self.phase_cmd = amp, ph
        self.drive_mode = P.DriveMode.DIRECT
        self.apply_drive()

    def _cmd_output_enable(self, req: P.Message, payload: bytes) -> None:
        self.end_hold(zero=bool(req["enable"]))
        if not req["enable"]:
            if self.op_running:
                self._finish(ST.ABORTED)
            self.outputs_off()
            return
        self._not_busy()
        self._lost_refuse()
        if self.freq <= 0:
            raise Refused(ST.NOT_READY, "no drive frequency (send set_frequency first)")
        self.outputs = True
        self.watchdog_tripped = False
        self.apply_drive()

    def _cmd_load_path(self, req: P.Message, payload: bytes) -> dict:
        self._not_busy()
        self.end_hold()
        if req["n_channels"] != self.n:
            raise Refused(ST.BAD_VALUE, f"n_channels = {req['n_channels']}, the device has "
                                        f"{self.n}")
        pts = req["points"]
        npnt = int(req["n_points"])
        amp = np.asarray(pts["amplitude"], float).reshape(npnt, self.n).copy()
        ph = np.asarray(pts["phase_rad"], float).reshape(npnt, self.n).copy()
        self.path = LoadedPath(float(req["u_min"]), float(req["u_max"]), amp, ph,
                               C.path_crc(payload))
        if self.drive_mode == P.DriveMode.PATH:
            self.apply_drive()
        return dict(path_crc=self.path.crc)

    def _cmd_set_u(self, req: P.Message, payload: bytes) -> None:
        self._not_busy()
        self.end_hold(zero=False)
        if self.path is None:
            raise Refused(ST.NOT_READY, "no control path loaded (send load_path first)")
        self.u = float(req["u"])
        self.drive_mode = P.DriveMode.PATH
        self.ramp = None
        self.apply_drive()

    # ---------------------------------------------------------------- loop

    def _cmd_configure_loop(self, req: P.Message, payload: bytes) -> None:
        self._not_busy()
        self.end_hold()
        self.loop = {k: req[k] for k in POWER_UP}

    def _cmd_configure_rest(self, req: P.Message, payload: bytes) -> None:
        if not self.loop_rest:
            raise Refused(ST.UNKNOWN_COMMAND, "this firmware has no loop rest band "
                                              "(protocol 1.0)")
        self._not_busy()
        self.end_hold()
        self.rest = {k: req[k] for k in REST_OFF}
        self.end_mode = P.EndMode(int(req["end_mode"]))
        self.settle_s = float(req["settle_s"])

    def _cmd_get_position(self, req: P.Message, payload: bytes) -> dict:
        return dict(counts=self._counts(), encoder_ok=self.plant.encoder_ok)

    def _counts(self) -> int:
        """Encoder counts (frozen at the last reading while the signal is lost)."""
        if self.plant.encoder_ok:
            self.last_counts = self.plant.encoder_counts()
        return self.last_counts

    # ---------------------------------------------------------------- amplifiers

    def _cmd_amp_enable(self, req: P.Message, payload: bytes) -> None:
        self.end_hold()
        if not req["enable"]:
            if self.op_running:
                self._finish(ST.ABORTED)
            self.rack.enabled = False
            self.apply_drive()
            return
        self._not_busy()
        latched = self.rack.latched_channels()
        if latched:
            raise Refused(ST.AMP_FAULT, f"fault latched on channel(s) "
                                        f"{', '.join(map(str, latched))}; amp_clear_faults")
        self.rack.enabled = True
        self.apply_drive()

    def _cmd_amp_status(self, req: P.Message, payload: bytes) -> dict:
        amp, _ = self._commanded()
        return self.rack.status(amp, self.outputs)

    def _cmd_amp_clear_faults(self, req: P.Message, payload: bytes) -> dict:
        self._not_busy()
        self.rack.clear_faults()
        self.apply_drive()
        return dict(faults_left=any(self.rack.dead))

    def inject_amp_fault(self, channel: int, kind: str) -> None:
        """Fault injection: ``overcurrent``, ``dead`` or ``trip`` on channel 1..n."""
        self.rack.inject(channel, kind)
        self._amp_fault_event()

    def set_encoder_lost(self, lost: bool) -> None:
        """Fault injection: the encoder signal goes (True) or comes back (False)."""
        if lost:
            self._counts()           # remember the last good reading
        self.plant.encoder_ok = not lost

    # ---------------------------------------------------------------- long operations

    def _start(self, req: P.Message, duration: float, records: int,
               gen_factory: Callable[[Operation], OpBody],
               **extra: Any) -> dict:
        self._op_counter = self._op_counter % 0xFFFF + 1
        op = Operation(self._op_counter, req.command, req.seq, self.plant.t, duration, records,
                       wall_start=self.clock(), extra=extra)
        self.op = op
        op.gen = gen_factory(op)
        self.stats["ops"] += 1
        return dict(op_id=op.op_id, duration_s=duration, records=records)

    def _finish(self, status: ST) -> None:
        op = self.op
        assert op is not None
        if not op.running:
            return
        op.end(status)
        if op.cmd.name == "run_loop" and self.outputs and self.end_mode != P.EndMode.KEEP:
            if status == ST.OK and self.end_mode == P.EndMode.HOLD:
                self.holding = (op.extra["ticker"], float(op.extra["ref_counts"]))
                self._hold_carry = 0.0
            else:
                self.u = 0.0            # ended, aborted or failed: no stale u
        if op.cmd.name in ("modulate", "run_loop"):
            self.apply_drive()          # the exact path at the last u
        self._end_ramp_if_done()
        self.wall_sync = self.clock()     # computing time is not device time
        if not self.op_watchdog:
            # a firmware that held the watchdog during the operation restarts its count at
            # the end; one that kept counting goes on counting from the last request (a
            # host that died just before the end must not win another watchdog period)
            self.last_rx = self.wall_sync
        self._events.append(C.encode_event(
            "op_done", op.seq, self.now_ns, status, op_id=op.op_id, op_cmd=op.cmd.id,
            records=len(op.data), t_start_ns=ns(op.t_start)))

    def poll(self, wall: float | None = None, budget_s: float = 0.005) -> list[bytes]:
        """Run the long operation for up to ``budget_s`` of computing; check the watchdog.

        Returns events (``op_done``) to send.
        """
        wall = self.clock() if wall is None else wall
        op = self.op
        if op is not None and op.running and op.gen is not None:
            target = op.t_start + (wall - op.wall_start) if self.realtime else math.inf
            deadline = time.perf_counter() + budget_s
            end = op.run_slice(lambda: self.plant.t, target, deadline)
            if end is not None:
                self._finish(end)
            elif self.op_watchdog:
                self._watchdog(wall)
        elif not self.op_running:
            self._watchdog(wall)
        return self.take_events()

    def _watchdog(self, wall: float) -> None:
        expiry = self.last_rx + self.watchdog_s
        if wall < expiry:
            return
        if self.op_running:
            # the host is gone mid-operation: end it here, the outputs go off below
            self._finish(ST.WATCHDOG)
        if self.outputs or self.rack.enabled:
            self.sync(expiry)
            self.holding = None
            self.outputs = False
            self.rack.enabled = False
            self.amp_cmd = np.zeros(self.n)
            self.ramp = None
            self.watchdog_tripped = True
            self.apply_drive()

    def next_deadline(self, wall: float) -> float:
        """Wall seconds until the device needs :meth:`poll` (watchdog), for the serve loop."""
        if self.op_running:
            return 0.0
        if self.outputs or self.rack.enabled:
            return max(0.0, self.last_rx + self.watchdog_s - wall)
        return math.inf

    def _needs_outputs(self) -> None:
        self._lost_refuse()
        if self.path is None:
            raise Refused(ST.NOT_READY, "no control path loaded (send load_path first)")
        if not self.outputs:
            if self.watchdog_tripped:
                raise Refused(ST.WATCHDOG, "the watchdog turned the outputs off; "
                                           "output_enable(1) first")
            raise Refused(ST.NOT_READY, "outputs are off (output_enable(1) first)")

    def _cmd_capture_sensors(self, req: P.Message, payload: bytes) -> dict:
        self._not_busy()
        self.end_hold()
        if self.freq <= 0:
            raise Refused(ST.NOT_READY, "no drive frequency (send set_frequency first)")
        self._lost_refuse()
        n_per, reps = int(req["n_periods"]), int(req["repeats"])
        duration = n_per * reps / self.freq
        if duration > MAX_OP_S:
            raise Refused(ST.TOO_LARGE, f"{reps} x {n_per} periods = {duration:.4g} s exceeds "
                                        f"{MAX_OP_S:g} s")

        return self._start(req, duration, reps * self.n,
                           lambda op: sensor_capture(self, op, n_per, reps), n_periods=n_per,
                           freq=self.freq)

    def _cmd_capture_encoder(self, req: P.Message, payload: bytes) -> dict:
        self._not_busy()
        self.end_hold()
        rate, dur = float(req["rate_hz"]), float(req["duration_s"])
        n = int(round(rate * dur))
        if n > P.MAX_LOG_RECORDS:
            raise Refused(ST.TOO_LARGE, f"{n} records exceed the log memory "
                                        f"({P.MAX_LOG_RECORDS})")
        if n < 1:
            raise Refused(ST.BAD_VALUE, f"rate_hz * duration_s = {rate * dur:g} < 1 record")
        if not self.plant.encoder_ok:
            raise Refused(ST.NOT_READY, "no encoder signal")

        return self._start(req, dur, n, lambda op: encoder_capture(self, op, rate, n))

    def encoder_lost(self, op: Operation) -> None:
        """The encoder signal went: outputs off, ``op`` ends ``ENCODER_LOST``."""
        self.outputs_off()
        op.extra["end_status"] = ST.ENCODER_LOST

    def _loop_records(self, duration: float, log_every: int) -> tuple[int, int]:
        ticks = max(1, int(round(duration * self.loop["rate_hz"])))
        records = -(-ticks // log_every)
        if records > P.MAX_LOG_RECORDS:
            raise Refused(ST.TOO_LARGE, f"{records} log records exceed the log memory "
                                        f"({P.MAX_LOG_RECORDS}); raise log_every")
        return ticks, records

    def _cmd_run_loop(self, req: P.Message, payload: bytes) -> dict:
        self._not_busy()
        self._needs_outputs()
        if not self.plant.encoder_ok:
            raise Refused(ST.NOT_READY, "no encoder signal")
        dur, every = float(req["duration_s"]), int(req["log_every"])
        ticks, records = self._loop_records(dur, every)
        ref = req["reference"]
        t_ref = np.asarray(ref["t_s"], float)
        c_ref = np.asarray(ref["ref_counts"], float)
        base = float(self._counts()) if req["relative"] else 0.0
        # a held loop goes on: its integrator and derivative state are not reset
        law = self.holding[0].law if self.holding is not None else None
        self.holding = None

        return self._start(req, dur, records,
                           lambda op: loop_run(self, op, ticks, every, t_ref, c_ref + base,
                                               None, law))

    def _cmd_modulate(self, req: P.Message, payload: bytes) -> dict:
        self._not_busy()
        self.end_hold()
        self._needs_outputs()
        closed = bool(req["closed_loop"])
        if closed and not self.plant.encoder_ok:
            raise Refused(ST.NOT_READY, "no encoder signal (closed-loop modulation)")
        dur, every = float(req["duration_s"]), int(req["log_every"])
        ticks, records = self._loop_records(dur, every)
        mod = (float(req["u0"]), float(req["amp_u"]), float(req["freq_hz"]), closed)
        hold = np.array([float(self._counts())])

        return self._start(req, dur, records,
                           lambda op: loop_run(self, op, ticks, every, np.array([0.0]), hold,
                                               mod))

    # ---------------------------------------------------------------- tracker

    def _cmd_configure_tracking(self, req: P.Message, payload: bytes) -> None:
        if not self.track:
            raise Refused(ST.UNKNOWN_COMMAND, "this firmware has no frequency tracker")
        self._not_busy()
        if not req["enable"]:
            self._track_off()
            return
        if len(req["coefs"]) != 2 * self.n:
            raise Refused(ST.BAD_VALUE, f"coefs has {len(req['coefs'])} records, the device "
                                        f"needs 2 x {self.n} (mode-major, sensor-minor)")
        if self.freq <= 0:
            raise Refused(ST.NOT_READY, "no drive frequency (send set_frequency first)")
        if abs(self.freq - float(req["ref_hz"])) > float(req["range_hz"]):
            raise Refused(ST.BAD_VALUE, f"the drive frequency {self.freq:.3f} Hz is outside "
                                        f"ref_hz +- range_hz")
        self.tracker = Tracker(req.fields, self.n, self.freq)
        self.track_last = None
        self.plant.set_hook(self._track_tick, self.tracker.period_s())

    def _track_off(self) -> None:
        if self.tracker is not None:
            self.track_last = self.tracker.status()
            self.track_last["state"] = int(P.TrackState.OFF)
        self.tracker = None
        self.plant.set_hook(None)

    def _cmd_track_status(self, req: P.Message, payload: bytes) -> dict:
        if not self.track:
            raise Refused(ST.UNKNOWN_COMMAND, "this firmware has no frequency tracker")
        if self.tracker is not None:
            return self.tracker.status()
        if self.track_last is not None:
            return dict(self.track_last, freq_hz=self.freq)
        return dict(state=0, reason=0, freq_hz=self.freq, error_hz=0.0, rate_hz_per_s=0.0,
                    ratio=0.0, updates=0, ref_hz=0.0)

    def _lost_refuse(self) -> None:
        last = self.track_last
        if last is not None and last["state"] == int(P.TrackState.LOST):
            raise Refused(ST.TRACK_LOST, "the frequency tracker lost lock ("
                          + P.TrackLoss(last["reason"]).name.lower()
                          + "); configure_tracking first")

    def _track_tick(self) -> None:
        """One detector window of the tracker (called by the plant's hook)."""
        tr, plant = self.tracker, self.plant
        if tr is None:
            return
        sigma = self.prm.noise_m / math.sqrt(2.0 * tr.n_periods)
        amp, ph = self._commanded()
        if self.fast:
            f = tr.update(plant.t, self._track_phasors(sigma), np.asarray(amp, float).tolist(),
                          np.asarray(ph, float).tolist(), self.outputs)
        else:
            C, S, x0, cont = plant.surface()
            x = plant.sensor_phasors(C, S, x0, cont) * plant._sensor_gains
            x = x + sigma * (self._track_rng.standard_normal(self.n)
                             + 1j * self._track_rng.standard_normal(self.n))
            f = tr.update_reference(plant.t, x, np.asarray(amp, float), np.asarray(ph, float),
                                    self.outputs)
        if tr.state == P.TrackState.LOST:
            self.track_last = tr.status()
            self.tracker = None
            plant.hook = None
            plant.hook_next = math.inf
            if self.op_running:
                self._finish(ST.TRACK_LOST)
            self.outputs_off()
            return
        if f != self.freq:
            self.freq = f
            plant.set_frequency(f)
        plant.hook_period = tr.period_s()

    def _track_phasors(self, sigma: float) -> list[complex]:
        """The sensor phasors of a detector window, with noise of rms ``sigma`` (m): what
        Plant.surface and Plant.sensor_phasors give, times the sensor gains, on Python
        scalars (the contamination modes' forces kept while the inputs are the same
        object: Plant.set_inputs makes a new one whenever they change)."""
        plant = self.plant
        if plant.inputs is not self._track_inputs:
            q = plant.modal_forces(plant.inputs).tolist()
            cm, g = self.prm.contamination, self.prm.modal_gain
            self._track_cont = (g * (cm[0] * q[3]), g * (cm[0] * q[4]), g * (cm[1] * q[5]),
                                g * (cm[1] * q[6]))
            self._track_inputs = plant.inputs
        c0, c1, c2, c3 = self._track_cont
        x1, x2, x0 = plant.x
        c, s = plant._cos_kpsi, plant._sin_kpsi
        C = x1 * c - x2 * s
        S = x1 * s + x2 * c
        z = self._track_rng.standard_normal(2 * self.n).tolist()
        n = self.n
        return [(C * ck + S * sk + x0 + c0 * cm + c1 * sm + c2 * cp + c3 * sp) * gain
                + sigma * (z[r] + 1j * z[n + r])
                for r, ((ck, sk, cm, sm, cp, sp), gain)
                in enumerate(zip(plant._sensor_trig, self.prm.sensor_gains, strict=True))]

    # ---------------------------------------------------------------- reads

    def _readable(self, req: P.Message, kind: str) -> Operation:
        op = self.op
        if op is None or req["op_id"] != op.op_id:
            raise Refused(ST.NO_DATA, f"op {req['op_id']} is not the last operation"
                          + (f" (op {op.op_id})" if op else " (none yet)"))
        if op.cmd.name not in kind.split("|"):
            raise Refused(ST.NO_DATA, f"op {op.op_id} was {op.cmd.name}, not {kind}")
        if op.running:
            raise Refused(ST.NO_DATA, f"op {op.op_id} is still running")
        if req["offset"] > len(op.data):
            raise Refused(ST.NO_DATA, f"offset {req['offset']} past the end ({len(op.data)} "
                                      "records)")
        return op

    def _slice(self, req: P.Message, op: Operation, name: str) -> tuple[int, int]:
        lo = int(req["offset"])
        hi = min(lo + int(req["count"]), len(op.data), lo + P.max_records(name))
        return lo, hi

    def _cmd_read_sensors(self, req: P.Message, payload: bytes) -> dict:
        op = self._readable(req, "capture_sensors")
        lo, hi = self._slice(req, op, "read_sensors")
        return dict(op_id=op.op_id, offset=lo, total=len(op.data), n_sensors=self.n,
                    n_periods=op.extra["n_periods"], freq_hz=op.extra["freq"],
                    x=np.asarray(op.data[lo:hi], complex))

    def _cmd_read_encoder_log(self, req: P.Message, payload: bytes) -> dict:
        op = self._readable(req, "capture_encoder")
        lo, hi = self._slice(req, op, "read_encoder_log")
        if isinstance(op.data, EncoderLog):
            t_ns, counts = op.data.columns(lo, hi)
            return dict(op_id=op.op_id, offset=lo, total=len(op.data),
                        records={"t_ns": t_ns, "counts": counts})
        rec = op.data[lo:hi]
        return dict(op_id=op.op_id, offset=lo, total=len(op.data),
                    records={"t_ns": [r[0] for r in rec], "counts": [r[1] for r in rec]})

    def _cmd_read_loop_log(self, req: P.Message, payload: bytes) -> dict:
        op = self._readable(req, "run_loop|modulate")
        lo, hi = self._slice(req, op, "read_loop_log")
        log: LoopLog = op.data       # loop_run's, set up when the operation started
        # the log's arrays, column by column (no Python object per record)
        return dict(op_id=op.op_id, offset=lo, total=len(log), records=log.columns(lo, hi))

    # ================================================================== truth

    def truth(self) -> dict[str, Any]:
        """Plant truth plus the device's own state (what the hardware really does)."""
        out = self.plant.truth()
        amp, ph = self._commanded()
        out.update({
            "outputs_enabled": self.outputs,
            "amplifiers_enabled": self.rack.enabled,
            "drive": {"amplitude": [float(a) for a in amp], "phase_rad": [float(p) for p in ph],
                      "mode": self.drive_mode.name.lower(), "u": float(self.u)},
            "channel_mask": self.channel_mask().tolist(),
            "amp_faults": self.rack.faults_truth(),
            "watchdog_tripped": self.watchdog_tripped,
            "op": None if self.op is None else {
                "op_id": self.op.op_id, "cmd": self.op.cmd.name,
                "state": self.op.state.name.lower(), "status": self.op.status.name,
                "records": len(self.op.data), **{k: v for k, v in self.op.extra.items()
                                                 if isinstance(v, (int, float, str))}},
        })
        return out
