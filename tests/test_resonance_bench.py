"""``find_resonance`` on emulated benches: the doublet judged by the emulator's truth, and the
bench time the search spends (issue 16: <= 5 s; it was 9.3 s of device time, 11.5 s with the
host's idle time, before each capture's transient was modelled).

Bench time is the device clock from the run's start to its close, as the run file records
it; with frozen idle (the suite's default) it is emulated time only, the same on every
machine, so it is a fair unit test. Wall time is not (benchmarks/session_bench.py).
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

import numpy as np
import pytest

from labctl.core.config import BUILTIN_BENCH
from labctl.core.store.reader import open_run
from labctl.core.store.writer import RunStore
from procedures.resonance import ResonanceParams, find_resonance
from tests.helpers.benches import bench_of
from tests.test_tracking import BENCHES as TRACKING_BENCHES

#: the built-in bench (split 20 Hz at 28035 Hz, Q 700), the tracking tests' second bench,
#: and a low-Q ring with a wide split far off the band's centre
BENCHES = {
    "built-in": BUILTIN_BENCH.read_text(),
    "second": TRACKING_BENCHES["second"],
    "low-Q": """
[emulator]
seed = 6
[emulator.ring]
q_factor = 300.0
split_Hz = 40.0
freq_offset_Hz = -300.0
""",
}


def search(text: str, out: Path, params: ResonanceParams | None = None):
    """One search with the run's bench time recorded as the CLI records it; (result,
    truth, bench_time_s from the run file)."""
    with bench_of(text) as (bench, handle):
        run = RunStore(out).create("resonance", params={}, bench={}, bench_id=bench.bench_id)
        run.time_bench(lambda: bench.fpga.status().clock_s)
        with run:
            res = find_resonance(bench, run, params or ResonanceParams())
        truth = handle.truth()
    return res, truth, open_run(run.path).bench_time_s


@pytest.mark.parametrize("name", list(BENCHES))
def test_the_doublet_within_a_tenth_of_a_hertz_in_under_5_s_of_bench_time(
        name: str, tmp_path: Path) -> None:
    res, truth, bench_s = search(BENCHES[name], tmp_path)
    f_true = np.sort(truth["modal_freqs_hz"])
    q_true = 0.5 / truth["params"]["zeta"]
    fit = res.fit
    err = np.asarray(fit.freqs_hz) - f_true
    # measured: <= 0.02 Hz (built-in), 0.05 (second), 0.13 (low-Q, linewidth 93 Hz); the
    # 11.5 s search before was as close (0.02, 0.02, 0.07 Hz); issue 18 asks for 0.5 Hz
    assert np.all(np.abs(err) <= (0.3 if name == "low-Q" else 0.1)), err
    assert np.all(np.abs(err) <= 4 * np.asarray(fit.freqs_sigma_hz)), (err, fit.freqs_sigma_hz)
    split_err = fit.split_hz - (f_true[1] - f_true[0])
    assert abs(split_err) <= (0.3 if name == "low-Q" else 0.1), split_err
    assert abs(split_err) <= 4 * fit.split_sigma_hz
    assert all(abs(q - q_true) <= 0.02 * q_true for q in fit.q_factors), fit.q_factors
    # measured 1.18 s (built-in, second 1.25, low-Q 0.98): captures, settles, ramps
    assert bench_s is not None and 0.5 < bench_s <= 5.0, bench_s
    assert res.captures == 2 * (16 + 15)
    # the responses stored and plotted are the settled ones the fit explained: within the
    # noise of its model (measured 0.2-0.6 % of the peak; a capture's last window, with
    # what is left of its step's transient, is off by up to 20 %)
    peak = np.abs(res.responses).max()
    assert np.abs(res.responses - fit.predict(res.freqs_hz)).max() <= 0.02 * peak


def test_the_search_spends_its_bench_time_on_its_captures(tmp_path: Path) -> None:
    # every fine capture is max(4, ceil(2 tau / window) + 1) windows of 64 periods after its
    # step, and nothing else: with frozen idle consecutive captures end exactly that far apart
    res, truth, _ = search(BENCHES["built-in"], tmp_path)
    with open_run_file(tmp_path) as f:
        cap = f["entry/captures"]
        n = int(cap.attrs["points"])
        t, freq = cap["t"][:n], cap["freq"][:n]
    tau = 1.0 / (truth["params"]["zeta"] * 2 * np.pi * min(truth["modal_freqs_hz"]))
    fine_t = np.diff(t[2 * 16:2 * 16 + 15])                 # the first fine pattern's sweep
    window = 64 / freq[2 * 16 + 1:2 * 16 + 15]
    windows = fine_t / window
    expected = max(4, int(np.ceil(2 * tau / float(np.mean(window)))) + 1)   # 8
    assert np.allclose(windows, np.round(windows), atol=0.02)
    assert np.all(np.abs(np.round(windows) - expected) <= 1), (windows, expected)
    coarse_t = np.diff(t[:16]) / (64 / freq[1:16])          # 10 ms: 5 windows, then one
    assert np.allclose(coarse_t, 6, atol=0.02), coarse_t


@contextlib.contextmanager
def open_run_file(out: Path):
    import h5py

    (path,) = out.glob("*-resonance-*.h5")
    with h5py.File(path, "r") as f:
        yield f


def test_labctl_resonance_records_under_5_s_of_bench_time(labctl, tmp_path: Path) -> None:
    res = labctl("resonance", "--out", str(tmp_path), "--json")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    rec = open_run(out["run_file"])
    # the built-in bench, frozen idle: the device time of the captures, ramps included
    assert rec.bench_time_s is not None and 0.5 < rec.bench_time_s <= 5.0, rec.bench_time_s
    assert out["captures"] == 62
    # its planted doublet (28035 +- 10 Hz, Q 700; docs/bench.md's defaults)
    assert out["modal_freqs_hz"] == pytest.approx([28025.0, 28045.0], abs=0.1)
    assert out["q_factors"] == pytest.approx([700.0, 700.0], rel=0.02)
    assert all(Path(f).exists() for f in out["figures"])
