"""``labctl calibrate --hold-at U`` and ``--refine-with SCAN...`` (the vibrometer-assisted
refinement), and the emulator side of ``labctl scan synth --calibrated``.

Helpers of the commands in :mod:`labctl.cli.commands.calibrate` and
:mod:`labctl.cli.commands.scan`; the numerics are :mod:`procedures.refine` and
:mod:`procedures.hold`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any


def _calibration(s: Any, calibration: Path | None) -> dict[str, Any]:
    """The calibration to hold or refine (``--calibration RUN``, else the bench's current
    one), loaded into the FPGA and linked; the bench energised at its frequency."""
    from labctl.core.errors import InputError
    from procedures.capture import energise

    entry = s.run.use("calibration", s.state, calibration, required=True)
    if "line" not in entry:
        raise InputError(f"calibration {entry.get('source')} has no control path")
    s.bench.load_calibration(entry)
    s.bench.fpga.frequency_hz = float(entry.get("freq_hz")
                                      or s.loaded.config.stator["nominal_freq_Hz"])
    energise(s.bench)
    return entry


def hold(bench_file: Path | None, out: Path, u: float, hold_s: float | None,
         calibration: Path | None, json_out: bool, track: bool | None = None) -> None:
    """Hold the calibrated path at u until Ctrl-C (or ``--hold-s``): exit 0, status success."""
    import math

    from labctl.cli.commands.common import bench_run, resolve_track
    from labctl.cli.console import emit_json, err
    from labctl.core.config import resolve_bench
    from procedures.hold import HoldParams, hold_at

    loaded = resolve_bench(bench_file)
    params = HoldParams(u=u, duration_s=math.inf if hold_s is None else hold_s,
                        k=int(loaded.config.stator["k"]))
    params.validate()
    with bench_run(loaded, out, "calibrate-hold",
                   {"hold_at": u, "duration_s": params.duration_s}) as s:
        entry = _calibration(s, calibration)
        params = HoldParams(u=u, duration_s=params.duration_s, k=params.k,
                            settle_s=float(entry.get("settle_s") or 0.05),
                            track=resolve_track(track, s.bench, entry))
        res = hold_at(s.bench, s.run, params, say=lambda m: err.print(m))
        summ = {"u": u, "captures": res.captures, "held_s": res.held_s, "ended": res.ended,
                "sensor_twr": res.twr, "sensor_A_f": res.A_f, "sensor_A_b": res.A_b,
                "rms_m": res.rms_m, "calibration": entry.get("source"),
                "tracked": params.track, "run_file": str(s.run.path)}
        s.run.set_results(summ, key=["u", "captures", "held_s", "sensor_twr"])
    if json_out:
        emit_json(summ)
    else:
        err.print(f"held u = {u:+g} for {res.held_s:.1f} s ({res.ended}): {res.captures} "
                  f"captures, sensor TWR {res.twr:.4f}, RMS amplitude "
                  f"{res.rms_m * 1e6:.3f} um; outputs off")


def _source_results(entry: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """The influence and the points of a calibration: its own entry's (a refined one), else
    its run file's results."""
    from labctl.core.errors import InputError
    from labctl.core.store.reader import open_run

    if "influence" in entry and "points" in entry:
        return entry["influence"], entry["points"]
    rec = open_run(entry["source"])
    if "influence" not in rec.results or "points" not in rec.results:
        raise InputError(f"calibration {entry['source']} does not state its influence and "
                         "points (made by an older labctl)", hint="run `labctl calibrate`")
    return rec.results["influence"], rec.results["points"]


def read_scans(files: list[Path], loaded: Any) -> list[Any]:
    """The scans' true waves per setting (:func:`procedures.refine.scan_waves`)."""
    import math

    from procedures.refine import scan_waves
    from procedures.scan import Geometry, process_paths

    cfg = loaded.config
    st, k = cfg.stator, int(cfg.stator["k"])
    c = tuple(st.get("scan_centre_m", (0.0, 0.0)))   # as `labctl scan` places the stator
    geom = Geometry(centre=(float(c[0]), float(c[1])),
                    theta0=math.radians(float(st.get("scan_theta0_deg", 0.0))),
                    r_in=float(st["r_in_m"]), r_out=float(st["r_out_m"]))
    opts = {"k": k, "geometry": geom, "freq_hz": None,
            "nominal_hz": float(cfg.stator["nominal_freq_Hz"])}
    res = process_paths(files, u=None, **opts)
    if len(res.settings) == 2 and all(st.u is None for st in res.settings):
        # two unlabelled settings (a plain PSV export): the order is u = +1, then -1
        res = process_paths(files, u=[1.0, -1.0], **opts)
    return [scan_waves(st, k) for st in res.settings]


