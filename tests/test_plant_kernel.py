"""The plant kernel (sim._plant, C) against its specification, the Python steps of sim/plant.py.

The kernel performs the Python arithmetic in the same order, so every comparison here is
exact (``==`` on floats): single steps from random states in every friction regime, N-step
trajectories, idle advances, sensor-capture phasors, encoder captures and loop runs through
the emulated device; and the Python path is what runs when the kernel is off or missing.
"""

from __future__ import annotations

import cmath
import copy
import os
import pickle
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import sim.plant as plant_mod
from labctl.core.config import parse_bench
from sim import _plant
from sim.fpga_device import Device
from sim.plant import Plant, kernel_available, plant_params
from tests.helpers.device_requests import drive_test_path
from tests.test_plant import BASE, FORWARD, STATOR

FREQ = 28035.0
STATE = ("t", "th1", "w1", "th2", "w2", "stuck1", "stuck2", "gap", "torque", "contact_torque")


def params(**sections) -> dict:
    p = copy.deepcopy(parse_bench(BASE, "test").emulator.params)
    for sec, vals in sections.items():
        p[sec].update(vals)
    return p


def twins(**sections) -> tuple[Plant, Plant]:
    """The same plant twice: stepped by the kernel (first) and by the Python spec."""
    prm = plant_params(params(**sections), STATOR)
    return Plant(prm, kernel=True), Plant(prm, kernel=False)


def state(p: Plant) -> tuple:
    return tuple(getattr(p, k) for k in STATE) + tuple(p.x)


def assert_same(c: Plant, py: Plant, where: str = "") -> None:
    """Bit for bit: every stepped quantity equal (a NaN would fail too)."""
    sc, sp = state(c), state(py)
    bad = [(k, a, b) for k, a, b in zip(STATE + ("x1", "x2", "x0"), sc, sp, strict=True)
           if a != b]
    assert not bad, f"{where}: kernel != Python spec: {bad}"


def copy_state(src: Plant, dst: Plant) -> None:
    for k in STATE:
        setattr(dst, k, getattr(src, k))
    dst.x = list(src.x)
    dst.q = tuple(src.q)


def test_kernel_is_built_and_on_by_default() -> None:
    assert kernel_available()
    prm = plant_params(params(), STATOR)
    assert Plant(prm).kernel and not Plant(prm, kernel=False).kernel
    assert isinstance(Plant(prm), _plant.PlantState)


def test_kernel_exp_is_cmath_exp() -> None:
    """The envelopes' exp(-lambda dt) is computed in C for every new step: it must be
    cmath.exp bit for bit (same libm exp, cos, sin; same scaling)."""
    rng = np.random.default_rng(1)
    zs = [complex(-abs(a), b) for a, b in zip(rng.exponential(3.0, 5000) * rng.random(5000),
                                              rng.normal(0.0, 30.0, 5000), strict=True)]
    # and edge cases; 709: cmath's branch for a large real part
    zs += [complex(-1e-9, 1e-12), complex(0.0, 0.0), complex(-700.0, 3.0), complex(709.0, 1.0)]
    for z in zs:
        e = cmath.exp(z)
        assert _plant._cexp(z.real, z.imag) == (e.real, e.imag), z


# ------------------------------------------------------------------ single steps

