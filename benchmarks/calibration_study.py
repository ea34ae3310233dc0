"""How far `labctl calibrate` gets on imperfect benches: sensor noise, contamination, sensor gains.

Run: .venv/bin/python benchmarks/calibration_study.py   (46 calibrations, about 3.5 minutes on
2 shared cores; ``--quick``: 10, under a minute, prints only)

It writes the tables into docs/calibration.md (between the ``study`` markers) and a short
section into docs/benchmarks.md; ``--no-write`` only prints, ``--json FILE`` keeps every row.

Every case is an emulated bench with the planted physics of ``tests/test_calibrate.py``'s
HARD_RING (actuator gains 1, 0.8, 0.6, phase lags 0, 30, -40 deg, doublet 35 Hz above
nominal, split 20 Hz, orientation 2 deg) with one or more of three imperfections varied:

* ``[emulator.sensors] noise_m``: complex noise of one capture (rms over one drive period,
  falling as 1/sqrt(N) over the N = 64 periods of a capture);
* ``[emulator.ring] contamination``: quasi-static response of the k-1 and k+1 doublets
  relative to the working doublet's resonant gain, planted as ``[c, -c]`` as in HARD_RING
  (and k-1 or k+1 alone, to separate the two);
* ``[emulator.sensors] gain_error``: rms relative gain error of the three sensors (one
  fixed standard-normal draw per sensor from the seed, scaled by it).

The resonance is measured once, on the HARD_RING bench itself, and its operating frequency
and settle time are reused for every case: the doublet (frequencies, Q, split) is the same in
all of them, so the calibration alone is compared. For each case the calibration runs through
the drivers exactly as ``labctl calibrate`` does, then the study, and only the study, reads
the emulator's ground truth: the true A_f, A_b of the k = 11 wave after ``ramp_to_u`` and a
settled capture at 9 values of u (as ``tests/test_calibrate.py`` does). The true TWR is set
beside what the sensors reported, and beside first-order predictions of the two systematic
biases (see docs/calibration.md, "Accuracy"):

* sensor gains g_r: a true travelling wave of amplitude A shows an opposite wave of
  ``beta A``, ``beta = |sum g_r e^{-2 i k theta_r}| / sum g_r``; the calibration cancels what
  the sensors see, so the true TWR settles at about ``beta``;
* k-1 contamination c (k-1 = 10 is 1 mod 3: the three sensors and the three actuators both
  see it as k = 11): it adds ``c g_m`` to both modes' response, which changes nothing for a
  degenerate doublet but, with the doublet's modal responses G_1 != G_2 at the operating
  frequency (per unit g_m), leaves a true TWR of ``|c dG| / |G_1 G_2 + c G|``, with
  ``G = (G_1 + G_2)/2``, ``dG = (G_1 - G_2)/2``. k+1 = 12 is 0 mod 3: it aliases onto the
  uniform mode, which T separates, so it costs nothing.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import re
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).parent))
from _report import write_section  # noqa: E402

from drivers.bench import SerialBench  # noqa: E402
from labctl.cli.benchctx import emulated_or_real  # noqa: E402
from labctl.core.config import parse_bench  # noqa: E402
from labctl.core.errors import LabctlError  # noqa: E402
from labctl.core.store.writer import RunStore  # noqa: E402
from labctl.core.wavemap import ideal_twr  # noqa: E402
from procedures.calibrate import CalibrateParams, calibrate, check_targets  # noqa: E402
from procedures.capture import capture_current  # noqa: E402
from procedures.resonance import ResonanceParams, find_resonance, settle_time  # noqa: E402

DOC = ROOT / "docs" / "calibration.md"
K = 11
N_ACT = 3
U_TRUTH = np.linspace(-1.0, 1.0, 9)
VERIFY_POINTS = 11
TARGET_ENDS = 0.02
TARGET_ERROR = 0.05

BENCH = """
[emulator]
seed = {seed}
[emulator.actuators]
gains = [1.0, 0.8, 0.6]
phase_lags_deg = [0.0, 30.0, -40.0]
[emulator.ring]
freq_offset_Hz = 35.0
split_Hz = {split_Hz}
orientation_deg = 2.0
contamination = [{c_minus}, {c_plus}]
[emulator.sensors]
gain_error = {gain_error}
noise_m = {noise_m}
"""


@dataclass(frozen=True)
class Case:
    """One emulated bench of the study (SI; contamination and gain error as fractions)."""

    group: str
    noise_m: float = 2e-8
    c_minus: float = 0.0  # k-1 contamination
    c_plus: float = 0.0   # k+1 contamination
    gain_error: float = 0.0
    seed: int = 5
    split_Hz: float = 20.0

    def toml(self) -> str:
        return BENCH.format(seed=self.seed, c_minus=repr(self.c_minus),
                            c_plus=repr(self.c_plus), gain_error=repr(self.gain_error),
                            noise_m=repr(self.noise_m), split_Hz=repr(self.split_Hz))


@dataclass
class Row:
    """What one case gave: truth, sensors, captures, predictions."""

    case: Case
    ok: bool = True
    error: str = ""
    true_twr: dict[str, float] = field(default_factory=dict)   # u = -1, +1
    true_max_error: float = math.nan
    sensor_twr: dict[str, float] = field(default_factory=dict)
    sensor_max_error: float = math.nan
    sensor_targets_met: bool = False
    measurements: int = 0
    verification_captures: int = 0
    noise_sigma_fit_m: float = math.nan
    sensor_floor: float = math.nan
    amplitude_m: float = math.nan          # true |A| of the wanted wave at u = +-1 (mean)
    predicted_noise_twr: float = math.nan  # sigma_A / |A| of one capture
    predicted_gain_twr: float = math.nan
    predicted_contamination_twr: float = math.nan
    wall_s: float = math.nan
    sensor_gains: list[float] = field(default_factory=list)

    @property
    def true_ends(self) -> float:
        return max(self.true_twr.values()) if self.true_twr else math.nan

    @property
    def true_met(self) -> bool:
        return bool(self.ok and self.true_ends <= TARGET_ENDS
                    and self.true_max_error <= TARGET_ERROR)


NOISE_SEEDS = (5, 6, 7)


def cases(quick: bool = False) -> list[Case]:
    """The study's grid: one-factor sweeps, then a small noise x contamination grid.

    Noise levels are repeated over three seeds (each seed is one set of noise draws: the
    same seed scales the same draws); contamination is deterministic; a sensor gain error is
    one fixed draw per seed, so what matters is the draw's beta (the predicted column).
    """
    noise = [0.0, 2e-8, 1e-7, 2e-7, 3e-7, 5e-7, 1e-6, 2e-6]
    cont = [0.0, 0.01, 0.02, 0.03, 0.04, 0.05]
    gains = [(0.0, 5), (0.01, 5), (0.02, 5), (0.03, 5), (0.05, 5), (0.03, 6), (0.05, 6),
             (0.03, 7), (0.05, 7)]
    seeds = NOISE_SEEDS
    if quick:
        noise, cont, gains, seeds = [2e-8, 5e-7], [0.01, 0.05], [(0.03, 5)], (5, 6)
    out = [Case("noise", noise_m=n, seed=s) for n in noise for s in (seeds if n else seeds[:1])]
    out += [Case("contamination", c_minus=c, c_plus=-c) for c in cont]
    out += [Case("contamination", c_minus=0.05), Case("contamination", c_plus=0.05),
            Case("contamination", c_minus=0.05, split_Hz=0.0)]
    out += [Case("gain", gain_error=g, seed=s) for g, s in gains]
    if not quick:
        out += [Case("combined", noise_m=n, c_minus=c, c_plus=-c, gain_error=0.01)
                for n in (2e-8, 2e-7, 5e-7) for c in (0.01, 0.03)]
    return out


@contextlib.contextmanager
def emulated(text: str, out: Path) -> Iterator[tuple[Any, Any]]:
    """An emulated bench on a pty, opened through the drivers (tests/test_calibrate.py)."""
    loaded = parse_bench(text, "study-bench.toml")
    with emulated_or_real(loaded, quiet=True) as (url, _amp, handle), \
            SerialBench(loaded.config, fpga_url=url, handle_signals=False) as bench:
        yield bench, handle


def truth_waves(bench: Any, handle: Any, u: float, settle_s: float) -> tuple[complex, complex]:
    """Drive u through the FPGA's control path, settle (device-timed), read the true waves."""
    bench.fpga.ramp_to_u(float(u))
    capture_current(bench, K, settle_s=settle_s)
    t = handle.truth()
    return complex(t["A_f"]), complex(t["A_b"])


