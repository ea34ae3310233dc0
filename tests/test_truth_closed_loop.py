"""The closed-loop commands judged by the truth: where the rotor really is after they end.

Each bench is served in-process on TCP, as a real bench would be (a bench file with
``[ports]``); the real CLI runs against it as a subprocess (calibrate, sweep, tf, tune, then
step-test and move); the emulator's ground truth is read at least 1 s after each command has
ended, and during a step test at every record the loop logs (the emulator's truth trace,
which no procedure can reach). What the command printed is what is judged; the truth is the
judge.

Benches: the built-in one (torsional poles 3.7 Hz, zeros above them at 8 Hz), "A" (poles
near 2.5 Hz, zeros above), "B" (zeros below the poles). The encoder's true error is allowed 2
counts plus the landing shift (LANDING); the disk's (which the encoder sees only in part: it
reads a point along the torsional compliance, (1 - beta) disk + beta hub) as much plus the
twist the bearing's stiction can hold, stiction / k_t (1.2 counts on B, 2.7 on A, computed
from the planted values). Holding still: the true encoder angle within 1 count peak to peak
over the last 5 s of the hold, u never changing sign there, and before the step.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from labctl.core.config import BUILTIN_BENCH, parse_bench
from labctl.core.store.reader import open_run

from .conftest import run_labctl

pytestmark = pytest.mark.slow

BENCHES = {
    "builtin": "",
    "A": "\n[emulator.torsion]\npole_freq_Hz = 2.5\nzero_freq_Hz = 5.0\n",
    "B": "\n[emulator.torsion]\npole_freq_Hz = 3.7\nzero_freq_Hz = 3.2\n",
}
FREQ = 28035.0        # the built-in ring's resonance (labctl resonance finds it)
#: the rotor's shift while the drive ramps off and it lands (the twist of its compliant hub
#: at touchdown stays): <= 0.08 counts measured with the 2 s landing ramp
#: (procedures.closedloop.LAND_S; benchmarks/closed_loop_truth.py), on top of the rest band
LANDING = 0.1
#: long enough for the disk of bench B, which the encoder sees and which rings on its hub
#: for seconds after the rotor stops (and after any nudge that ringing sets off), to be still
#: in the last 5 s after a 180 deg step: at 15 s, 1 of ~20 suite runs saw 1.5 counts there
HOLD = "20"
PRE = "0.5"
COUNT = 2 * math.pi / 16384


class Served:
    """An emulated bench on TCP, its real-bench file and run directory."""

    def __init__(self, text: str, tmp: Path) -> None:
        from sim.emulator import start_emulator

        loaded = parse_bench(text, "served.toml")
        self.handle = start_emulator(loaded.emulator, loaded.config.stator, port="tcp")
        self.params = self.handle.truth()["params"]
        stator = text.split("[stator]", 1)[1].split("\n[", 1)[0]
        self.file = tmp / "bench.toml"
        self.file.write_text(f'name = "served"\n[stator]{stator}\n[ports]\n'
                             f'fpga = "{self.handle.url}"\n')
        self.out = tmp / "runs"

    def labctl(self, *args: str, timeout: float = 300.0, settle: bool = True):
        res = run_labctl(*args, "--bench", str(self.file), "--out", str(self.out),
                         timeout=timeout)
        if settle:
            self.handle.settle(1.0)  # the truth is read after the state has settled
            self.wait_still()
        return res

    def wait_still(self, still_s: float = 0.5, timeout_s: float = 30.0) -> None:
        """Let bench time pass until the rotor has not moved for ``still_s`` (a rotor that
        landed spinning rings on its compliant hub for seconds: that is not the command's
        doing). Device time (:meth:`Emulator.settle_until_still`): deterministic with frozen
        idle."""
        self.handle.settle_until_still(still_s, timeout_s)

    def truth(self) -> dict:
        return self.handle.truth()

    def traced(self, *args: str):
        """``labctl(*args)`` with the ground truth sampled at every logged loop record:
        (result, array of (plant time s, encoder angle rad, disk angle rad, u))."""
        def arm(d):
            d.truth_trace = []

        def take(d):
            out, d.truth_trace = d.truth_trace, None
            return out

        self.handle.call(arm)
        try:
            res = self.labctl(*args)
        finally:
            trace = self.handle.call(take)
        return res, np.asarray(trace, float).reshape(-1, 4)

    def twist_counts(self) -> float:
        """The disk-hub twist the bearing's stiction can hold, counts."""
        return self.params["stiction"] / self.params["k_t"] / COUNT


