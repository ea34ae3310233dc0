"""The emulator's bulk paths (issue 16) against the step-by-step paths they replace.

``sim.operations.FAST`` (``Device.fast``) switches them: encoder logs as NumPy columns,
``set_drive`` ramps evaluated for many steps at once, captures batched in the kernel between
the frequency tracker's windows, the tracker's window on Python scalars, and idle time
jumped once the plant is settled. Each test runs the same requests on two devices, one per
path, and compares what the host reads and the emulator's truth; the idle tests count the
plant's steps (never wall time).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers import codec as C
from labctl.core.config import resolve_bench
from sim import operations
from sim.fpga_device import Device
from sim.tracker import Tracker
from tests.helpers.device_requests import drive_test_path

LOADED = resolve_bench(None)
FREQ = 28035.0
RTOL = 1e-6
TRACK = dict(enable=1, ref_hz=FREQ, range_hz=200.0, slew_hz_per_s=2.0, kp=0.3, ki=0.5,
             n_periods=1036, min_ratio=0.0, hbw1_hz=9.0, hbw2_hz=9.5, detune1=0.2,
             detune2=-0.3,
             coefs=[(0.8, 0.1, 0.5, -0.2), (-0.3, 0.4, 0.1, 0.3), (0.2, -0.6, -0.4, 0.1),
                    (0.1, 0.7, 0.2, 0.2), (0.5, -0.2, -0.3, 0.4), (-0.6, 0.1, 0.3, -0.1)])


class Clock:
    """A wall clock the test moves (s)."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def device(fast: bool, idle: str = "frozen", clock: Clock | None = None):
    """A device on the built-in bench with the drive on (u = 0.5 of the test path); returns
    it and a request function (checks the reply is OK)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(operations, "FAST", fast)
        d = Device(LOADED.emulator.params, LOADED.config.stator, "f", idle=idle,
                   clock=clock or Clock())
    assert d.fast is fast
    return d, drive_test_path(d, FREQ)


def run(d: Device, req, cmd: str, **fields) -> np.ndarray:
    """Run a long operation to its end; its records as the host reads them."""
    ack = req(cmd, **fields)
    while d.op_running:
        d.poll(budget_s=0.01)
    assert d.op is not None and d.op.status == 0, d.op.extra
    reader = {"capture_encoder": "read_encoder_log", "capture_sensors": "read_sensors"}[cmd]
    parts, got = [], 0
    while got < ack["records"]:
        r = req(reader, op_id=ack["op_id"], offset=got, count=65536)
        block = r["records"] if cmd == "capture_encoder" else r["x"]
        parts.append(block)
        got += len(block)
    return np.concatenate(parts)


def close(a, b, rtol: float = RTOL) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and bool(np.all(np.abs(a - b) <= rtol * np.maximum(
        np.abs(a), np.abs(b)) + 1e-300))


def same_truth(a: Device, b: Device, rtol: float = RTOL) -> None:
    ta, tb = a.truth(), b.truth()
    for k in ("time_s", "A_f", "A_b", "uniform", "gap_m", "film_torque_Nm", "angle_rad",
              "speed_rad_s", "freq_hz"):
        assert close(ta[k], tb[k], rtol), (k, ta[k], tb[k])
    assert close(ta["sensor_phasors_clean"], tb["sensor_phasors_clean"], rtol)


def counted_steps(d: Device) -> dict[str, int]:
    """Count the plant's steps (every kernel or Python step goes through these two)."""
    n = {"steps": 0}
    plant = d.plant
    steps = plant.steps

    def counting(dt: float, k: int) -> None:
        n["steps"] += k
        steps(dt, k)

    plant.steps = counting                   # type: ignore[method-assign]
    plant.step = lambda dt: counting(dt, 1)  # type: ignore[method-assign]
    return n


# ------------------------------------------------------------------ records

def test_encoder_logs_are_the_step_paths_records() -> None:
    """1 kHz, 20 kHz, 300 Hz and 1.5 kHz captures: the same records, the same truth."""
    (df, rf), (ds, rs) = device(True), device(False)
    for rate, dur in ((1000.0, 0.5), (20000.0, 0.4), (300.0, 0.5), (1500.0, 0.3)):
        a = run(df, rf, "capture_encoder", rate_hz=rate, duration_s=dur)
        b = run(ds, rs, "capture_encoder", rate_hz=rate, duration_s=dur)
        assert len(a) == round(rate * dur) and np.array_equal(a, b), rate
    assert isinstance(df.op.data, operations.EncoderLog)
    assert not isinstance(ds.op.data, operations.EncoderLog)
    assert df.truth() == ds.truth()