def twr(af: complex, ab: complex) -> float:
    fa, fb = abs(af), abs(ab)
    return min(fa, fb) / max(fa, fb)


def gain_bias(sensor_gains: Any) -> float:
    """First-order true TWR left by sensor gains g_r: |sum g_r e^{-2ik theta_r}| / sum g_r."""
    g = np.asarray(sensor_gains, float)
    th = 2 * np.pi * np.arange(g.size) / g.size
    return float(abs(np.sum(g * np.exp(-2j * K * th))) / np.sum(g))


def modal_response(f_hz: float, f_mode: float, q: float) -> complex:
    """G_j / g_m of a doublet mode at drive frequency f (sim/plant.py's envelope law)."""
    w, wj, z = 2 * np.pi * f_hz, 2 * np.pi * f_mode, 0.5 / q
    return complex(2 * z * wj**2 / (wj**2 - w**2 + 2j * z * wj * w))


def contamination_bias(params: dict[str, Any], f_hz: float, q: float) -> float:
    """First-order true TWR left by k-1 contamination c: ``|c dG| / |G_1 G_2 + c G|``.

    In wave coordinates the doublet maps force waves (F_f, F_b) to
    ``A_f = G F_f + dG e^{2ik psi} F_b``, ``A_b = G F_b + dG e^{-2ik psi} F_f`` (G, dG the mean
    and half-difference of the modal responses, per unit g_m); the sensors see ``G + c`` in
    place of G. Cancelling the seen A_b leaves the true ``A_b = dG c F_f e^{-2ik psi}/(G + c)``
    beside ``A_f = (G_1 G_2 + c G) F_f/(G + c)``.
    """
    g1 = modal_response(f_hz, params["f1"], q)
    g2 = modal_response(f_hz, params["f2"], q)
    c = params["contamination"][0]
    mean, half = (g1 + g2) / 2, (g1 - g2) / 2
    return float(abs(c * half) / abs(g1 * g2 + c * mean))