@pytest.fixture(scope="module", params=sorted(BENCHES))
def served(request, tmp_path_factory):
    text = BUILTIN_BENCH.read_text() + BENCHES[request.param]
    s = Served(text, tmp_path_factory.mktemp(f"truth-{request.param}"))
    try:
        for args in (("calibrate", "--freq", str(FREQ), "--verify-points", "5"),
                     ("sweep", "--points", "21"), ("tf",), ("tune",)):
            res = s.labctl(*args, "--json", settle=False)
            assert res.returncode == 0, (args, res.stderr[-2000:])
        s.wait_still()
        yield s
    finally:
        s.handle.stop()


def encoder_counts(truth: dict) -> float:
    return truth["angle_rad"] / COUNT


@pytest.mark.parametrize("steps", ["10", "90", "180", "90,-45"])
def test_step_test_reports_where_the_rotor_ends(served: Served, steps: str) -> None:
    before = served.truth()
    assert abs(before["speed_rad_s"]) < 1e-6 and not before["outputs_enabled"]
    res, trace = served.traced("step-test", "--step-deg", steps, "--hold", HOLD, "--pre",
                               PRE, "--json")
    data = json.loads(res.stdout)
    after = served.truth()
    # the state has settled: outputs off, rotor still
    assert not after["outputs_enabled"] and abs(after["speed_rad_s"]) < 1e-6
    target = data["target_counts"]
    true_error = target - encoder_counts(after)
    assert abs(true_error) <= 2.0 + LANDING, (true_error, data["final_error_counts"],
                                              data["loop_error_counts"])
    assert abs(data["final_error_counts"] - true_error) <= 1.5      # the encoder quantises
    disk_error = target - after["disk_angle_rad"] / COUNT
    assert abs(disk_error) <= 2.0 + LANDING + served.twist_counts(), disk_error
    assert data["settled"] and data["criteria"]["passed"] and res.returncode == 0
    assert all(s["overshoot_pct"] <= 10.0 for s in data["steps"])
    assert all(s["settling_time_s"] is not None for s in data["steps"])
    assert len(data["steps"]) == len(steps.split(","))
    # the truth, sampled at every loop record: still before the step (the reported swing
    # too), and holding still over the last 5 s of the hold: the true encoder angle within
    # a count peak to peak, u never changing sign
    t = trace[:, 0] - trace[0, 0]
    pre = t < float(PRE)
    assert np.ptp(trace[pre, 1]) <= COUNT and data["pre_step_swing_counts"] <= 1.0
    tail = t >= t[-1] - 5.0
    assert t[-1] >= (float(PRE) + float(HOLD) * len(steps.split(","))) - 0.05
    assert np.ptp(trace[tail, 1]) <= COUNT, np.ptp(trace[tail, 1]) / COUNT
    u = trace[tail, 3]
    assert not (np.any(u > 1e-12) and np.any(u < -1e-12)), (u.min(), u.max())
    log = open_run(data["run_file"]).data("loop_log")        # the log is the device's u
    assert np.allclose(log["u"][-len(u):], u)
    # the reference is absolute: where the rotor was plus the steps
    start = math.floor(before["angle_rad"] / COUNT)
    total = sum(round(math.radians(float(v)) / COUNT) for v in steps.split(","))
    assert abs(target - (start + total)) <= 1


