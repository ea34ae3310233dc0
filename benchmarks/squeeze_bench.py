"""Squeeze-film solver benchmark: writes the "squeeze-film-solver" section of docs/benchmarks.md.

Run: ``.venv/bin/python benchmarks/squeeze_bench.py`` (about 2 minutes on 2 cores).
Everything compared is measured side by side in this one run.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests"), str(ROOT / "benchmarks")]

from _report import write_section  # noqa: E402

from sim.squeeze import _discrete, _setup, period_map, solve  # noqa: E402

REF = dict(r_in=0.05, r_out=0.075, h0=20e-6, af=2e-6, ab=0.0, k=11, freq=28000.0)


def _per_period(prob, kernel: str, periods: int) -> float:
    q = np.ones(prob.shape)
    t = time.perf_counter()
    period_map(prob, q, periods, -1.0, 6, kernel=kernel)  # fixed 6 corrections per step
    return (time.perf_counter() - t) / periods


def main() -> None:
    lines = []
    # 1. reference case, default grid
    walls = []
    for _ in range(3):
        r = solve(**REF)
        walls.append(r.wall_s)
    r_noerr = solve(**REF, error_estimate=False)
    fine = solve(**REF, nr=64, nth=64, nsteps=128, error_estimate=False, tol=1e-10)
    g = r.grid
    pts = (g["nr"] - 1) * g["nth"]
    per_step = r_noerr.wall_s / (r_noerr.periods * g["nsteps"]) / pts * 1e9
    per_corr = r_noerr.wall_s / r_noerr.iterations / pts * 1e9
    lines += [
        "Reference case: k = 11, 28 kHz, h0 = 20 um, A_f = 2 um, A_b = 0, r = 50-75 mm, air; "
        f"default grid nr x nth x nsteps = {g['nr']} x {g['nth']} x {g['nsteps']} "
        f"(sigma = {r.sigma:.0f}).", "",
        "| quantity | value |", "|---|---|",
        f"| wall time to periodic steady state (C, Anderson, no error estimate) | "
        f"{r_noerr.wall_s * 1e3:.0f} ms ({r_noerr.periods} periods) |",
        f"| wall time with the Richardson error estimate (default `solve`) | "
        f"{min(walls) * 1e3:.0f} ms (best of 3) |",
        f"| lift / torque | {r.lift_N:.4f} N / {r.torque_Nm:.4e} N m |",
        f"| vs grid 64 x 64 x 128 | lift {r.lift_N / fine.lift_N - 1:+.2%}, torque "
        f"{r.torque_Nm / fine.torque_Nm - 1:+.2%} (estimate {r.error_estimate:.2%}) |",
        f"| ns per grid point per time step | {per_step:.0f} |",
        f"| ns per grid point per Newton/ADI correction | {per_corr:.0f} |", ""]
    # 2. C vs NumPy, same scheme and grid, fixed corrections
    s = _setup(REF["r_in"], REF["r_out"], REF["h0"], REF["af"], REF["ab"], REF["k"],
               REF["freq"], 1.81e-5, 101325.0, None)
    prob = _discrete(s, g["nr"], g["nth"], g["nsteps"])
    t_c = _per_period(prob, "c", 20)
    t_np = _per_period(prob, "numpy", 2)
    lines += ["| kernel (one period, 6 corrections per step) | ms | ratio |", "|---|---|---|",
              f"| C `sim._squeeze` | {t_c * 1e3:.2f} | 1 |",
              f"| NumPy `sim.squeeze_ref` (vectorised across lines) | {t_np * 1e3:.1f} | "
              f"{t_np / t_c:.0f}x |", "",
              "The NumPy spec vectorises each tridiagonal sweep across the other direction, but "
              "the sweeps themselves are sequential Python loops (nr or nth short array "
              "operations per sweep), so its cost is dominated by interpreter overhead.", ""]
    # 3. accelerated vs plain period-after-period
    plain = solve(**REF, error_estimate=False, accel="none", max_periods=5000)
    lines += ["| periodic steady state (tol 1e-9 on Delta Q per period) | periods | wall |",
              "|---|---|---|",
              f"| Anderson(8) on the period map | {r_noerr.periods} | "
              f"{r_noerr.wall_s * 1e3:.0f} ms |",
              f"| plain integration period after period | {plain.periods} | "
              f"{plain.wall_s * 1e3:.0f} ms |", ""]
    # 4. method of lines (scipy BDF) on the same small uniform grid
    from test_squeeze_mol import mol_forces

    small = dict(r_in=0.05, r_out=0.075, h0=60e-6, af=12e-6, ab=3.6e-6, k=11, freq=28000.0)
    t = time.perf_counter()
    mol = mol_forces(**small, nr=16, nth=16, periods=12)
    t_mol = time.perf_counter() - t
    ours = solve(**small, nr=16, nth=16, nsteps=128, edge_fraction=0.0, error_estimate=False,
                 tol=1e-10)
    lines += ["Method of lines (finite differences + scipy `solve_ivp` BDF, sparse Jacobian, "
              "12 periods from ambient) against this solver on the same 16 x 16 uniform grid, "
              "h0 = 60 um (sigma = 589), A_f = 12 um, A_b = 3.6 um:", "",
              "| method | wall | lift | torque |", "|---|---|---|---|",
              f"| MOL / BDF | {t_mol:.2f} s | {mol['lift_N']:.4f} N | {mol['torque_Nm']:.4e} |",
              f"| this solver (nsteps 128) | {ours.wall_s * 1e3:.0f} ms | {ours.lift_N:.4f} N |"
              f" {ours.torque_Nm:.4e} |",
              f"| ratio | {t_mol / ours.wall_s:.0f}x | "
              f"{mol['lift_N'] / ours.lift_N - 1:+.2%} | "
              f"{mol['torque_Nm'] / ours.torque_Nm - 1:+.2%} |", ""]
    # 5. Fig. 4 curve, 21 points (11 solved, mirrored), 2 worker processes
    from labctl.commands.sim import _map_points, swr_amplitudes

    jobs = []
    for v in np.linspace(0, 1, 11):
        a_f, a_b = swr_amplitudes(float(v), 2e-6, False)
        jobs.append({**REF, "af": a_f, "ab": a_b})
    t = time.perf_counter()
    _map_points(jobs, 2, "fig4")
    t_curve = time.perf_counter() - t
    lines += [f"Fig. 4 curve (21 points of SWR^-1, 11 solved by symmetry, 2 processes, with "
              f"error estimates): {t_curve:.2f} s.", ""]
    # 6. cost against grid size
    lines += ["| grid nr x nth | ms per period | ns per point per correction |", "|---|---|---|"]
    for nr, nth in ((32, 24), (64, 24), (128, 24), (32, 48), (64, 48), (128, 96)):
        p = _discrete(s, nr, nth, 48)
        tp = _per_period(p, "c", 5)
        lines.append(f"| {nr} x {nth} | {tp * 1e3:.2f} | "
                     f"{tp / ((nr - 1) * nth * 48 * 6) * 1e9:.1f} |")
    write_section("squeeze-film-solver", "## Squeeze-film solver\n\n"
                  "Script: `benchmarks/squeeze_bench.py`.\n\n" + "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