def measure_resonance(out: Path) -> dict[str, Any]:
    """The doublet of the study's bench (HARD_RING: noise 2e-8, contamination 1 %, gains 1 %)."""
    case = Case("resonance", c_minus=0.01, c_plus=-0.01, gain_error=0.01)
    w0 = time.perf_counter()
    with emulated(case.toml(), out) as (bench, _handle):
        run = RunStore(out).create("resonance", params={}, bench={}, bench_id=bench.bench_id)
        with run:
            res = find_resonance(bench, run, ResonanceParams(coarse_points=14, fine_points=14))
    fit = res.fit
    return {"operating_hz": fit.operating_hz, "settle_s": settle_time(res.entry()),
            "freqs_hz": list(fit.freqs_hz), "q": list(fit.q_factors), "split_hz": fit.split_hz,
            "captures": res.captures, "wall_s": time.perf_counter() - w0}


def run_case(case: Case, res: dict[str, Any], out: Path) -> Row:
    """Calibrate one emulated bench, then judge it by the emulator's truth."""
    row = Row(case)
    w0 = time.perf_counter()
    settle = res["settle_s"]
    with emulated(case.toml(), out) as (bench, handle):
        planted = handle.truth()["params"]
        row.sensor_gains = [float(g) for g in planted["sensor_gains"]]
        row.predicted_gain_twr = gain_bias(row.sensor_gains)
        q = 0.5 / planted["zeta"]
        row.predicted_contamination_twr = contamination_bias(planted, res["operating_hz"], q)
        run = RunStore(out).create("calibrate", params={}, bench={}, bench_id=bench.bench_id)
        params = CalibrateParams(freq_hz=res["operating_hz"], settle_s=settle,
                                 verify_points=VERIFY_POINTS)
        try:
            with run:
                result = calibrate(bench, run, params)
        except LabctlError as exc:  # a bench fault or a search that gave up: a result too
            row.ok, row.error = False, f"{type(exc).__name__}: {exc}"
            row.wall_s = time.perf_counter() - w0
            return row
        row.sensor_twr = result.twr_at()
        row.sensor_max_error = result.max_twr_error()
        row.sensor_targets_met = not check_targets(result, params)
        row.measurements = result.measurements
        row.verification_captures = result.verification_captures
        row.noise_sigma_fit_m = result.influence.sigma
        row.sensor_floor = result.twr_floor
        waves = {float(u): truth_waves(bench, handle, u, settle) for u in U_TRUTH}
        trs = {u: twr(*w) for u, w in waves.items()}
        row.true_twr = {"-1": trs[-1.0], "1": trs[1.0]}
        row.true_max_error = max(abs(t - float(ideal_twr(u))) for u, t in trs.items())
        row.amplitude_m = 0.5 * sum(max(abs(a) for a in waves[u]) for u in (-1.0, 1.0))
        # one capture's complex noise on A_f or A_b: sqrt(E|noise|^2 / n) over n sensors
        sigma_a = case.noise_m / math.sqrt(params.n_periods) / math.sqrt(N_ACT)
        row.predicted_noise_twr = sigma_a / row.amplitude_m
    row.wall_s = time.perf_counter() - w0
    return row