@pytest.mark.parametrize("rate", [200.0, 1000.0, 20000.0])
def test_ramps_in_bulk_are_the_step_paths(rate: float) -> None:
    """set_drive ramps (amplitude and phase) waited by an encoder capture, one ending
    inside the capture, one outlasting it, one going on in idle: the same records (counts
    exactly), the same truth and sensor phasors after."""
    (df, rf), (ds, rs) = device(True), device(False)
    ramps = [(0.6, (0.0, 2.0, -2.0), 0.3, 0.5), (0.2, (0.5, -1.5, 2.5), 1.0, 0.4),
             (0.45, (0.0, 2.1, -2.1), 0.25, 0.1)]
    calls = {"drive": 0}
    bulk = df.ramp_drive

    def counted(ts):
        calls["drive"] += 1
        return bulk(ts)

    df.ramp_drive = counted                   # type: ignore[method-assign]
    for amp, phases, ramp_s, capture_s in ramps:
        for _d, r in ((df, rf), (ds, rs)):
            r("set_drive", ramp_s=ramp_s, channels=[(amp, p) for p in phases])
        a = run(df, rf, "capture_encoder", rate_hz=rate, duration_s=capture_s)
        b = run(ds, rs, "capture_encoder", rate_hz=rate, duration_s=capture_s)
        assert np.array_equal(a["t_ns"], b["t_ns"])
        assert np.abs(a["counts"].astype(int) - b["counts"].astype(int)).max() <= 1
        same_truth(df, ds)
    assert df.ramp is not None and ds.ramp is not None       # the last one still runs
    for d in (df, ds):
        d.idle_for(0.35)                                     # it ends in idle
    assert df.ramp is None and ds.ramp is None
    same_truth(df, ds)
    a = run(df, rf, "capture_sensors", n_periods=1000, repeats=3)
    b = run(ds, rs, "capture_sensors", n_periods=1000, repeats=3)
    assert close(a, b)
    assert calls["drive"] > 0


def test_a_ramp_that_trips_a_channel_trips_it_at_the_same_step() -> None:
    """A ramp to an amplitude over the over-current limit: the bulk path stops before the
    step that trips, and the device faults at the same time as step by step."""
    (df, rf), (ds, rs) = device(True), device(False)
    for d in (df, ds):
        # a trip at 0.4 of full scale (the built-in rack trips above full scale)
        d.rack.overcurrent_a = 0.4 * d.rack.gain_v * d.rack.a_per_v
    target = 0.6
    for d, r in ((df, rf), (ds, rs)):
        r("set_drive", ramp_s=1.0, channels=[(0.1, 0.0), (target, 2.0), (0.1, -2.0)])
        d.idle_for(1.2)
    assert df.rack.over_current == ds.rack.over_current and any(df.rack.over_current)
    same_truth(df, ds)


# ------------------------------------------------------------------ tracker

def test_the_trackers_scalar_window_is_the_numpy_one() -> None:
    rng = np.random.default_rng(4)
    fields = C.decode_request(C.encode_request("configure_tracking", 1, **TRACK)).fields
    a, b = Tracker(fields, 3, FREQ), Tracker(fields, 3, FREQ)
    t = 0.0
    for i in range(60):
        t += 0.037
        x = 1e-6 * (rng.standard_normal(3) + 1j * rng.standard_normal(3))
        amp = rng.uniform(0.0, 0.6, 3) if i % 7 else np.zeros(3)
        ph = rng.uniform(-3, 3, 3)
        fa = a.update(t, x.tolist(), amp.tolist(), ph.tolist(), i % 11 != 5)
        fb = b.update_reference(t, x, amp, ph, i % 11 != 5)
        assert math.isclose(fa, fb, rel_tol=1e-12)
        sa, sb = a.status(), b.status()
        assert sa["state"] == sb["state"] and sa["updates"] == sb["updates"]
        for k in ("freq_hz", "error_hz", "rate_hz_per_s", "ratio"):
            assert math.isclose(sa[k], sb[k], rel_tol=1e-9, abs_tol=1e-12), k


