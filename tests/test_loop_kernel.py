"""The loop kernel (sim._plant's ``_kloop`` and ``_ltick``, C) against its specification: the
loop law of drivers/looplaw.py and the Python tick of sim.operations.loop_run.

The kernel performs the Python arithmetic in the same order, so the comparisons here are
exact: the law tick by tick on random inputs (the PID law with every anti-windup, saturation
and dead zone; the settling law through MOVE, braking, FINE, rest, nudges and a twist that
comes back), whole run_loop / modulate operations through the device (log records, ground
truth, the law's state, a held loop after them), and a closed-loop step through the real pty
and drivers, whose step metrics must agree within 1 count / 1 % (they agree exactly).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import sim.plant as plant_mod
from drivers.looplaw import REST_OFF, LoopLaw
from sim import _plant
from sim.fpga_device import Device
from sim.operations import LAW_FIELDS, LoopLog, law_pack, law_unpack
from tests.helpers.device_requests import drive_test_path
from tests.test_plant_kernel import FREQ, LOOP, STATOR, params

COUNT = 2 * math.pi / 16384


def bits(x) -> bytes:
    """Exact comparison, NaN and the sign of zero included."""
    return np.asarray(x, np.float64).tobytes()


def test_law_fields_are_the_laws_slots() -> None:
    assert sorted(LAW_FIELDS) == sorted(LoopLaw.__slots__)
    assert len(LAW_FIELDS) == len(set(LAW_FIELDS))
    law = LoopLaw({**LOOP, "count_rad": COUNT}, 0.25)
    law.tick(1e-3, 0.25)
    other = LoopLaw({**LOOP, "count_rad": COUNT}, 0.0)
    law_unpack(other, law_pack(law))
    assert bits(law_pack(other)) == bits(law_pack(law))
    assert type(other.still) is int and type(other.fine) is bool


def pid_cfg(rng: np.random.Generator) -> dict:
    lo = -rng.uniform(0.2, 1.0)
    return dict(rate_hz=float(rng.choice([1000.0, 500.0, 2000.0])), kp=rng.uniform(0, 40),
                ki=rng.uniform(0, 200), kd=rng.uniform(0, 2), d_filter_hz=rng.uniform(5, 200),
                antiwindup=int(rng.integers(0, 3)), kaw=rng.uniform(0, 50), u_min=lo,
                u_max=rng.uniform(0.2, 1.0), deadzone=rng.uniform(0, 0.2),
                dz_band=rng.uniform(1e-3, 0.1), kff_v=rng.uniform(-2, 2),
                u_bias=rng.uniform(-0.05, 0.05))


def settle_cfg(rng: np.random.Generator) -> dict:
    return dict(pid_cfg(rng), rest_band=rng.uniform(0.2, 1.5) * COUNT,
                rest_exit=rng.uniform(2, 6) * COUNT, rest_still=int(rng.integers(1, 30)),
                nudge_rate=rng.uniform(0.5, 20), brake_decel=rng.uniform(0, 300),
                brake_u=rng.uniform(0, 0.3), brake_hyst=rng.uniform(0.3, 1.0))


def drive_both(cfg: dict, rng: np.random.Generator, n: int) -> dict[str, int]:
    """Tick a Python law and the kernel's on the same inputs from a toy rotor (moves a
    count at a time when |u| beats a breakaway, sometimes springs back: the hub's twist);
    every u and every state must be equal. Returns how often each regime was seen."""
    theta = round(rng.uniform(-50, 50)) * COUNT
    law = LoopLaw({**REST_OFF, **cfg, "count_rad": COUNT}, theta)
    buf = law_pack(law)
    seen = dict(sat=0, frozen=0, braking=0, nudging=0, twist=0, resting=0, fine=0, move=0)
    ref, dref, w = theta, 0.0, 0.0
    for k in range(n):
        if k % 400 == 0:                       # a new target, sometimes a ramp to it
            ref = theta + round(rng.uniform(-60, 60)) * COUNT
            dref = float(rng.choice([0.0, 0.0, rng.uniform(-2, 2)]))
        elif k % 400 == 150:
            dref = 0.0
        ref += dref / cfg["rate_hz"]
        extra = float(rng.choice([0.0, 0.1 * math.sin(0.01 * k)]))
        e = ref - theta
        integ = law.integ
        u = law.tick(e, theta, dref, extra)
        uc = _plant.PlantState._ltick(buf, e, theta, dref, extra)
        assert bits(u) == bits(uc), f"tick {k}: u {u!r} != kernel {uc!r}"
        assert bits(law_pack(law)) == bits(buf), f"tick {k}: state differs"
        seen["sat"] += u in (law.u_lo, law.u_hi)
        seen["frozen"] += law.aw == 1 and law.ki * e != 0 and law.integ == integ
        seen["braking"] += law.braking
        seen["nudging"] += law.nudging
        seen["twist"] += law.n_fail > 0
        seen["resting"] += law.resting
        seen["fine"] += law.fine
        seen["move"] += not law.fine
        # the toy rotor: a speed w from u beyond a breakaway, moving in whole counts
        w = 0.9 * w + (u - law.bias) * 400.0 if abs(u - law.bias) > 0.06 else 0.8 * w
        step = int(w / 100.0)
        if law.nudging and step and rng.random() < 0.3:
            theta += step * COUNT              # it moves, then the twist takes it back
            law.tick(ref - theta, theta, dref, extra)
            _plant.PlantState._ltick(buf, ref - theta, theta, dref, extra)
            theta -= step * COUNT
            w = 0.0
        else:
            theta += step * COUNT
    return seen


@pytest.mark.parametrize("seed", range(6))
def test_pid_law_tick_by_tick_is_the_specs(seed: int) -> None:
    rng = np.random.default_rng([seed, 16])
    seen = dict.fromkeys(("sat", "frozen"), 0)
    for _ in range(6):
        s = drive_both(pid_cfg(rng), rng, 2000)
        for k in seen:
            seen[k] += s[k]
    assert seen["sat"] > 0 and seen["frozen"] > 0, seen


@pytest.mark.parametrize("seed", range(8))
def test_settling_law_tick_by_tick_is_the_specs(seed: int) -> None:
    rng = np.random.default_rng([seed, 17])
    seen = dict.fromkeys(("sat", "braking", "nudging", "twist", "resting", "fine", "move"), 0)
    for _ in range(6):
        s = drive_both(settle_cfg(rng), rng, 3000)
        for k in seen:
            seen[k] += s[k]
    assert all(v > 0 for v in seen.values()), seen


def test_kernel_tick_refuses_a_zero_dead_zone_band_as_python_does() -> None:
    law = LoopLaw({**LOOP, "dz_band": 0.0}, 0.0)
    with pytest.raises(ZeroDivisionError):
        law.tick(0.1, 0.0)
    with pytest.raises(ZeroDivisionError):
        _plant.PlantState._ltick(law_pack(LoopLaw({**LOOP, "dz_band": 0.0}, 0.0)),
                                 0.1, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="length"):
        _plant.PlantState._ltick(np.zeros(3), 0.1, 0.0, 0.0, 0.0)


def test_loop_log_keeps_python_and_kernel_records_in_order() -> None:
    log = LoopLog(2)
    log.append((1, 2, 3, 0.5))
    log.reserve(4)                 # the pending record moves in first, room for 4 more
    assert log.n == 1 and len(log.u) >= 5
    log.ints[1], log.u[1] = (4, 5, 6), 0.25       # as the kernel writes it
    log.n = 2
    log.append((7, 8, 9, -0.125))
    assert len(log) == 3
    assert list(log) == [(1, 2, 3, 0.5), (4, 5, 6, 0.25), (7, 8, 9, -0.125)]
    assert log[1:3] == [(4, 5, 6, 0.25), (7, 8, 9, -0.125)]
    cols = log.columns(0, 3)
    assert cols["counts"].tolist() == [3, 6, 9] and cols["u"].tolist() == [0.5, 0.25, -0.125]
    for k in range(100):           # grows past its capacity
        log.append((k, k, k, float(k)))
    assert len(log) == 103 and list(log)[-1] == (99, 99, 99, 99.0)


# ------------------------------------------------------------------ through the device

REST = dict(rest_band=0.6 * COUNT, rest_exit=4 * COUNT, rest_still=20, nudge_rate=5.0,
            brake_decel=40.0, brake_u=0.1, brake_hyst=0.7)
TRACK = dict(enable=1, ref_hz=FREQ, range_hz=50.0, slew_hz_per_s=5.0, kp=4.0, ki=4.0,
             n_periods=128, min_ratio=0.0, hbw1_hz=20.0, hbw2_hz=20.5, detune1=0.5,
             detune2=-0.5,
             coefs=[(1.0, 2.0, 3e-6, -1e-6), (0.0, 0.5, 1e-6, 0.0), (-1.0, 0.0, 0.0, 2e-6),
                    (0.1, 0.0, 1e-7, 0.0), (0.2, -1.0, -1e-6, 0.0), (0.0, 0.0, 0.0, 0.0)])


def device(loop_kernel: bool, plant_kernel: bool = True, rate_hz: float = 1000.0):
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(plant_mod, "USE_KERNEL", plant_kernel)
        d = Device(params(), STATOR, "k", idle="frozen")
    d.plant.loop_kernel = loop_kernel
    return d, drive_test_path(d, FREQ, **dict(LOOP, rate_hz=rate_hz, deadzone=0.02))


def run(d: Device, req, cmd: str, **fields) -> tuple:
    r = req(cmd, **fields)
    while d.op_running:
        d.poll(budget_s=0.004)
    op = d.op
    assert op is not None
    log = req("read_loop_log", op_id=r["op_id"], offset=0, count=65536)["records"]
    truth = d.plant.truth()
    truth.pop("params")
    law = op.extra["ticker"].law
    return (op.status, [tuple(x) for x in log.tolist()], truth, bits(law_pack(law)), d.u,
            d.last_counts, op.extra.get("ref_counts"))


OPS = [
    ("run_loop", dict(duration_s=0.8, log_every=1, relative=1,
                      reference=[(0.0, 0), (0.1, 0), (0.1, 800)])),
    ("run_loop", dict(duration_s=0.5, log_every=7, relative=1,
                      reference=[(0.0, 0), (0.3, -300), (0.4, -300)])),
    ("modulate", dict(u0=0.0, amp_u=0.2, freq_hz=3.7, closed_loop=1, duration_s=0.5,
                      log_every=1)),
    ("modulate", dict(u0=0.3, amp_u=0.5, freq_hz=2.0, closed_loop=0, duration_s=0.4,
                      log_every=2)),
]


@pytest.mark.parametrize("rate_hz", [1000.0, 500.0])
def test_loop_operations_in_the_kernel_are_the_python_ticks(rate_hz: float) -> None:
    """run_loop (steps, ramps, log_every > 1), closed and open modulation one after the
    other: the kernel's stretches and the Python tick give the same records, truth, law and
    device state."""
    (dk, rk), (dp, rp) = device(True, rate_hz=rate_hz), device(False, rate_hz=rate_hz)
    calls = {"n": 0}
    kloop = dk.plant._kloop

    def counted(*a):
        calls["n"] += 1
        return kloop(*a)

    dk.plant._kloop = counted       # type: ignore[method-assign]
    for cmd, fields in OPS:
        a, b = run(dk, rk, cmd, **fields), run(dp, rp, cmd, **fields)
        assert a == b, f"{cmd} {fields}"
        assert a[0] == 0
    assert calls["n"] > 10


def test_settle_end_and_hold_in_the_kernel_are_the_python_ticks() -> None:
    """The settling law with an early end (settle_s) and the loop held after it (EndMode
    HOLD), ticking in idle time in Python from the state the kernel left: the same records,
    truth samples, state."""
    (dk, rk), (dp, rp) = device(True), device(False)
    ref = [(0.0, 0), (0.05, 0), (0.05, 60)]
    for d, r in ((dk, rk), (dp, rp)):
        r("configure_loop", **dict(LOOP, kp=5.0, ki=0.5, kd=6.0, deadzone=0.05))
        r("configure_rest", **dict(REST, rest_band=50 * COUNT, rest_exit=100 * COUNT),
          end_mode=2, settle_s=0.05)
        d.truth_trace = []
    a = run(dk, rk, "run_loop", duration_s=2.0, log_every=3, relative=1, reference=ref)
    b = run(dp, rp, "run_loop", duration_s=2.0, log_every=3, relative=1, reference=ref)
    assert a == b and a[0] == 0
    assert len(a[1]) < 2000 // 3, "the settle end did not end the run early"
    assert dk.truth_trace == dp.truth_trace and len(dk.truth_trace) == len(a[1])
    assert dk.holding is not None and dp.holding is not None
    for d in (dk, dp):
        d.idle_for(0.3)
    tk, tp = dk.plant.truth(), dp.plant.truth()
    tk.pop("params"), tp.pop("params")
    assert tk == tp and bits(law_pack(dk.holding[0].law)) == bits(law_pack(dp.holding[0].law))


def test_loop_with_the_frequency_tracker_stops_at_its_windows() -> None:
    """The tracker's detector windows (the plant's hook) fall inside a loop run: the kernel
    ends its stretch there, the hook runs, the frequency it sets is the Python tick's."""
    (dk, rk), (dp, rp) = device(True), device(False)
    for r in (rk, rp):
        r("configure_tracking", **TRACK)
    a = run(dk, rk, "run_loop", duration_s=1.0, log_every=1, relative=1,
            reference=[(0.0, 0), (0.1, 0), (0.1, 500)])
    b = run(dp, rp, "run_loop", duration_s=1.0, log_every=1, relative=1,
            reference=[(0.0, 0), (0.1, 0), (0.1, 500)])
    assert a == b
    assert dk.freq == dp.freq
    st = rk("track_status")
    assert st["updates"] > 10, st


