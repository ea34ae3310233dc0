"""The tuned controller on emulated benches: targets, robustness, safety; `labctl tune`.

The design is made from a model of the nominal bench built the way `labctl tune` builds it
(torque curve A(u), Coulomb friction, 4th-order linear part) but from the planted truth (the
identification itself is tested in test_tf.py and test_sweep.py); then it runs on benches
with the torsional resonance shifted +-20 % and the friction doubled, which it never saw.
"""

from __future__ import annotations

import contextlib
import json
import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.bench import SerialBench
from labctl.core.config import BUILTIN_BENCH, parse_bench
from labctl.core.errors import HardwareError
from labctl.core.store.writer import RunStore
from procedures.calibrate import CalibrateParams, calibrate
from procedures.capture import capture_current, energise
from procedures.closedloop import worst_error
from procedures.frf_fit import FrfModel
from procedures.steptest import StepParams, run_steps
from procedures.tune import (
    HAND_TUNED,
    PlantModel,
    TuneParams,
    best_per_compensation,
    design,
)
from procedures.tuning import measured_score

from .conftest import run_labctl

#: the built-in emulated bench (the one docs/control.md's table is measured on)
IDEAL_RING = BUILTIN_BENCH.read_text()
STEP = math.pi / 2
#: the built-in bench's ring resonance (28 kHz + its 35 Hz offset): `labctl resonance` finds it
FREQ = 28035.0


@contextlib.contextmanager
def emulated(text: str, out: Path, port: str = "pty"):
    from sim.emulator import start_emulator

    loaded = parse_bench(text, "test-bench.toml")
    with start_emulator(loaded.emulator, loaded.config.stator, port=port) as handle, \
            SerialBench(loaded.config, fpga_url=handle.url, handle_signals=False) as bench:
        yield bench, handle


def truth_model(bench, handle) -> PlantModel:
    """The model `tune` would identify, from the planted truth and the film torque at u."""
    prm = handle.truth()["params"]
    J = prm["inertia"]
    us = np.linspace(-1, 1, 21)
    torque = []
    for u in us:
        bench.fpga.ramp_to_u(float(u))
        capture_current(bench, 11, settle_s=0.05)
        torque.append(handle.truth()["film_torque_Nm"])
    bench.fpga.ramp_to_u(0.0)
    a = np.asarray(torque) / J
    k = float(np.interp(0.5, us[1:-1], np.gradient(a, us)[1:-1]))
    f = handle.truth()["freq_hz"]
    model = FrfModel(gain=k, pole_freq_hz=prm["pole_freq"], pole_damping=prm["pole_damping"],
                     zero_freq_hz=prm["zero_freq"], zero_damping=prm["zero_damping"],
                     real_pole_rad_s=prm["c1"] / J, lag_rad_s=math.pi * f * 2 * prm["zeta"])
    return PlantModel(model, 0.0, J, tuple(us), tuple(a), prm["c1"] / J, prm["c2"] / J,
                      prm["c0"] / J, prm["c0"] / J, (0.0, 0.0), prm["cpr"])


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    """Calibrate the nominal bench once, design from its model; the calibration is shared
    (the ring is the same on every bench here, only the rotor differs)."""
    out = tmp_path_factory.mktemp("tune")
    with emulated(IDEAL_RING, out) as (bench, handle):
        run = RunStore(out).create("calibrate", params={}, bench={}, bench_id=bench.bench_id)
        with run:
            res = calibrate(bench, run, CalibrateParams(freq_hz=FREQ, settle_s=0.05,
                                                        verify_points=5))
        cal = {**res.calibration_entry(), "freq_hz": FREQ}
        bench.fpga.frequency_hz = FREQ
        energise(bench)
        pm = truth_model(bench, handle)
    d = design(pm, TuneParams(hold_s=12.0))
    return {"cal": cal, "design": d, "out": out}