# ---------------------------------------------------------------------------------- report

def _f(x: float, fmt: str = ".4f") -> str:
    return "-" if x is None or not math.isfinite(x) else format(x, fmt)


def _pct(x: float) -> str:
    return f"{100 * x + 0.0:g} %"  # + 0.0: no "-0 %"


def _yes(b: bool) -> str:
    return "yes" if b else "**no**"


COLUMNS = ("true TWR u=-1 / +1 | true max err | sensor TWR u=-1 / +1 | sensor max err | "
           "captures (cal + verif) | targets met: true / sensor |")


def _cells(r: Row) -> str:
    if not r.ok:
        return f"calibration stopped: {r.error} | | | | | **no** / **no** |"
    return (f"{_f(r.true_twr['-1'])} / {_f(r.true_twr['1'])} | {_f(r.true_max_error)} | "
            f"{_f(r.sensor_twr['-1'])} / {_f(r.sensor_twr['1'])} | {_f(r.sensor_max_error)} | "
            f"{r.measurements} + {r.verification_captures} | {_yes(r.true_met)} / "
            f"{_yes(r.sensor_targets_met)} |")


def table(rows: list[Row], group: str) -> list[str]:
    """A markdown table of one group of rows."""
    head = {
        "contamination": "| contamination k-1, k+1 | predicted TWR |",
        "gain": "| sensor gain error (rms), seed | realised sensor gains | predicted TWR (beta) |",
        "combined": "| noise_m, contamination, gain error | predicted bound (beta + cont.) |",
    }[group]
    lines = [f"{head} {COLUMNS}", "|---" * (head.count("|") - 1 + COLUMNS.count("|")) + "|"]
    for r in (r for r in rows if r.case.group == group):
        c = r.case
        if group == "contamination":
            first = (f"{_pct(c.c_minus)}, {_pct(c.c_plus)}"
                     + (f" (split {c.split_Hz:g} Hz)" if c.split_Hz != 20.0 else "")
                     + f" | {_f(r.predicted_contamination_twr)}")
        elif group == "gain":
            first = (f"{_pct(c.gain_error)}, {c.seed} | "
                     f"{', '.join(f'{g:.4f}' for g in r.sensor_gains)} | "
                     f"{_f(r.predicted_gain_twr)}")
        else:
            first = (f"{c.noise_m:.0e}, {_pct(c.c_minus)}, {_pct(c.gain_error)} | "
                     f"{_f(r.predicted_gain_twr + r.predicted_contamination_twr)}")
        lines.append(f"| {first} | {_cells(r)}")
    return lines


