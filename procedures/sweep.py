"""Steady-speed sweep (section 4.2.2, Fig. 14): step u, wait for steady rotation, record.

For each u of a grid the FPGA drives the control path at u (``ramp_to_u``: slew-limited),
then the encoder is captured in consecutive device-timed windows of ``window_s`` at
``rate_hz``; the mean speed of each window is the least-squares slope of its angles. The
point is **steady** when two consecutive windows' mean speeds differ by at most
``max(drift_abs_rad_s, drift_rel |w|)``, and gives up (recorded with ``steady = False``)
after ``timeout_s`` of device time. The last window is the measurement: mean speed and its
spread (standard deviation of the windowed velocity, :func:`drivers.encoder.velocity` over
``velocity_window_s``: quantisation, torsional ripple, bearing noise). The host never
sleeps: every wait is an encoder capture the device times.

Why this criterion and what it leaves: near steady state the speed approaches its final
value exponentially with the mechanical time constant ``tau = J / (c1 + 2 c2 |w|)``, so a
change ``d`` between two windows of length T leaves ``~ d tau / T`` still to come. The
defaults (T = 1 s, 0.5 % or 2 mrad/s) keep that below ~1 % for tau up to 2 s; a heavier rotor
wants a longer window (``--window``).

Then a sensor capture (``procedures.capture.capture_current``) at the same u gives A_f, A_b,
hence SWR^-1 at that u *as driven now* (rather than the calibration's verification curve:
the same capture yields the wave amplitudes the physical Eq. 29 fit needs, and it follows any
drift since the calibration). Every point is appended to the run's ``points`` stream as it
completes and every encoder window to ``encoder`` (raw device times and counts), so an
interrupted sweep keeps what it measured; ``--resume`` continues it (:func:`resume_state`).

The grid: ``points`` values from ``u_min`` to ``u_max``, in the ``order`` ``up``, ``down`` or
``random`` (seeded), and with ``up_down`` the reverse pass after it (the turning point is not
repeated). An up-and-down pass shows the dead zone's hysteresis: approached from rest an
edge is where the film torque exceeds the bearing's breakaway torque, approached from
rotation where it falls below the Coulomb friction.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, fields
from typing import TYPE_CHECKING, Any

import numpy as np

from labctl.core.errors import InputError
from procedures import tracking
from procedures.capture import capture_current, energise

if TYPE_CHECKING:  # pragma: no cover
    from drivers import Bench
    from labctl.core.sink import RunSink

ORDERS = ("up", "down", "random")
#: Most encoder samples one window may log (the FPGA's log memory holds 2^20).
MAX_WINDOW_SAMPLES = 1 << 20

POINT_COLUMNS: dict[str, Any] = {
    "index": ("1", "int32"),
    "pass_index": ("1", "int32"),
    "u": ("1", "float64"),
    "speed": ("rad/s", "float64"),
    "spread": ("rad/s", "float64"),
    "change": ("rad/s", "float64"),
    "residual": ("rad/s", "float64"),
    "steady": ("1", "bool"),
    "windows": ("1", "int32"),
    "settle_time": ("s", "float64"),
    "x": ("m", "complex128", (3,)),
    "A_f": ("m", "complex128"),
    "A_b": ("m", "complex128"),
    "swr_inv": ("1", "float64"),
    "twr": ("1", "float64"),
    "rms": ("m", "float64"),
    "t": ("s", "float64"),
    "resumed": ("1", "bool"),
    "freq_hz": ("Hz", "float64"),
}
ENCODER_COLUMNS: dict[str, Any] = {
    "point": ("1", "int32"),
    "window": ("1", "int32"),
    "t": ("s", "float64"),
    "counts": ("1", "int64"),
}


@dataclass(frozen=True)
class SweepParams:
    """Settings of one sweep (SI units; u dimensionless in [-1, 1]).

    Attributes
    ----------
    u_min, u_max, points, order, up_down, seed
        The grid (see the module docstring); ``seed`` orders a ``random`` sweep.
    k, freq_hz
        Working wavenumber (for the sensors' T) and drive frequency, Hz.
    window_s, rate_hz
        Encoder window length (s, device time) and sample rate (Hz).
    drift_abs_rad_s, drift_rel
        Steady when two consecutive windows differ by <= max(abs, rel |w|).
    timeout_s
        Device time per point after which it is recorded as not steady, s.
    stop_speed_rad_s
        |w| at or below this is "not rotating" (the dead zone), rad/s.
    velocity_window_s
        Window of the velocity estimate whose spread is reported, s.
    n_periods
        Drive periods of the sensor capture at each u (default 2800, 0.1 s at 28 kHz: the
        sensor noise on |A|^2, hence on the film torque, falls as 1/sqrt(N); 64 periods
        would leave ~0.5 %, which the Eq. 29 fit amplifies into c0 and c1).
    """

    u_min: float = -1.0
    u_max: float = 1.0
    points: int = 41
    order: str = "up"
    up_down: bool = False
    seed: int = 0
    k: int = 11
    freq_hz: float = 28000.0
    window_s: float = 1.0
    rate_hz: float = 200.0
    drift_abs_rad_s: float = 0.0005
    drift_rel: float = 0.001
    timeout_s: float = 60.0
    stop_speed_rad_s: float = 0.002
    velocity_window_s: float = 0.05
    n_periods: int = 2800
    #: follow the ring's resonance with the FPGA's tracker (``--track``, resolved)
    track: bool = False

    def validate(self) -> None:
        """Refuse settings out of range (InputError naming the option)."""
        for name, v in (("--u-min", self.u_min), ("--u-max", self.u_max)):
            if not (math.isfinite(v) and -1.0 <= v <= 1.0):
                raise InputError(f"{name} {v:g} is outside [-1, 1], the range of u",
                                 hint="u = +-1 is the pure travelling wave of either direction")
        if not self.u_min < self.u_max:
            raise InputError(f"--u-min {self.u_min:g} must be below --u-max {self.u_max:g}")
        if not 2 <= self.points <= 10001:
            raise InputError(f"--points {self.points}: need 2..10001 u values")
        if self.order not in ORDERS:
            raise InputError(f"--order {self.order!r}: expected one of {', '.join(ORDERS)}")
        if not (self.window_s > 0 and self.rate_hz > 0):
            raise InputError("--window and --rate must be > 0")
        n = self.window_s * self.rate_hz
        if not 20 <= n <= MAX_WINDOW_SAMPLES:
            raise InputError(f"--window {self.window_s:g} s at --rate {self.rate_hz:g} Hz gives "
                             f"{n:.0f} encoder samples; need 20..{MAX_WINDOW_SAMPLES}",
                             hint="a speed needs enough samples; the log memory holds 2^20")
        if not (self.drift_abs_rad_s > 0 and self.drift_rel >= 0):
            raise InputError("--drift-tol must be > 0 rad/s and --drift-rel >= 0")
        if not self.timeout_s >= 2 * self.window_s:
            raise InputError(f"--timeout {self.timeout_s:g} s must allow two windows "
                             f"({2 * self.window_s:g} s): steadiness compares two")
        if not self.stop_speed_rad_s > 0:
            raise InputError("--stop-speed must be > 0 rad/s")
        if not 0 < self.velocity_window_s <= self.window_s:
            raise InputError("the velocity window must be in (0, --window]")
        if not 1 <= self.n_periods <= 10_000_000:
            raise InputError(f"sensor capture of {self.n_periods} periods: 1..1e7")

    @property
    def grid(self) -> np.ndarray:
        """The u values of one pass, increasing."""
        return np.linspace(self.u_min, self.u_max, self.points)

    def schedule(self) -> list[tuple[int, float]]:
        """``(pass_index, u)`` in the order they are measured."""
        g = self.grid
        if self.order == "down":
            first = g[::-1]
        elif self.order == "random":
            first = g[np.random.default_rng(self.seed).permutation(g.size)]
        else:
            first = g
        out = [(0, float(u)) for u in first]
        if self.up_down:
            out += [(1, float(u)) for u in first[::-1][1:]]
        return out

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SweepParams:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


@dataclass(frozen=True)
class Settled:
    """Result of waiting for steady rotation at one u (device times, rad/s)."""

    speed: float
    spread: float
    change: float
    residual: float
    steady: bool
    windows: int
    settle_time: float
    t_end: float


def wait_steady(bench: Bench, params: SweepParams,
                record: Callable[[int, Any], None] | None = None) -> Settled:
    """Capture encoder windows until two consecutive mean speeds agree (or the timeout).

    Parameters
    ----------
    bench : Bench
        Driving the u to measure.
    params : SweepParams
        Window, rate, tolerances, timeout.
    record : callable, optional
        ``record(window_index, EncoderLog)`` for every window (the raw log).
    """
    speeds: list[float] = []
    t_first: float | None = None
    n = 0
    while True:
        log = bench.encoder.capture(params.rate_hz, params.window_s)
        bench.check()
        if record is not None:
            record(n, log)
        n += 1
        if t_first is None:
            t_first = float(log.t_s[0]) if log.t_s.size else 0.0
        speeds.append(log.mean_speed())
        w = speeds[-1]
        t_end = float(log.t_s[-1]) + 1.0 / params.rate_hz if log.t_s.size else t_first
        elapsed = t_end - t_first
        left = remaining(speeds)
        tol = max(params.drift_abs_rad_s, params.drift_rel * abs(w))
        steady = abs(left) <= tol
        if steady or elapsed >= params.timeout_s - 1e-9:
            v = log.velocity(params.velocity_window_s)
            spread = float(np.std(v)) if v.size > 1 else math.nan
            change = speeds[-1] - speeds[-2] if n > 1 else math.nan
            return Settled(float(w), spread, float(change), float(left), bool(steady), n,
                           float(elapsed), t_end)


def remaining(speeds: list[float]) -> float:
    """Estimated speed change still to come after the last window, rad/s (inf: unknown).

    An exponential approach changes by a factor ``r = exp(-T / tau)`` from one window to
    the next, so after a change ``d`` there is ``d r / (1 - r)`` left. ``r`` is the ratio of
    the last two changes when they have the same sign (clipped to [0, 0.9]); with only one
    change, or changes of opposite sign (noise, ripple), ``r = 1/2`` (``tau = 1.44 T``).
    """
    if len(speeds) < 2:
        return math.inf
    d = speeds[-1] - speeds[-2]
    r = 0.5
    if len(speeds) >= 3:
        d0 = speeds[-2] - speeds[-3]
        if d0 != 0 and d * d0 > 0:
            r = min(max(d / d0, 0.0), 0.9)
    return d * r / (1.0 - r)


def resume_state(record: Any, bench_id: str | None = None
                 ) -> tuple[SweepParams, dict[str, np.ndarray]]:
    """Parameters and completed points of an interrupted sweep run (for ``--resume``).

    Parameters
    ----------
    record : labctl.core.store.reader.RunRecord
        The earlier run (``open_run(path)``).
    bench_id : str, optional
        The bench now open: the earlier run must have been made on it.

    Raises
    ------
    InputError
        Not a sweep, finished successfully, still running, another bench, or points that do
        not follow its own grid. A sweep whose every point is measured (killed before its
        fits) is accepted: resuming it measures nothing and finishes it.
    """
    name = record.path.name
    if record.procedure != "sweep":
        raise InputError(f"--resume {name}: a {record.procedure!r} run, not a sweep")
    if record.status == "success":
        raise InputError(f"--resume {name}: that sweep finished; nothing to resume",
                         hint="start a new sweep")
    if record.status == "running":
        raise InputError(f"--resume {name}: that sweep is still running in another process")
    if bench_id is not None and record.bench_id and record.bench_id != bench_id:
        raise InputError(f"--resume {name}: it was measured on bench {record.bench_id}, this "
                         f"is bench {bench_id}", hint="resume on the same bench")
    params = SweepParams.from_dict(record.params)
    params.validate()
    data = record.data("points") if "points" in record.groups() else {}
    n = int(len(data.get("u", ())))
    sched = params.schedule()
    if n > len(sched):
        raise InputError(f"--resume {name}: {n} points for a grid of {len(sched)}")
    if n:
        want = np.array([u for _, u in sched[:n]])
        if not (np.allclose(data["u"], want, atol=1e-12, rtol=0)
                and np.array_equal(np.asarray(data["index"]), np.arange(n))):
            raise InputError(f"--resume {name}: its points do not follow its own grid",
                             hint="the file may be damaged; start a new sweep")
    # n == len(sched) is a sweep killed after its last point: resuming it copies the points
    # and produces what the kill prevented (fits, figures, bench state), driving nothing
    return params, {k: np.asarray(v) for k, v in data.items()} if n else {}


def sweep(bench: Bench, run: RunSink, params: SweepParams,
          progress: Callable[[str], None] | None = None, *,
          completed: Mapping[str, Any] | None = None,
          calibration: dict[str, Any] | None = None) -> dict[str, np.ndarray]:
    """Run the sweep on ``bench``, recording into ``run`` (a :class:`labctl.core.store.writer.Run`).

    Parameters
    ----------
    bench : Bench
        Open, with the control path to sweep loaded (a calibration or Eq. 27).
    run : Run
        Gets the streams ``points`` (one row per u) and ``encoder`` (raw logs).
    params : SweepParams
    progress : callable, optional
        Called with a short text after every completed point (it is in the run file by then).
    completed : mapping, optional
        Columns of the points an interrupted sweep completed (:func:`resume_state`): they are
        copied (``resumed = True``; their raw logs stay in the linked run), the rotor is
        brought back to the last one's steady state (a window log with point index -1), and
        the sweep continues with the next point of the schedule.
    calibration : dict, optional
        The calibration swept (its tracking reference, with ``params.track``; default the
        bench's loaded one).

    Returns
    -------
    dict of ndarray
        The ``points`` columns of every point (copied and new), in measurement order.

    Ctrl-C (KeyboardInterrupt) ramps the drive down, outputs and amplifiers off, and
    propagates: the completed points are in the file, the run is marked aborted by the caller.
    """
    params.validate()
    sched = params.schedule()
    pts = run.stream("points", POINT_COLUMNS, signal="speed", axes=["u"],
                     attrs={"grid_points": len(sched)})
    enc = run.stream("encoder", ENCODER_COLUMNS, signal="counts", axes=["t"])
    rows: list[dict[str, Any]] = []
    start = 0
    if completed:
        n = len(completed["u"])
        for i in range(n):
            # an earlier labctl's points have no freq_hz: NaN (not recorded)
            row: dict[str, Any] = {c: np.asarray(completed[c][i]) if c in completed
                                   else np.asarray(np.nan) for c in POINT_COLUMNS
                                   if c != "resumed"}
            row["resumed"] = True
            pts.append(**row)
            rows.append(row)
        start = n
    say = progress or (lambda _m: None)

    def log_window(point: int) -> Callable[[int, Any], None]:
        def rec(window: int, log: Any) -> None:
            m = log.t_s.size
            enc.append_many(point=np.full(m, point, np.int32), window=np.full(m, window,
                                                                                np.int32),
                            t=log.t_s, counts=log.counts)
        return rec

    if start == len(sched):  # every point measured: nothing to drive
        return {c: np.array([r[c] for r in rows]) for c in POINT_COLUMNS}
    bench.fpga.frequency_hz = params.freq_hz
    try:
        energise(bench)
        track = tracking.engage(bench, params.track, calibration)
        if start:
            # restore the rotor's history: the dead zone is hysteretic, so continue from the
            # last completed point's steady state, not from rest
            bench.fpga.ramp_to_u(sched[start - 1][1])
            wait_steady(bench, params, log_window(-1))
        for i in range(start, len(sched)):
            pass_index, u = sched[i]
            bench.fpga.ramp_to_u(u)
            st = wait_steady(bench, params, log_window(i))
            # the ring settled long before the rotor did: one capture, no extra wait
            cap = capture_current(bench, params.k, settle_s=0.0, n_periods=params.n_periods)
            row = {"index": i, "pass_index": pass_index, "u": u, "speed": st.speed,
                   "spread": st.spread, "change": st.change, "residual": st.residual,
                   "steady": st.steady, "windows": st.windows, "settle_time": st.settle_time,
                   "x": cap.x, "A_f": cap.A_f, "A_b": cap.A_b, "swr_inv": cap.swr_inv,
                   "twr": cap.twr, "rms": cap.rms, "t": cap.t_s, "resumed": False,
                   "freq_hz": tracking.frequency_now(bench, track)}
            pts.append(**row)
            rows.append(row)
            flag = "" if st.steady else f" (not steady after {st.settle_time:.3g} s)"
            say(f"u = {u:+.3f}: {st.speed:+.4f} rad/s{flag}")
    except KeyboardInterrupt:
        bench.safe_off()
        raise
    bench.safe_off()
    return {c: np.array([r[c] for r in rows]) for c in POINT_COLUMNS}