def refine(bench_file: Path | None, out: Path, files: list[Path], calibration: Path | None,
           json_out: bool) -> None:
    """Refine the calibration from scans at u = +-1; store it as the bench's calibration."""
    import numpy as np

    from labctl.cli.commands.common import bench_run
    from labctl.cli.console import emit_json
    from labctl.core.config import resolve_bench
    from procedures import refine as rf

    loaded = resolve_bench(bench_file)
    plus, minus = rf.pick_ends(read_scans(files, loaded))
    with bench_run(loaded, out, "calibrate-refine",
                   {"refine_with": [str(f) for f in files]}) as s:
        entry = _calibration(s, calibration)
        infl, pts = _source_results(entry)
        p1, m1 = rf.point_from(pts, 1), rf.point_from(pts, -1)
        amp = np.asarray(entry["table"]["amplitudes"], float)
        ph = np.asarray(entry["table"]["phases_rad"], float)
        ends = (amp[-1] * np.exp(-1j * ph[-1]), amp[0] * np.exp(-1j * ph[0]))
        params = rf.RefineParams(
            k=int(loaded.config.stator["k"]), freq_hz=float(s.bench.fpga.frequency_hz),
            settle_s=float(entry.get("settle_s") or 0.05),
            a_cap=float(max(*p1.amplitudes, *m1.amplitudes)), path_points=len(amp))
        for role, w in (("scan_plus", plus), ("scan_minus", minus)):
            s.run.link(role, w.file)
        rr = rf.run_refinement(s.bench, s.run, params, rf.influence_from(infl), (p1, m1),
                               ends, (plus, minus))
        summ = {**rf.summary(rr), "run_file": str(s.run.path), "calibration": str(s.run.path),
                "refined_from": entry["source"], "scans": [plus.file, minus.file]}
        s.run.set_results(summ, key=["twr_at.-1", "twr_at.1", "twr_bound_at.-1",
                                     "twr_bound_at.1"])
        s.run.provide("calibration", rr.entry(params.freq_hz, params.settle_s,
                                              [plus.file, minus.file], entry["source"]),
                      state=s.state)
    if json_out:
        emit_json(summ)
    else:
        _print_refine(summ)


def _print_refine(summ: dict[str, Any]) -> None:
    from labctl.cli.console import err

    ln = summ["line"]
    err.print(f"[bold]Eq. 28 (refined): phi2(u) = ({ln['s2']:+.4f} u + {ln['c2']:.4f}) pi, "
              f"phi3(u) = ({-ln['s3']:+.4f} u + {ln['c3']:.4f}) pi[/bold]")
    c = summ["coupling"]
    err.print(f"sensor coupling seen through the scans: |x| {c['abs_x']:.4f}, |y| "
              f"{c['abs_y']:.4f}; k-1 content {summ['k_minus_1_relative']['1']:.4f} (u = +1), "
              f"{summ['k_minus_1_relative']['-1']:.4f} (u = -1) of the wanted wave")
    conf = summ["confidence"]
    for end in ("-1", "1"):
        t = summ["bound_terms"][end]
        err.print(f"u = {end:>2}: true TWR scanned {summ['twr_scanned_before'][end]:.4f} -> "
                  f"estimate {summ['twr_at'][end]:.4f}, {conf:.0%} bound "
                  f"{summ['twr_bound_at'][end]:.4f} (scan noise {t['scan_noise']:.4f}, frame "
                  f"{t['frame']:.4f}, model {t['model']:.4f}); the sensors now read "
                  f"{summ['sensor_twr_at'][end]:.4f}")
    err.print(f"stored as the bench's calibration: {summ['run_file']}")


def scan_files(values: list[str]) -> list[Path]:
    """``--refine-with`` values (repeated, or comma-separated) as existing files."""
    from labctl.core.errors import InputError

    files = [Path(v) for text in values for v in text.split(",") if v.strip()]
    for f in files:
        if not f.is_file():
            raise InputError(f"--refine-with {f}: no such scan file")
    return files