def step_on(text: str, tuned, loop: dict, *, steps=(STEP,), hold_s: float = 12.0,
            during=None):
    """One step test on a fresh emulated bench with the shared calibration."""
    out = tuned["out"]
    with emulated(text, out) as (bench, handle):
        bench.fpga.load_calibration(tuned["cal"], source="test")
        bench.fpga.frequency_hz = tuned["cal"]["freq_hz"]
        energise(bench)
        run = RunStore(out).create("step-test", params={}, bench={}, bench_id=bench.bench_id)
        with run:
            if during is not None:
                threading.Thread(target=during, args=(handle,), daemon=True).start()
            res = run_steps(bench, run, StepParams(steps_rad=steps, pre_s=0.5, hold_s=hold_s,
                                                   loop=loop))
        return res, handle.truth()


def settled_and_still(res, counts: float = 12.0) -> bool:
    """Bounded: over the last 3 s the angle moves less than ``counts`` (the dead-zone
    compensation hunts by 4-9 counts on the emulator: far inside the 2 % band of 82)."""
    tail = res.t >= res.t[-1] - 3.0
    cpr_rad = 2 * math.pi / 16384
    ptp = float(np.ptp(res.theta[tail])) / cpr_rad
    return ptp <= counts


def test_tuned_beats_the_hand_tuned_pid_on_the_90_degree_step(tuned) -> None:
    # `labctl tune --choose measured`: the best predicted design of each compensation is
    # step-tested and the best measured one kept, judged as tune judges it: on the lasting
    # error (the loop log's tail is relative to where the rotor was at the step)
    d = tuned["design"]
    runs = {comp: step_on(IDEAL_RING, tuned, c.loop)[0]
            for comp, c in best_per_compensation(d).items()}
    comp = min(runs, key=lambda k: measured_score(runs[k], d.params))
    res = runs[comp]
    chosen = best_per_compensation(d)[comp]
    hand, _ = step_on(IDEAL_RING, tuned, {**HAND_TUNED, "deadzone": 0.0})
    m, h = res.metrics[0], hand.metrics[0]
    assert m.overshoot_pct <= 10.0
    assert worst_error(res.final_error_counts) <= 2.0, (comp, res.final_error_counts)
    assert m.settling_time_s <= h.settling_time_s
    assert h.overshoot_pct > m.overshoot_pct                   # the paper-like one overshoots
    # the prediction is what the bench does
    p = chosen.prediction.metrics
    assert abs(p.overshoot_pct - m.overshoot_pct) < 5.0
    assert abs(p.settling_time_s - m.settling_time_s) < 1.0
    assert settled_and_still(res)


@pytest.mark.parametrize("pole,zero", [(2.96, 6.4), (4.44, 9.6)], ids=["-20%", "+20%"])
def test_stable_with_the_resonance_shifted(tuned, pole, zero) -> None:
    text = IDEAL_RING + f"[emulator.torsion]\npole_freq_Hz = {pole}\nzero_freq_Hz = {zero}\n"
    res, truth = step_on(text, tuned, tuned["design"].loop)
    assert truth["params"]["pole_freq"] == pole
    m = res.metrics[0]
    assert math.isfinite(m.settling_time_s) and m.overshoot_pct <= 15.0
    assert settled_and_still(res)


def test_stable_with_the_friction_doubled(tuned) -> None:
    text = IDEAL_RING + "[emulator.rotor]\nc0_Nm = 6e-6\nstiction_Nm = 9e-6\n"
    res, truth = step_on(text, tuned, tuned["design"].loop)
    assert truth["params"]["c0"] == 6e-6
    m = res.metrics[0]
    assert math.isfinite(m.settling_time_s) and m.overshoot_pct <= 15.0
    assert settled_and_still(res)


def test_a_step_beyond_the_limits_saturates_without_windup(tuned) -> None:
    # 4 turns with |u| <= 0.4 and integral action: u rides the limit, and the clamped
    # integrator does not carry the rotor past the target the way an unclamped one does
    big = 8 * math.pi
    # the PID's anti-windup, without the settling law (its braking curve is not the point)
    loop = {**tuned["design"].loop, "ki": 0.2, "u_min": -0.4, "u_max": 0.4, "rest_band": 0.0,
            "deadzone": 0.0}
    clamp, _ = step_on(IDEAL_RING, tuned, {**loop, "antiwindup": 1}, steps=(big,),
                       hold_s=25.0)
    free, _ = step_on(IDEAL_RING, tuned, {**loop, "antiwindup": 0}, steps=(big,),
                      hold_s=25.0)
    assert np.max(np.abs(clamp.u)) == pytest.approx(0.4)
    assert np.mean(np.abs(clamp.u) >= 0.4 - 1e-9) > 0.2          # saturated for a while
    assert clamp.metrics[0].overshoot_pct < 3.0
    assert free.metrics[0].overshoot_pct > clamp.metrics[0].overshoot_pct + 1.0