def random_state(rng: np.random.Generator, p: Plant) -> str:
    """Put ``p`` in a random state of one of the friction/film regimes; returns its name."""
    prm = p.prm
    regime = str(rng.choice(["levitated", "touchdown", "stiction", "breakaway", "fast",
                             "crossing", "no_wave", "beyond_table"]))
    amp = {"levitated": 10 ** rng.uniform(-6.5, -5.3), "touchdown": 10 ** rng.uniform(-12, -7.5),
           "no_wave": 0.0, "beyond_table": 10 ** rng.uniform(-3.9, -3)}.get(
        regime, 10 ** rng.uniform(-7.5, -5.3))
    ph = rng.uniform(0, 2 * np.pi, 6).tolist()
    a1, a2 = rng.uniform(0.3, 1.5, 2).tolist()
    # plain Python numbers, as the plant holds them
    p.x = [complex(amp * a1 * cmath.exp(1j * ph[0])), complex(amp * a2 * cmath.exp(1j * ph[1])),
           complex(amp * 1e-3 * cmath.exp(1j * ph[2]))]
    qs = float(10 ** rng.uniform(-2, 0.3))
    p.q = tuple(qs * cmath.exp(1j * v) for v in ph[3:])
    th = float(rng.normal(0.0, 50.0))
    twist = {"stiction": 0.9, "breakaway": 1.1}.get(regime, float(rng.normal(0.0, 1.0)))
    # the hub spring torque k_t (th1 - th2) near the breakaway torque for those two regimes
    p.th1 = th
    p.th2 = th - twist * prm.stiction / prm.k_t * float(rng.choice([-1, 1]))
    if regime == "fast":
        p.w1 = p.w2 = float(rng.choice([-1, 1]) * 10 ** rng.uniform(1.5, 3))   # c2 drag
    elif regime == "crossing":
        p.w1 = float(rng.normal(0.0, 1e-4))  # slow: friction reverses it within a step
        p.w2 = float(rng.choice([0.0, rng.normal(0.0, 1e-4)]))
    else:
        p.w1 = float(rng.choice([0.0, rng.normal(0.0, 2.0)]))
        p.w2 = float(rng.choice([0.0, p.w1, rng.normal(0.0, 2.0)]))
    p.stuck1 = bool(rng.random() < 0.5)
    p.stuck2 = bool(rng.random() < 0.5) or p.w2 == 0.0
    p.t = float(rng.uniform(0.0, 100.0))
    p.gap, p.torque = prm.touchdown_gap, float(rng.normal(0, 1e-5))
    p.contact_torque = float(abs(rng.normal(0, 1e-3))) if regime == "touchdown" else 0.0
    return regime


@pytest.mark.parametrize("seed", range(4))
def test_single_steps_from_random_states_match_the_spec(seed: int) -> None:
    """One step from random states and inputs in every regime (stuck and free hub and disk,
    touch-down contact, stiction breakaway, fast spin with c2 drag, a speed crossing zero
    within the step, no wave, beyond the film table), random steps 1 us .. 5 ms."""
    rng = np.random.default_rng(seed)
    c, py = twins()
    seen: dict[str, int] = {}
    for i in range(600):
        freq = FREQ if i % 10 else 0.0          # now and then: no drive (no ring update)
        for p in (c, py):
            p.set_frequency(freq)
        regime = random_state(rng, py)
        copy_state(py, c)
        dt = float(rng.choice([1e-3, 5e-3, 10 ** rng.uniform(-6, -2.3)]))
        before = state(py)
        c.step(dt)
        py._step_py(dt)
        assert_same(c, py, f"step {i} ({regime}, dt={dt}, freq={freq})")
        # what the step did, so the test knows each branch was taken
        if py.contact_torque > 0.0:
            seen["contact"] = seen.get("contact", 0) + 1
        if before[5] != py.stuck1:
            seen["disk stick/slip"] = seen.get("disk stick/slip", 0) + 1
        if before[6] and not py.stuck2:
            seen["hub breakaway"] = seen.get("hub breakaway", 0) + 1
        if not before[6] and py.stuck2 and before[4] != 0.0:
            seen["hub stops within the step"] = seen.get("hub stops within the step", 0) + 1
        if before[6] and py.stuck2:
            seen["hub held"] = seen.get("hub held", 0) + 1
        if abs(before[2]) > 30:
            seen["fast"] = seen.get("fast", 0) + 1
    for branch in ("contact", "disk stick/slip", "hub breakaway", "hub stops within the step",
                   "hub held", "fast"):
        assert seen.get(branch, 0) >= 3, f"{branch} not exercised: {seen}"


def test_kernel_error_paths() -> None:
    prm = plant_params(params(), STATOR)
    fresh = _plant.PlantState()
    with pytest.raises(RuntimeError, match="_kbind"):
        fresh._krun([0j, 0j, 0j], (0j, 0j, 0j), 1e-3, 1, False)
    p = Plant(prm)
    with pytest.raises(ValueError, match="layout"):
        p._kbind(np.zeros(5), np.zeros(19), np.zeros(25))
    with pytest.raises(ValueError, match="float64"):
        p._kbind(np.zeros(10, np.float32), np.zeros(19), np.zeros(25))
    p.step(1e-3)                                   # binds
    with pytest.raises(TypeError, match="list of 3"):
        p._krun((0j, 0j, 0j), (0j, 0j, 0j), 1e-3, 1, False)
    assert p._krun([0j, 0j, 0j], (0j, 0j, 0j), 0.123e-3, 1, False) == -1   # no Phi for it