def test_tracking_captures_batch_and_match_the_step_paths() -> None:
    """With the tracker on, encoder captures run in kernel batches up to each window (the
    window's own interval step by step) and give the step paths' records, frequencies
    and phasors."""
    (df, rf), (ds, rs) = device(True), device(False)
    for r in (rf, rs):
        r("configure_tracking", **TRACK)
    grid = {"n": 0}
    encoder_grid = df.plant.encoder_grid

    def counted(*a, **k):
        grid["n"] += 1
        return encoder_grid(*a, **k)

    df.plant.encoder_grid = counted           # type: ignore[method-assign]
    for rate, dur in ((1000.0, 0.6), (200.0, 0.5), (20000.0, 0.2)):
        a = run(df, rf, "capture_encoder", rate_hz=rate, duration_s=dur)
        b = run(ds, rs, "capture_encoder", rate_hz=rate, duration_s=dur)
        assert np.array_equal(a["t_ns"], b["t_ns"])
        assert np.abs(a["counts"].astype(int) - b["counts"].astype(int)).max() <= 1
    r_ramp = dict(ramp_s=0.3, channels=[(0.4, 0.0), (0.4, 2.0), (0.4, -2.0)])
    rf("set_drive", **r_ramp)
    rs("set_drive", **r_ramp)
    a = run(df, rf, "capture_encoder", rate_hz=1000.0, duration_s=0.4)
    b = run(ds, rs, "capture_encoder", rate_hz=1000.0, duration_s=0.4)
    assert np.array_equal(a["t_ns"], b["t_ns"])
    a = run(df, rf, "capture_sensors", n_periods=1000, repeats=5)
    b = run(ds, rs, "capture_sensors", n_periods=1000, repeats=5)
    assert close(a, b)
    ta, tb = rf("track_status"), rs("track_status")
    assert ta["updates"] == tb["updates"] > 20 and ta["state"] == tb["state"] == 1
    assert math.isclose(ta["freq_hz"], tb["freq_hz"], rel_tol=1e-12)
    same_truth(df, ds)
    assert grid["n"] >= 20                   # batches between the windows, not per sample


# ------------------------------------------------------------------ idle

@pytest.mark.parametrize("drive", ["off", "on"])
def test_idle_jump_is_the_fine_steps(drive: str) -> None:
    """A long idle interval (wall clock moved on) jumped once settled, against stepping it
    all: the same phasors after it (1e-6 relative), the same rotor state."""
    clocks = Clock(), Clock()
    (df, rf), (ds, rs) = device(True, "wall", clocks[0]), device(False, "wall", clocks[1])
    if drive == "off":
        rf("output_enable", enable=0)
        rs("output_enable", enable=0)
    nf, ns = counted_steps(df), counted_steps(ds)
    for gap in (0.7, 90.0, 300.0, 3.3):
        for c in clocks:
            c.now += gap
        for r in (rf, rs):
            r("get_position")
        same_truth(df, ds)
        assert rf("get_position")["counts"] == rs("get_position")["counts"]
    assert nf["steps"] < ns["steps"] / 10          # the fast one jumped
    if drive == "off":
        rf("output_enable", enable=1)
        rs("output_enable", enable=1)
    a = run(df, rf, "capture_sensors", n_periods=1000, repeats=3)
    b = run(ds, rs, "capture_sensors", n_periods=1000, repeats=3)
    assert close(a, b)


@pytest.mark.parametrize("drive", ["off", "on"])
def test_a_requests_idle_cost_does_not_grow_with_the_idle_time(drive: str) -> None:
    """The plant steps a request makes after 10 s, 100 s and 2000 s of idle, the plant
    settled (at rest, or turning at its steady speed): bounded by a constant (a few
    settling stretches), where stepping it all takes 200 steps per s."""
    counts = {}
    for fast in (True, False):
        clock = Clock()
        d, req = device(fast, "wall", clock)
        if drive == "off":
            req("output_enable", enable=0)
        clock.now += 60.0
        req("get_position")                   # let it settle first (the rotor takes ~40 s)
        n = counted_steps(d)
        for gap in (10.0, 100.0, 2000.0):
            n["steps"] = 0
            clock.now += gap
            req("get_position")
            counts[(fast, gap)] = n["steps"]
    assert max(counts[(True, g)] for g in (10.0, 100.0, 2000.0)) <= 100
    assert counts[(True, 2000.0)] <= counts[(True, 10.0)] + 20
    # the step-by-step idle grows with the idle time (so this test can tell them apart)
    assert counts[(False, 2000.0)] > 100 * counts[(False, 10.0)] / 10 > 1000


def test_the_kernels_ramp_run_steps_as_single_kernel_steps() -> None:
    """sim._plant.ramp_run (sim/_plant.c), the steps of a ramp with a
    drive per step: the same state, bit for bit, as one Plant.steps(dt, 1) per step."""
    import copy

    from sim import plant as plant_mod

    if not plant_mod.kernel_available():
        pytest.skip("the plant kernel is not built")
    assert operations._RAMP_RUN is not None
    d, _ = device(True)
    a = d.plant
    b = copy.deepcopy(a)
    rng = np.random.default_rng(7)
    k = 300
    q = (rng.uniform(0.1, 0.6, (k, 3)) * np.exp(1j * rng.uniform(-3, 3, (k, 3))))
    dts = [1e-3] * 100 + [0.7e-3] * 50 + [1e-3] * 150       # a new step: mats handed over
    enc, tout = operations.ramp_steps(a, q, dts)
    for i in range(k):
        b.q = tuple(q[i].tolist())
        b.steps(dts[i], 1)
        assert enc[i] == (1 - b.prm.beta) * b.th1 + b.prm.beta * b.th2 and tout[i] == b.t
    assert a.truth() == b.truth()
