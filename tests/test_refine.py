"""Vibrometer-assisted refinement (issue 13), judged by the emulator's ground truth.

A calibration cancels what the sensors see; the planted sensor gain error and k-1
contamination leave a true TWR the sensors cannot see. Scans of the emulator's *true*
surface at u = +1 and -1 (``sim.scan_synth.synthesize_surfaces`` of ``surface_from_truth``,
with vibrometer noise) feed ``procedures.refine``; the test then re-drives the *stored*
refined path at u = +-1, lets the ring settle and reads the true A_f, A_b. Procedures never
see the truth.
"""

from __future__ import annotations

import json
import math
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from labctl.core.benchstate import BenchState
from labctl.core.store.reader import open_run
from labctl.core.store.writer import RunStore
from procedures import refine as rf
from procedures.calibrate import CalibrateParams, calibrate, stored_entry
from procedures.capture import capture_current
from procedures.influence import DrivePoint, Influence
from procedures.scan import Geometry, process_paths
from sim.scan_synth import SynthSpec, surface_from_truth, synthesize_surfaces, write_scan

from .conftest import ROOT, run_labctl
from .test_calibrate import emulated
from .test_calibration_bound import DOUBLET, OPERATING_HZ, SETTLE_S, _bench

#: the truth is read 10 modal time constants after the ramp (e^-10 of the step left)
TRUTH_SETTLE_S = 10 * 7.95e-3


def _truth(bench, handle, u: float) -> tuple[float, dict]:
    bench.fpga.ramp_to_u(u)
    capture_current(bench, 11, settle_s=TRUTH_SETTLE_S)      # device-timed settling
    t = handle.truth()
    fa, fb = abs(t["A_f"]), abs(t["A_b"])
    return min(fa, fb) / max(fa, fb), t


def _scan_waves(tmp: Path, surfaces: list[dict], seed: int) -> list[rf.ScanWaves]:
    """Synthetic vibrometer scans (UFF, velocity time records, 1 % noise per point) of the
    given true surfaces at u = +1, -1, read back as the command reads them."""
    scan = synthesize_surfaces(SynthSpec(k=11, noise=0.01, freq_hz=OPERATING_HZ, seed=seed),
                               surfaces, [1.0, -1.0])
    files = write_scan(scan, tmp / f"scan-{seed}.uff")
    res = process_paths(files, k=11, geometry=Geometry(r_in=0.05, r_out=0.075), u=None,
                        freq_hz=None, nominal_hz=28000.0)
    return [rf.scan_waves(s, 11) for s in res.settings]


def _ends(entry: dict) -> tuple[np.ndarray, np.ndarray]:
    amp = np.asarray(entry["table"]["amplitudes"], float)
    ph = np.asarray(entry["table"]["phases_rad"], float)
    return amp[-1] * np.exp(-1j * ph[-1]), amp[0] * np.exp(-1j * ph[0])


#: 2 % k-1 contamination + 2 % sensor gain error, and 4 % / 4 %, on two seeds each (seed 6
#: is the worst draw of docs/calibration.md's table: true TWR 0.024 and 0.048)
CASES = [(6, 0.02), (7, 0.02), (6, 0.04), (7, 0.04)]


def test_refinement_reaches_the_truth_on_2_and_4_percent_benches(tmp_path: Path) -> None:
    rows = []
    for seed, e in CASES:
        with emulated(_bench(seed, e, e, -0.5 * e), tmp_path) as (bench, handle):
            params = CalibrateParams(freq_hz=OPERATING_HZ, settle_s=SETTLE_S, verify_points=3,
                                     verify_before=False, gain_tolerance=e,
                                     contamination_tolerance=e, doublet=DOUBLET)
            run = RunStore(tmp_path).create("calibrate", params={}, bench={},
                                            bench_id=bench.bench_id)
            with run:
                res = calibrate(bench, run, params)
            entry = stored_entry(res, params)
            bench.fpga.load_calibration(entry, source=str(run.path))
            before, surfaces = {}, []
            for u in (1.0, -1.0):
                before[u], t = _truth(bench, handle, u)
                surfaces.append(surface_from_truth(t, 11))
            plus, minus = rf.pick_ends(_scan_waves(tmp_path, surfaces, seed))
            run2 = RunStore(tmp_path).create("calibrate-refine", params={}, bench={},
                                             bench_id=bench.bench_id)
            with run2:
                rr = rf.run_refinement(
                    bench, run2, rf.RefineParams(freq_hz=OPERATING_HZ, settle_s=SETTLE_S),
                    res.influence, (rf.point_from(res.points, 1), rf.point_from(res.points, -1)),
                    _ends(entry), (plus, minus))
            # re-drive the *stored* refined path, as a later command would load it
            bench.fpga.load_calibration(rr.entry(OPERATING_HZ, SETTLE_S, [], ""),
                                        source=str(run2.path))
            ref = rr.refinement
            for end in ("-1", "1"):
                truth = _truth(bench, handle, float(end))[0]
                rows.append((seed, e, end, before[float(end)], truth, ref.estimate[end],
                             ref.bound[end], rr.sensor[end]["twr"]))
    table = "\n".join(f"seed {r[0]} {r[1]:.0%}/{r[1]:.0%} u={r[2]:>2}: true before {r[3]:.4f} "
                      f"after {r[4]:.4f}, estimate {r[5]:.4f}, bound {r[6]:.4f}, sensors "
                      f"{r[7]:.4f}" for r in rows)
    print(table)   # pytest -s: the table of docs/calibration.md
    for _seed, _e, _end, before_t, truth, est, bound, sensor in rows:
        assert truth <= 0.005, table
        assert abs(truth - est) <= 0.001 or truth / 1.5 <= est <= 1.5 * truth, table
        assert truth <= bound, table
        # the refinement did something the sensors could not: before it, the truth was far
        # off; after it, the sensors read the bias they cannot see
        assert before_t > 0.005 and sensor > 0.005, table