# ------------------------------------------------------------------ trajectories

#: (frequency Hz, actuator inputs, step s, steps): spin up forward, reverse (the backward
#: wave), drive off (touch-down: the disk, then the hub stop), idle steps, another frequency
SCENARIO = [
    (FREQ, 0.5 * np.exp(-1j * FORWARD), 1e-3, 4000),
    (FREQ, 0.6 * np.exp(1j * FORWARD), 1e-3, 3000),
    (FREQ, np.zeros(3), 1e-3, 1500),
    (FREQ, np.zeros(3), 5e-3, 600),
    (FREQ * 1.013, 0.3 * np.exp(-1j * FORWARD), 0.37e-3, 2000),
]


@pytest.mark.parametrize("drift", [0.0, 0.5])
def test_n_step_trajectories_are_the_specs(drift: float) -> None:
    """Plant.steps (one kernel call for 50 steps) against 50 Python steps, compared after
    every call along the whole trajectory."""
    c, py = twins(ring={"drift_Hz_per_s": drift})
    regimes = set()
    for freq, inputs, dt, n in SCENARIO:
        for p in (c, py):
            p.set_frequency(freq)
            p.set_inputs(inputs)
        for k in range(n // 50):
            c.steps(dt, 50)
            for _ in range(50):
                py._step_py(dt)
            assert_same(c, py, f"{freq} Hz, dt {dt}, after {50 * (k + 1)} steps")
            regimes.add((py.stuck1, py.stuck2, py.contact_torque > 0.0, abs(py.w1) > 0.3))
    # spinning free, touched down with the disk held and the hub coasting, all at rest
    assert {(False, False, False, True), (True, False, True, False),
            (True, True, True, False)} <= regimes, regimes


def test_kernel_records_the_encoder_angle_after_each_step() -> None:
    c, py = twins()
    for p in (c, py):
        p.set_frequency(FREQ)
        p.set_inputs(0.5 * np.exp(-1j * FORWARD))
        p.advance(0.5)
    angles = np.full(300, np.nan)
    c._kernel_run(1e-3, 300, enc=angles)
    expected = []
    for _ in range(300):
        py._step_py(1e-3)
        expected.append(py.encoder_angle)
    assert angles.tolist() == expected
    assert_same(c, py, "after recording angles")


def test_copies_and_pickles_carry_the_stepped_state() -> None:
    """The stepped state lives in the C base type, not in __dict__: a copy must carry it and
    step on (binding its own kernel) exactly as the original."""
    c, _ = twins()
    c.set_frequency(FREQ)
    c.set_inputs(0.5 * np.exp(-1j * FORWARD))
    c.advance(0.3)
    for other in (copy.deepcopy(c), pickle.loads(pickle.dumps(c))):
        assert state(other) == state(c)
        other.advance(0.2)
        assert other.t > c.t
    twin = copy.deepcopy(c)
    c.advance(0.2)
    twin.advance(0.2)
    assert_same(twin, c, "a deep copy stepped on")


def test_idle_advance_is_the_specs() -> None:
    """Plant.advance over irregular intervals (whole steps, then the 10 us grid, carry)."""
    c, py = twins()
    rng = np.random.default_rng(3)
    for p in (c, py):
        p.set_frequency(FREQ)
        p.set_inputs(0.5 * np.exp(-1j * FORWARD))
    durations = rng.exponential(0.05, 200).tolist() + [3.3, 12.0001, 1e-6, 0.0]
    for i, d in enumerate(durations):
        for p in (c, py):
            p.advance(d, plant_mod.IDLE_DT if d > 1.0 else plant_mod.MAX_DT)
        assert_same(c, py, f"advance {i} ({d} s)")


@pytest.mark.parametrize("n_periods", [10, 1000, 30000])
def test_sensor_capture_phasors_are_the_specs(n_periods: int) -> None:
    """capture(): the kernel's accumulators (a1, a2, a0, the inputs' integral) give the
    spec's phasors bit for bit (checked relative to 1e-12 as well), and the same state."""
    c, py = twins()
    for p in (c, py):
        p.set_frequency(FREQ)
        p.set_inputs(0.5 * np.exp(-1j * FORWARD))
        p.advance(0.05)
    # settled, then transients (the envelopes far from their steady state): a new drive,
    # and the ring-down with the drive off (the integrals are then all transient term)
    for inputs in (None, None, 0.7 * np.exp(1j * FORWARD), np.zeros(3)):
        if inputs is not None:
            for p in (c, py):
                p.set_inputs(inputs)
        xc, xp = c.capture(n_periods), py.capture(n_periods)
        assert np.allclose(xc, xp, rtol=1e-12, atol=0.0)
        assert np.array_equal(xc, xp)
        assert_same(c, py, "after a capture")


def test_sensor_capture_with_a_drifting_ring() -> None:
    c, py = twins(ring={"drift_Hz_per_s": 2.0})
    for p in (c, py):
        p.set_frequency(FREQ)
        p.set_inputs(0.5 * np.exp(-1j * FORWARD))
        p.advance(0.5)
    assert np.array_equal(c.capture(2000), py.capture(2000))
    assert_same(c, py, "drifting ring")


# ------------------------------------------------------------------ through the device

LOOP = dict(rate_hz=1000.0, kp=2.0, ki=0.5, kd=0.2, d_filter_hz=50.0, antiwindup=1, kaw=0.0,
            u_min=-1.0, u_max=1.0, deadzone=0.0, dz_band=0.05, kff_v=0.0, u_bias=0.0)


def device(kernel: bool, **sections) -> tuple[Device, object]:
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(plant_mod, "USE_KERNEL", kernel)
        d = Device(params(**sections), STATOR, "k", idle="frozen")
    assert d.plant.kernel is kernel
    return d, drive_test_path(d, FREQ, **LOOP)


def run_op(d: Device, req, cmd: str, **fields) -> list:
    req(cmd, **fields)
    while d.op_running:
        d.poll(budget_s=0.004)
    assert d.op is not None and d.op.status == 0
    return list(d.op.data)


def truth(d: Device) -> dict:
    out = d.plant.truth()
    out.pop("params")
    return out


@pytest.mark.parametrize("drift", [0.0, 0.5])
def test_device_operations_give_identical_records(drift: float) -> None:
    """Encoder captures (per step, several samples per step, several steps per sample),
    sensor captures, loop runs and idle through the device: identical records and truth.
    Ramps running during captures step one at a time (ramp_step before each step)."""
    (dc, rc), (dp, rp) = device(True, ring={"drift_Hz_per_s": drift}), \
        device(False, ring={"drift_Hz_per_s": drift})
    ops = [
        ("capture_encoder", dict(rate_hz=1000.0, duration_s=0.6)),
        ("capture_encoder", dict(rate_hz=20000.0, duration_s=0.2)),
        ("capture_encoder", dict(rate_hz=300.0, duration_s=0.5)),
        ("capture_encoder", dict(rate_hz=1500.0, duration_s=0.3)),
        ("capture_sensors", dict(n_periods=1000, repeats=4)),
        ("run_loop", dict(duration_s=0.8, log_every=3, relative=1,
                          reference=[(0.0, 0), (0.1, 0), (0.1, 800)])),
        ("modulate", dict(u0=0.0, amp_u=0.2, freq_hz=3.7, closed_loop=1, duration_s=0.5,
                          log_every=1)),
        ("set_drive", dict(ramp_s=0.25, channels=[(0.3, 0.0), (0.3, 2.0), (0.3, -2.0)])),
        ("capture_sensors", dict(n_periods=1000, repeats=10)),
        ("set_drive", dict(ramp_s=0.1, channels=[(0.6, 0.0), (0.6, -2.0), (0.6, 2.0)])),
        ("capture_encoder", dict(rate_hz=1000.0, duration_s=0.3)),
        ("set_drive", dict(ramp_s=0.0, channels=[(0.0, 0.0), (0.0, 2.0), (0.0, -2.0)])),
        ("capture_encoder", dict(rate_hz=200.0, duration_s=2.0)),
    ]
    for cmd, fields in ops:
        if cmd == "set_drive":
            rc(cmd, **fields)
            rp(cmd, **fields)
            continue
        a, b = run_op(dc, rc, cmd, **fields), run_op(dp, rp, cmd, **fields)
        assert len(a) == dc.op.records and a == b, f"{cmd} {fields}"
        assert truth(dc) == truth(dp), f"after {cmd} {fields}"
    for d in (dc, dp):
        d._advance_idle(3.7)
    assert truth(dc) == truth(dp)


def test_encoder_capture_batches_in_the_kernel() -> None:
    """Without a ramp the capture's samples come from Plant.encoder_grid (the Python step is
    never called), with a ramp from per-step calls (still the kernel)."""
    d, req = device(True)
    calls = {"grid": 0}
    grid = d.plant.encoder_grid

    def counted(*a, **k):
        calls["grid"] += 1
        return grid(*a, **k)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(d.plant, "_step_py", lambda dt: pytest.fail("the Python step ran"))
        mp.setattr(d.plant, "encoder_grid", counted)
        recs = run_op(d, req, "capture_encoder", rate_hz=1000.0, duration_s=0.5)
        assert len(recs) == 500 and 0 < calls["grid"] <= 5
        req("set_drive", ramp_s=0.3, channels=[(0.3, 0.0), (0.3, 2.0), (0.3, -2.0)])
        calls["grid"] = 0
        recs = run_op(d, req, "capture_encoder", rate_hz=1000.0, duration_s=0.2)
        assert len(recs) == 200 and calls["grid"] == 0 and d.ramp is not None


def test_kernel_on_the_python_step_never_runs() -> None:
    c, _ = twins()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(c, "_step_py", lambda dt: pytest.fail("the Python step ran"))
        c.set_frequency(FREQ)
        c.set_inputs(0.5 * np.exp(-1j * FORWARD))
        c.step(1e-3)
        c.steps(0.5e-3, 7)
        c.advance(0.2345)
        c.capture(500)
    assert c.t > 0.24 and c.w1 != 0.0


# ------------------------------------------------------------------ the fallback

def test_forced_off_the_python_steps_run() -> None:
    """kernel=False (or USE_KERNEL off for new plants): the kernel is never called."""
    prm = plant_params(params(), STATOR)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(plant_mod, "USE_KERNEL", False)
        p = Plant(prm)
    assert not p.kernel and not p.batches
    ran = {"py": 0}
    spec = Plant._step_py

    def counted(self, dt):
        ran["py"] += 1
        spec(self, dt)

    with pytest.MonkeyPatch.context() as mp:
        for name in ("_krun", "_kgrid", "_kbind"):
            mp.setattr(Plant, name, lambda *a, **k: pytest.fail("the kernel ran"))
        mp.setattr(Plant, "_step_py", counted)
        p.set_frequency(FREQ)
        p.set_inputs(0.5 * np.exp(-1j * FORWARD))
        p.advance(0.05)
        p.steps(1e-3, 10)
        x = p.capture(100)
    assert ran["py"] == 50 + 10 + 4 and np.all(np.isfinite(x))
    with pytest.raises(RuntimeError, match="kernel"):
        p.encoder_grid(0.0, 1000.0, 0, 10, 1)


def test_without_the_extension_the_plant_steps_in_python() -> None:
    """sim._plant missing (not built): Plant is a plain class, steps in Python, same results."""
    code = textwrap.dedent(f"""
        import sys
        sys.modules["sim._plant"] = None          # import sim._plant now raises ImportError
        import math, numpy as np
        import sim.plant as sp
        from labctl.core.config import parse_bench
        assert not sp.kernel_available()
        prm = sp.plant_params(parse_bench({BASE!r}, "t").emulator.params, {STATOR!r})
        p = sp.Plant(prm)
        assert not p.kernel and type(p).__mro__[1].__module__ == "sim.plant"
        p.set_frequency({FREQ})
        p.set_inputs(0.5 * np.exp(-1j * np.array({FORWARD.tolist()!r})))
        p.advance(0.3)
        print(repr((p.t, p.th1, p.w1, p.th2, p.w2, p.stuck1, p.stuck2, p.gap, p.torque,
                    p.contact_torque, *p.x)))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    c, _ = twins()
    c.set_frequency(FREQ)
    c.set_inputs(0.5 * np.exp(-1j * FORWARD))
    c.advance(0.3)
    assert out.strip() == repr(state(c))


def test_environment_switch_turns_the_kernel_off() -> None:
    code = "import sim.plant as sp; print(sp.kernel_available(), sp.USE_KERNEL)"
    env_off = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             check=True, env={**os.environ, "LABCTL_PLANT_KERNEL": "0"}
                             ).stdout.split()
    assert env_off == ["True", "False"]
