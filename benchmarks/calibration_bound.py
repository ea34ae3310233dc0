"""Reported TWR, its bound and the truth at u = +-1 (issue 13's table, re-measured).

Calibrates emulated benches with the HARD_RING physics of tests/test_calibrate.py (gains 1,
0.8, 0.6; lags 0/30/-40 deg; doublet split 20 Hz, Q 700) and planted sensor gain error and
k-1 contamination, each with the tolerances its bench file states, reuses one measured
resonance, and judges each by the emulator's truth after re-driving the stored path at
u = +-1. Prints a Markdown table (for docs/calibration.md). Run:

    .venv/bin/python benchmarks/calibration_bound.py
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from labctl.core.store.writer import RunStore  # noqa: E402
from procedures.calibrate import (  # noqa: E402
    CalibrateParams,
    calibrate,
    check_bound,
    check_targets,
    stored_entry,
)
from procedures.resonance import ResonanceParams, find_resonance, settle_time  # noqa: E402
from tests.test_calibrate import emulated, true_twr  # noqa: E402

#: (label, planted sensor gain error, planted k-1 / k+1 contamination, stated tolerances
#: gain / contamination, seeds)
GROUPS = [
    ("gains/lags only (tolerances 1 % / 1 %)", 0.0, (0.0, 0.0), (0.01, 0.01), (5, 6, 7)),
    ("2 % k-1, 2 % sensor gain error (tolerances 2 % / 2 %)", 0.02, (0.02, -0.02),
     (0.02, 0.02), (5, 6, 7)),
    ("4 % / 4 % (tolerances 4 % / 4 %)", 0.04, (0.04, -0.04), (0.04, 0.04), (5, 6, 7)),
]


def bench_text(seed: int, gain: float, cont: tuple[float, float]) -> str:
    # the bench file's default slew limit (5/s): the ring follows the ramps quasi-statically
    return f"""
[emulator]
seed = {seed}
[emulator.actuators]
gains = [1.0, 0.8, 0.6]
phase_lags_deg = [0.0, 30.0, -40.0]
[emulator.ring]
contamination = [{cont[0]}, {cont[1]}]
[emulator.sensors]
gain_error = {gain}
"""


def main() -> None:
    t0 = time.time()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        with emulated(bench_text(5, 0.0, (0.0, 0.0)), out) as (bench, _h):
            run = RunStore(out).create("resonance", params={}, bench={})
            with run:
                res = find_resonance(bench, run, ResonanceParams(coarse_points=14,
                                                                 fine_points=14))
        entry = res.entry()
        doublet = tuple((float(f), float(q)) for f, q in zip(entry["modal_freqs_hz"],
                                                               entry["q_factors"],
                                                               strict=True))
        settle = settle_time(entry)
        print("| planted | seed | reported TWR u = -1 / +1 | 99 % bound u = -1 / +1 | "
              "dominant | true TWR u = -1 / +1 | captures | targets / bound met |")
        print("|---|---|---|---|---|---|---|---|")
        for label, gain, cont, (gt, ct), seeds in GROUPS:
            for seed in seeds:
                with emulated(bench_text(seed, gain, cont), out) as (bench, handle):
                    run = RunStore(out).create("calibrate", params={}, bench={},
                                               bench_id=bench.bench_id)
                    params = CalibrateParams(freq_hz=float(entry["operating_hz"]),
                                             settle_s=settle, verify_points=3,
                                             gain_tolerance=gt, contamination_tolerance=ct,
                                             doublet=doublet)  # type: ignore[arg-type]
                    with run:
                        result = calibrate(bench, run, params)
                    bench.fpga.load_calibration(stored_entry(result, params))
                    truth = {e: true_twr(bench, handle, float(e), settle) for e in ("-1", "1")}
                    est, bound = result.twr_at(), result.twr_bound_at() or {}
                    terms = result.bound_terms() or {}
                    dom = ", ".join(sorted({t["dominant"] for t in terms.values()}))
                    met = (f"{'yes' if not check_targets(result, params) else 'no'} / "
                           f"{'yes' if not check_bound(result, params) else 'no'}")
                    print(f"| {label} | {seed} | {est['-1']:.4f} / {est['1']:.4f} | "
                          f"{bound.get('-1', float('nan')):.4f} / "
                          f"{bound.get('1', float('nan')):.4f} | {dom} | "
                          f"{truth['-1']:.4f} / {truth['1']:.4f} | {result.measurements} | "
                          f"{met} |", flush=True)
    print(f"\n({time.time() - t0:.0f} s wall)")


if __name__ == "__main__":
    main()