def _toy() -> tuple[Influence, DrivePoint, DrivePoint, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(1)
    bf = (rng.standard_normal(3) + 1j * rng.standard_normal(3)) * 1e-6
    bb = (rng.standard_normal(3) + 1j * rng.standard_normal(3)) * 1e-6
    infl = Influence(bf, bb, 1e-9, 6)
    from procedures.influence import best_point

    plus, minus = best_point(infl, 1, 0.5), best_point(infl, -1, 0.5)
    return infl, plus, minus, plus.drive, minus.drive


def test_the_scans_own_frame_cancels_scale_trigger_delay_and_angle_offset() -> None:
    """True waves through a planted map [[1, x], [y, 1]]: the refined points cancel the true
    unwanted waves, whatever common factor (scale, trigger phase) and angle offset delta
    the scan frame has (A_f e^{-ik delta}, A_b e^{+ik delta})."""
    infl, plus, minus, dp, dm = _toy()
    x, y = 0.03 - 0.02j, -0.025 + 0.01j
    true = rf.true_frame(infl, x, y)      # the true ring, seen through the sensors as infl
    results = []
    for lam, delta in ((1.0, 0.0), (3.7 * np.exp(1.1j), math.radians(4.0))):
        waves = []
        for u, d in ((1.0, dp), (-1.0, dm)):
            af, ab = complex(true.bf @ d), complex(true.bb @ d)
            waves.append(rf.ScanWaves(u, lam * af * np.exp(-11j * delta),
                                      lam * ab * np.exp(11j * delta), 1e-12, 1e-12, 100,
                                      0.0, 0.0, f"u{u}"))
        ref = rf.refine(infl, plus, minus, waves[0], waves[1], dp, dm, 0.5)
        p, m = ref.points[1].drive, ref.points[-1].drive
        tw_p = abs(true.bb @ p) / abs(true.bf @ p)
        tw_m = abs(true.bf @ m) / abs(true.bb @ m)
        assert ref.before["1"] > 0.01 and tw_p < 1e-9 and tw_m < 1e-9
        assert ref.coupling["x"] == pytest.approx(x, abs=1e-9)
        assert ref.coupling["y"] == pytest.approx(y, abs=1e-9)
        results.append(np.concatenate([p, m]))
    assert np.allclose(results[0], results[1], atol=1e-12)


def test_scans_at_the_wrong_u_or_mirrored_are_refused() -> None:
    from labctl.core.errors import InputError

    w = rf.ScanWaves(1.0, 1e-6 + 0j, 1e-8 + 0j, 1e-9, 1e-9, 100, 0.0, 0.0, "a.uff")
    with pytest.raises(InputError, match="u = -1"):
        rf.pick_ends([w])
    mirrored = rf.ScanWaves(-1.0, 1e-6 + 0j, 1e-8 + 0j, 1e-9, 1e-9, 100, 0.0, 0.0, "b.uff")
    with pytest.raises(InputError, match="toward"):
        rf.pick_ends([w, mirrored])


BENCH = _bench(6, 0.02, 0.02, -0.01)


def test_the_cli_workflow_hold_scan_refine(tmp_path: Path) -> None:
    """calibrate, scan synth --calibrated at u = +1 (UFF) and -1 (CSV), --refine-with both;
    the stored refined calibration judged by the emulator's truth; the run file's
    parameters and links; --hold-at ends by --hold-s and by SIGINT with exit 0, success."""
    bench = tmp_path / "b.toml"
    bench.write_text(BENCH)
    out = tmp_path / "runs"
    common = ["--bench", str(bench), "--out", str(out)]
    r = run_labctl("calibrate", *common, "--freq", str(OPERATING_HZ), "--verify-points", "3")
    assert r.returncode == 0, r.stderr
    for u, name in (("1", "plus.uff"), ("-1", "minus.csv")):
        kind = ["--kind", "phasor"] if name.endswith(".csv") else []
        r = run_labctl("scan", "synth", *common, "--calibrated", "--u", u, "-o",
                       str(tmp_path / name), *kind)
        assert r.returncode == 0, r.stderr
    r = run_labctl("calibrate", *common, "--json", "--refine-with",
                   f"{tmp_path / 'plus.uff'},{tmp_path / 'minus.csv'}")
    assert r.returncode == 0, r.stderr
    summ = json.loads(r.stdout)
    rec = open_run(summ["run_file"])
    assert rec.status == "success"
    assert {"scan_plus", "scan_minus", "calibration"} <= set(rec.links)
    assert rec.links["scan_plus"].name == "plus.uff"
    assert "refine_with" in rec.params
    state = BenchState(out, rec.bench_id or "")
    entry = state.get("calibration")
    assert entry is not None and Path(entry["source"]).name == Path(rec.path).name
    assert entry["refined_with"] == [str(tmp_path / "plus.uff"), str(tmp_path / "minus.csv")]
    # the truth of the stored refined path
    with emulated(BENCH, tmp_path) as (b, handle):
        b.load_calibration(entry)
        b.fpga.frequency_hz = entry["freq_hz"]
        from procedures.capture import energise

        energise(b)
        for end in ("-1", "1"):
            truth = _truth(b, handle, float(end))[0]
            est = summ["twr_at"][end]
            assert truth <= 0.005 and summ["twr_scanned_before"][end] > 0.01
            assert abs(truth - est) <= 0.001 or truth / 1.5 <= est <= 1.5 * truth
            assert truth <= summ["twr_bound_at"][end]
    # the report shows the refined calibration with its bound as the uncertainty statement
    r = run_labctl("report", str(out), "--json")
    assert r.returncode == 0, r.stderr
    section = next(x for x in json.loads(r.stdout)["runs"]
                   if x["procedure"] == "calibrate-refine")
    twr = {n["key"]: n["uncertainty"] for n in section["numbers"]
           if n["key"].startswith("twr_at.")}
    assert set(twr) == {"twr_at.-1", "twr_at.1"}, section["numbers"]
    assert all(v.startswith("true value <= ") and "99% bound" in v for v in twr.values())
    # the hold: ended by --hold-s ...
    r = run_labctl("calibrate", *common, "--hold-at", "1", "--hold-s", "1", "--json")
    assert r.returncode == 0, r.stderr
    hold = json.loads(r.stdout)
    assert hold["ended"] == "duration" and hold["captures"] >= 2
    rec = open_run(hold["run_file"])
    assert rec.status == "success" and rec.params["hold_at"] == 1.0
    assert len(rec.data("hold")["twr"]) == hold["captures"]
    # ... and by Ctrl-C (SIGINT): exit 0, success, outputs off, captures on disk
    _hold_until_sigint(common)


def _hold_until_sigint(common: list[str]) -> None:
    from tests.helpers.children import default_signals

    p = subprocess.Popen([sys.executable, "-m", "labctl", "calibrate", *common, "--hold-at",
                          "-1", "--json"], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, preexec_fn=default_signals,
                         env={**__import__("os").environ, "PYTHONPATH": str(ROOT)})
    seen, t0 = "", time.monotonic()
    try:
        while "take the scan now" not in seen and time.monotonic() - t0 < 60:
            if select.select([p.stderr], [], [], 1.0)[0]:
                seen += p.stderr.readline()       # type: ignore[union-attr]
        assert "take the scan now" in seen, seen
        time.sleep(0.3)
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, seen + err
    hold = json.loads(out)
    assert hold["ended"] == "interrupted" and hold["captures"] >= 1
    rec = open_run(hold["run_file"])
    assert rec.status == "success"
    assert len(rec.data("hold")["twr"]) == hold["captures"]


def test_bad_refine_and_hold_options_exit_2(tmp_path: Path) -> None:
    bench = tmp_path / "b.toml"
    bench.write_text(BENCH)
    r = run_labctl("calibrate", "--bench", str(bench), "--out", str(tmp_path),
                   "--refine-with", str(tmp_path / "missing.uff"))
    assert r.returncode == 2 and "no such scan file" in r.stderr
    assert "Traceback" not in r.stderr
    r = run_labctl("calibrate", "--bench", str(bench), "--out", str(tmp_path),
                   "--hold-at", "2")
    assert r.returncode == 2 and "[-1, 1]" in r.stderr
    real = tmp_path / "real.toml"
    real.write_text('[ports]\nfpga = "/dev/null"\n')
    r = run_labctl("scan", "synth", "--bench", str(real), "--calibrated", "--u", "1",
                   "-o", str(tmp_path / "x.uff"), "--out", str(tmp_path))
    assert r.returncode == 2 and "real bench" in r.stderr
    assert not list(tmp_path.glob("*.h5"))