def test_losing_the_encoder_during_a_step_stops_the_outputs(tuned) -> None:
    def lose(handle) -> None:
        # once the step's loop runs (in bench time: the emulator runs the 200 s hold in well
        # under a second of wall time, so a fixed wall-clock delay may come after it)
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            op = handle.truth()["op"]
            if op is not None and op["cmd"] == "run_loop" and op["state"] == "running":
                break
            time.sleep(0.002)
        handle.faults.encoder_loss(True)

    with pytest.raises(HardwareError, match="encoder"):
        step_on(IDEAL_RING, tuned, tuned["design"].loop, hold_s=200.0, during=lose)


def test_losing_the_link_during_a_step_stops_the_outputs(tuned) -> None:
    out = tuned["out"]
    # leaving the bench then says it could not make it safe itself and leaves it to the
    # device's watchdog: checked inside, before that
    with pytest.raises(HardwareError, match="watchdog switches the outputs off"), \
            emulated(IDEAL_RING, out, port="tcp") as (bench, handle):
        bench.fpga.load_calibration(tuned["cal"], source="test")
        bench.fpga.frequency_hz = tuned["cal"]["freq_hz"]
        energise(bench)
        assert handle.truth()["outputs_enabled"]
        run = RunStore(out).create("step-test", params={}, bench={}, bench_id=bench.bench_id)
        handle.faults.disconnect_after(0)
        with pytest.raises(Exception), run:   # noqa: B017 - the link error, whatever its class
            run_steps(bench, run, StepParams(steps_rad=(STEP,), pre_s=0.5, hold_s=5.0,
                                             loop=tuned["design"].loop))
        # the device's watchdog switches the outputs off once the host has gone quiet
        deadline = time.monotonic() + 20.0
        while handle.truth()["outputs_enabled"] and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not handle.truth()["outputs_enabled"]


def test_cli_tune_stores_the_controller_and_verifies(tmp_path, tuned) -> None:
    """`labctl tune --verify` from plant and friction roles; step-test then uses it."""
    from labctl.core.benchstate import BenchState

    bench = tmp_path / "b.toml"
    bench.write_text(IDEAL_RING)
    out = tmp_path / "runs"
    cal = run_labctl("calibrate", "--bench", str(bench), "--out", str(out), "--verify-points",
                     "5")
    assert cal.returncode == 0, cal.stderr
    pm = tuned["design"].plant
    state_dir = out / "bench-state"
    bench_id = next(state_dir.glob("*.json")).stem
    store = RunStore(out)
    m = pm.model
    w0 = 1.0
    c1 = pm.drag1 * pm.inertia
    c2 = pm.drag2 * pm.inertia
    a = (c1 + 2 * c2 * w0) / pm.inertia
    run = store.create("tf", params={}, bench={}, bench_id=bench_id)
    with run:
        run.provide("plant", {"params": {**m.as_dict(), "real_pole_rad_s": a},
                              "bias_speed_rad_s": w0, "u0": 0.5,
                              "num": [], "den": []}, state=BenchState(out, bench_id))
    res = run_labctl("tune", "--bench", str(bench), "--out", str(out), "--json", "--hold",
                     "10", timeout=240)
    assert res.returncode == 0, res.stderr
    data = json.loads(res.stdout)
    assert data["controller"]["kp"] > 0 and data["gain_margin_db"] >= 6.0
    assert "no friction fit" in " ".join(data["notes"])
    # no friction fit: a PD, which stops short; the criteria are not what is tested here
    st = run_labctl("step-test", "--bench", str(bench), "--out", str(out), "--json", "--hold",
                    "6", "--max-error-counts", "1e6")
    assert st.returncode == 0, st.stderr
    assert "controller from" in json.loads(st.stdout)["gains_from"]
    assert json.loads(st.stdout)["gains"]["kp"] == pytest.approx(data["kp"])