def noise_table(rows: list[Row]) -> list[str]:
    """The noise sweep, summarised over its seeds (mean and worst of the true TWR)."""
    lines = ["| noise_m (m, 1 period) | sigma_A/\\|A\\| of one capture | seeds | true TWR at "
             "u = +-1: mean (worst) | true max err: worst | sensor TWR at u = +-1: mean | "
             "sensor max err: worst | captures (cal + verif) | seeds meeting targets: true / "
             "sensor |", "|---|---|---|---|---|---|---|---|---|"]
    grp = [r for r in rows if r.case.group == "noise"]
    for n in sorted({r.case.noise_m for r in grp}):
        rs = [r for r in grp if r.case.noise_m == n]
        ok = [r for r in rs if r.ok]
        ends = [t for r in ok for t in r.true_twr.values()]
        sens = [t for r in ok for t in r.sensor_twr.values()]
        caps = sorted({f"{r.measurements} + {r.verification_captures}" for r in ok})
        level = f"{n:.0e}" if n else "0"
        pred = np.mean([r.predicted_noise_twr for r in ok]) if ok else math.nan
        lines.append(
            f"| {level} | {_f(pred)} | {len(rs)} | {_f(np.mean(ends) if ends else math.nan)} "
            f"({_f(max(ends) if ends else math.nan)}) | "
            f"{_f(max((r.true_max_error for r in ok), default=math.nan))} | "
            f"{_f(np.mean(sens) if sens else math.nan)} | "
            f"{_f(max((r.sensor_max_error for r in ok), default=math.nan))} | "
            f"{', '.join(caps) or '-'} | {sum(r.true_met for r in rs)} / "
            f"{sum(r.sensor_targets_met for r in rs)} of {len(rs)} |")
    failed = [r for r in grp if not r.ok]
    lines += [f"| {r.case.noise_m:.0e} seed {r.case.seed}: {r.error} |" for r in failed]
    return lines


def threshold(rows: list[Row], group: str, key: Any, fmt: Any = str) -> str:
    """The first swept value at which some case's true TWR at u = +-1 exceeds the target."""
    grp = sorted((r for r in rows if r.case.group == group), key=key)
    for r in grp:
        if not r.ok or not r.true_ends <= TARGET_ENDS:
            last = [key(q) for q in grp if key(q) < key(r)]
            return f"{fmt(key(r))} (met up to {fmt(last[-1]) if last else '-'})"
    return "beyond the sweep"


def report(rows: list[Row], res: dict[str, Any], wall_s: float, command: str) -> str:
    """The markdown block of docs/calibration.md: set-up, four tables, thresholds."""
    noise_rows = [r for r in rows if r.case.group == "noise" and r.ok]
    lines = [
        "Reproduce: `" + command + "` "
        f"(this run: {len(rows)} calibrations, {wall_s:.0f} s wall on a shared 2-core machine).",
        "",
        "Bench: HARD_RING of tests/test_calibrate.py (gains 1, 0.8, 0.6; lags 0, 30, -40 deg; "
        f"doublet {res['freqs_hz'][0]:.2f} / {res['freqs_hz'][1]:.2f} Hz, Q "
        f"{res['q'][0]:.0f} / {res['q'][1]:.0f}, split {res['split_hz']:.2f} Hz, from one "
        f"`find_resonance` of {res['captures']} captures, reused by every case: operating "
        f"frequency {res['operating_hz']:.2f} Hz, settle {1e3 * res['settle_s']:.1f} ms). "
        "Calibration with the default `CalibrateParams` (drive 0.5, 64-period captures), "
        f"{VERIFY_POINTS}-point verification sweeps. Unless varied: noise_m 2e-8 m, no "
        "contamination, no sensor gain error, seed 5. *True* values come from the emulator's "
        f"ground truth at {U_TRUTH.size} u values (after `ramp_to_u` and a settled capture); "
        "*sensor* values are what the calibration's own verification sweep reported (what "
        "`labctl calibrate` judges its targets by). "
        f"Targets: TWR <= {TARGET_ENDS} at u = +-1 and max |TWR(u) - ideal| <= {TARGET_ERROR}.",
        "",
        "#### Sensor noise", "",
        *noise_table(rows), "",
        "#### Contamination (k-1, k+1)", "",
        *table(rows, "contamination"), "",
        "#### Sensor gain error", "",
        *table(rows, "gain"), "",
    ]
    if any(r.case.group == "combined" for r in rows):
        lines += ["#### Combined (sensor gain error 1 %, contamination [c, -c])", "",
                  *table(rows, "combined"), ""]
    amp = np.mean([r.amplitude_m for r in noise_rows]) if noise_rows else math.nan
    # the two systematic predictions against the truth (rows at the default noise only)
    syst = [(r, r.predicted_contamination_twr if r.case.group == "contamination"
             else r.predicted_gain_twr) for r in rows
            if r.ok and r.case.group in ("contamination", "gain")]
    dev = max((max(abs(t - p) for t in r.true_twr.values()) for r, p in syst), default=math.nan)
    both = [r for r in rows if r.case.group == "contamination"
            and r.case.c_plus == -r.case.c_minus and r.case.split_Hz == 20.0]
    gains = [r for r in rows if r.case.group == "gain"]
    lines += [
        "Where TWR 0.02 at u = +-1 stops being reachable (the first swept value at which some "
        "case misses it, true TWR): "
        f"noise_m {threshold(rows, 'noise', lambda r: r.case.noise_m, '{:.0e}'.format)}"
        " m; contamination [c, -c]: c = "
        f"{threshold(both, 'contamination', lambda r: r.case.c_minus, _pct)}; sensor gains: "
        f"beta = {threshold(gains, 'gain', lambda r: r.predicted_gain_twr, '{:.4f}'.format)}. "
        f"Wanted-wave amplitude at u = +-1: {1e6 * amp:.2f} um (true, mean over the noise "
        "cases). The first-order predictions of the contamination and gain biases match the "
        f"true TWR at u = +-1 to within {_f(dev)} in every row of those two tables (the "
        "default noise 2e-8 m alone leaves about 0.0015).",
    ]
    return "\n".join(lines)