def test_the_python_law_never_ticks_in_a_kernel_loop() -> None:
    d, req = device(True)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(LoopLaw, "tick", lambda *a: pytest.fail("the Python law ticked"))
        st = run(d, req, "run_loop", duration_s=0.5, log_every=1, relative=1,
                 reference=[(0.0, 0), (0.1, 0), (0.1, 300)])
    assert st[0] == 0 and len(st[1]) == 500


@pytest.mark.parametrize("kernels", [(False, True), (False, False)])
def test_without_the_loop_kernel_the_python_law_ticks(kernels: tuple[bool, bool]) -> None:
    """The loop kernel off, or the whole plant kernel off (LABCTL_PLANT_KERNEL=0): the
    Python law runs every tick."""
    d, req = device(*kernels)
    n = {"ticks": 0}
    tick = LoopLaw.tick

    def counted(self, *a):
        n["ticks"] += 1
        return tick(self, *a)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(LoopLaw, "tick", counted)
        st = run(d, req, "run_loop", duration_s=0.3, log_every=1, relative=1,
                 reference=[(0.0, 0), (0.1, 0), (0.1, 300)])
    assert st[0] == 0 and n["ticks"] == 300


def test_encoder_lost_and_abort_between_kernel_stretches() -> None:
    """Events between two stretches (the device's requests at a yield): the encoder lost
    ends a closed loop ENCODER_LOST, an abort ABORTED, each with the records up to there."""
    for kind in ("encoder", "abort"):
        out = []
        for lk in (True, False):
            d, req = device(lk)
            r = req("run_loop", duration_s=2.0, log_every=1, relative=1,
                    reference=[(0.0, 0), (0.1, 0), (0.1, 300)])
            for _ in range(3):
                d.poll(budget_s=1e-9)      # one stretch per slice
            if kind == "encoder":
                d.set_encoder_lost(True)
            else:
                req("abort")
            while d.op_running:
                d.poll(budget_s=0.004)
            log = req("read_loop_log", op_id=r["op_id"], offset=0, count=65536)["records"]
            out.append((d.op.status, log.tolist(), d.plant.t, d.outputs))
        assert out[0] == out[1]
        assert 0 < len(out[0][1]) < 2000 and out[0][0] != 0