def test_move_by_30_deg_within_a_tight_tolerance(served: Served) -> None:
    before = served.truth()
    res = served.labctl("move", "--by-deg", "30", "--tolerance-deg", "0.05", "--json")
    assert res.returncode == 0, res.stderr[-2000:]
    data = json.loads(res.stdout)
    after = served.truth()
    true_error = data["target_rad"] / COUNT - encoder_counts(after)
    assert abs(true_error) <= 2.0 + LANDING
    assert abs(data["final_error_counts"] - true_error) <= 1.5
    assert data["mode"] == "by"
    assert data["target_rad"] == pytest.approx(before["angle_rad"] + math.radians(30),
                                               abs=2 * COUNT)
    assert data["loop_time_s"] < 30.0          # it ended when settled, not at the timeout


def test_an_unreachable_move_exits_4_with_the_true_error(served: Served) -> None:
    # a tolerance (5 deg) well inside what 0.3 s leaves (> 100 deg) and well outside what a
    # hundredfold tolerance would be: the verdict is judged on the stated tolerance
    res = served.labctl("move", "--by-deg", "180", "--timeout", "0.3", "--tolerance-deg", "5",
                        "--json")
    assert res.returncode == 4, res.stderr[-2000:]
    data = json.loads(res.stdout)
    after = served.truth()
    true_error = data["target_rad"] / COUNT - encoder_counts(after)
    assert 100 / 360 * 16384 < abs(true_error) < 500 / 360 * 16384
    assert abs(data["final_error_counts"] - true_error) <= 1.5
    lo, hi = data["final_error_range_counts"]
    assert lo < true_error <= hi
    assert not data["within"] and data["tolerance_deg"] == 5


def test_settles_no_later_than_the_hand_tuned_pid(served: Served) -> None:
    def settling(*gains: str) -> float:
        res = served.labctl("step-test", "--step-deg", "90", "--hold", HOLD, "--json",
                            "--max-error-counts", "1e6", "--max-overshoot-pct", "1e6", *gains)
        assert res.returncode == 0, res.stderr[-2000:]
        t = json.loads(res.stdout)["settling_time_s"]
        return math.inf if t is None else t

    hand = settling("--kp", "2", "--ki", "0.5", "--kd", "1.5", "--d-filter", "50")
    assert settling() <= hand


def test_tune_verify_is_what_step_test_then_measures(tmp_path: Path) -> None:
    """`step-test` with the tuned gains, on a fresh emulator of the same bench and seed (every
    command on an emulated bench starts one), reproduces what `tune --verify` measured."""
    bench = tmp_path / "bench.toml"
    bench.write_text(BUILTIN_BENCH.read_text())
    out = tmp_path / "runs"

    def labctl(*args: str):
        res = run_labctl(*args, "--bench", str(bench), "--out", str(out), "--json",
                         timeout=300)
        assert res.returncode == 0, (args, res.stderr[-2000:])
        return json.loads(res.stdout)

    for args in (("calibrate", "--freq", str(FREQ), "--verify-points", "5"),
                 ("sweep", "--points", "21"), ("tf",)):
        labctl(*args)
    row = next(r for r in labctl("tune", "--verify", "--hold", HOLD)["comparison"]
               if r["controller"] == "tune (measured)")
    data = labctl("step-test", "--step-deg", "90", "--hold", HOLD)
    # the same numbers: with frozen idle both start from the power-up state of the same
    # seeded bench and run the same code path (measured: -1.0 and -1.0 counts, settling
    # 3.381 s both); the issue asks for 1.5 counts. Each also rests inside the settling
    # law's band.
    assert abs(data["final_error_counts"] - row["final_error_counts"]) <= 1.5, \
        (data["final_error_counts"], row["final_error_counts"])
    for e in (data["final_error_counts"], row["final_error_counts"]):
        assert -1.0 <= e <= 2.0, (data["final_error_counts"], row["final_error_counts"])
    assert data["passed"]