def write_doc(body: str) -> None:
    """Replace the study block of docs/calibration.md (kept between its markers)."""
    text = DOC.read_text() if DOC.exists() else "# Calibration\n"
    block = f"<!-- begin study -->\n{body.rstrip()}\n<!-- end study -->"
    pattern = re.compile(r"<!-- begin study -->.*?<!-- end study -->", re.S)
    text = pattern.sub(lambda _: block, text) if pattern.search(text) else (
        text.rstrip() + "\n\n" + block + "\n")
    DOC.write_text(text)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="a few cases only (about "
                    "1 minute; prints, never writes docs/)")
    ap.add_argument("--no-write", action="store_true", help="print, do not touch docs/")
    ap.add_argument("--json", type=Path, help="write every row to this JSON file")
    args = ap.parse_args(argv)
    w0 = time.perf_counter()
    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="calstudy-") as tmp:
        out = Path(tmp)
        res = measure_resonance(out)
        print(f"resonance: {res['operating_hz']:.2f} Hz, settle {1e3 * res['settle_s']:.1f} ms "
              f"({res['wall_s']:.1f} s)", flush=True)
        for case in cases(args.quick):
            row = run_case(case, res, out)
            rows.append(row)
            print(f"{case}: true {row.true_twr} max err {_f(row.true_max_error)}; sensor "
                  f"{row.sensor_twr}; captures {row.measurements}; {row.wall_s:.1f} s "
                  f"{row.error}", flush=True)
    wall = time.perf_counter() - w0
    command = ".venv/bin/python benchmarks/calibration_study.py" + (" --quick" if args.quick
                                                                    else "")
    body = report(rows, res, wall, command)
    print(body)
    if args.json:
        args.json.write_text(json.dumps([{**r.case.__dict__, **{k: v for k, v in r.__dict__.items()
                                                                  if k != "case"}}
                                         for r in rows], indent=1, default=str))
    if not (args.no_write or args.quick):
        write_doc(body)
        ok = [r for r in rows if r.ok]
        write_section("calibration", "\n".join([
            "## Calibration on the emulator", "",
            f"Command: `{command}` (full tables in docs/calibration.md).", "",
            f"{len(rows)} calibrations in {wall:.0f} s wall, "
            f"{np.median([r.wall_s for r in rows]):.1f} s median each (calibration, "
            f"{VERIFY_POINTS}-point verification sweeps before and after, {U_TRUTH.size} "
            "truth points). Captures of search + line per calibration: "
            f"{min(r.measurements for r in ok)}-{max(r.measurements for r in ok)} "
            f"(median {np.median([r.measurements for r in ok]):.0f}); the target is at most 40.",
        ]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