# ------------------------------------------------------------------ through the pty and drivers

def step_on(loaded, tmp_path, name: str, plant_kernel: bool, loop_kernel: bool, **gains):
    """A 0.2 rad closed-loop step on the built-in bench (its controller, a calibrated line)
    through a pty and the drivers, emulator idle time frozen; returns the loop log."""
    from drivers.bench import SerialBench
    from drivers.fpga import LoopSettings
    from labctl.cli.benchctx import current_calibration
    from labctl.core.benchstate import BenchState
    from sim.emulator import start_emulator

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(plant_mod, "USE_KERNEL", plant_kernel)
        h = start_emulator(loaded.emulator, loaded.config.stator, port="pty", idle="frozen")
    try:
        h.call(lambda d: setattr(d.plant, "loop_kernel", loop_kernel))
        runs = tmp_path / name
        BenchState(runs, h.serial_number).set(
            "calibration", {"line": {"s2": 0.4, "c2": 1.0, "s3": 0.4, "c3": 1.0},
                            "amplitudes": [0.5, 0.5, 0.5]}, source=tmp_path / "c.h5")
        with SerialBench(loaded.config, fpga_url=h.url, lock_dir=tmp_path,
                         timeout=2.0) as bench:
            bench.load_calibration(current_calibration(bench, runs))
            f = bench.fpga
            f.frequency_hz = FREQ
            bench.amplifiers.enable()
            f.output_enable(True)
            f.ramp_to_u(0.0)
            dur = float(gains.pop("dur", 4.0))
            f.configure_loop(LoopSettings.from_controller(loaded.config.controller, **gains))
            log = f.run_loop([(0.0, 0.0), (0.1, 0.0), (0.1, 0.2)], duration_s=dur)
            f.ramp_to_zero()
            f.output_enable(False)
        return log
    finally:
        h.stop()


def test_closed_loop_step_metrics_agree_with_and_without_the_kernel(tmp_path) -> None:
    """The issue's criterion: step metrics within 1 count / 1 % between the loop kernel and
    the Python loop (on the C plant, and with the whole plant in Python); the logs are in
    fact identical record for record."""
    from labctl.core.config import BUILTIN_BENCH, load_bench_file
    from procedures.steptest import step_metrics

    loaded = load_bench_file(BUILTIN_BENCH)
    logs = {k: step_on(loaded, tmp_path, f"r{i}", *k)
            for i, k in enumerate([(True, True), (True, False), (False, False)])}
    metrics = {}
    for k, log in logs.items():
        i0 = int(np.searchsorted(log.t_s, log.t_s[0] + 0.1))
        t = log.t_s[i0:] - log.t_s[i0]
        y = log.theta_rad[i0:] - log.theta_rad[i0 - 1]
        metrics[k] = step_metrics(t, y, 0.2, u=log.u[i0:], cpr=log.cpr)
    ref = metrics[(True, True)]
    # a real step: it rises through 10-90 % (this uncalibrated line overshoots and does not
    # settle within 4 s: its settling time is NaN, in every run alike)
    assert math.isfinite(ref.rise_time_s) and ref.overshoot_pct > 5.0, ref

    def agree(a: float, b: float, rel: float) -> bool:
        return (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, rel=rel)

    for k, m in metrics.items():
        assert abs(m.steady_state_error_counts - ref.steady_state_error_counts) <= 1.0, k
        for name in ("rise_time_s", "settling_time_s", "iae_rad_s", "peak_abs_u",
                     "overshoot_pct", "peak_time_s"):
            assert agree(getattr(m, name), getattr(ref, name), 0.01), (k, name)
        for col in ("t_s", "ref_counts", "counts", "u"):
            assert np.array_equal(getattr(logs[k], col), getattr(logs[(True, True)], col)), k


def test_a_tick_the_kernel_cannot_do_is_the_python_ticks() -> None:
    """A reference whose first segment has zero length and lies ahead (the protocol refuses
    such a reference, t_s[0] must be 0; here planted past it): Python divides by zero there,
    so the kernel hands the tick over and the operation ends INTERNAL alike."""
    from drivers import protocol as P
    from sim.operations import Operation, loop_run

    out = []
    for lk in (True, False):
        d, req = device(lk)
        op = Operation(99, P.COMMANDS["run_loop"], 1, d.plant.t, 0.3, 300)
        d.op = op
        op.gen = loop_run(d, op, 300, 1, np.array([0.1, 0.1, 0.2]),
                          np.array([0.0, 50.0, 80.0]), None)
        while op.running:
            end = op.run_slice(lambda d=d: d.plant.t, math.inf, math.inf)
            if end is not None:
                op.end(end)
        out.append((op.status, op.extra.get("error"), list(op.data), d.plant.t))
    assert out[0] == out[1]
    assert out[0][0] == P.Status.INTERNAL and "ZeroDivisionError" in out[0][1]
    assert out[0][2] == []
