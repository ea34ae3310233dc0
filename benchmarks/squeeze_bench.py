"""Squeeze-film solver benchmark: writes the "squeeze-film-solver" section of docs/benchmarks.md.

Run: ``.venv/bin/python benchmarks/squeeze_bench.py [--old-kernel PATH]`` (about 5 minutes on
2 cores). Everything compared is measured side by side in this one run, the old and the new
path alternating, median of 3.

The previous solver is ``solve(..., accel="anderson")`` (plain Anderson on exact periods, no
warm start) on the previous C kernel: give ``--old-kernel`` the ``_squeeze*.so`` built from an
earlier commit (e.g. ``git worktree add /tmp/old d9ae05b && make -C /tmp/old venv``, then
``/tmp/old/sim/_squeeze.cpython-311-x86_64-linux-gnu.so``); without it the previous driver runs
on today's kernel (that isolates the driver's share of the gain).

``--old-tree OLD`` (a checkout of the previous commit with its own ``make venv``) measures
``labctl sim table`` of both checkouts side by side through the CLI (wall and CPU time, median
of 3, alternating); ``--table-only --old-tree OLD`` runs only that (~5 minutes) and replaces just
its paragraph of the section.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import sys
import time
from pathlib import Path
from types import ModuleType

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests"), str(ROOT / "benchmarks")]

from _report import write_section  # noqa: E402

import sim  # noqa: E402
from sim.squeeze import _discrete, _setup, period_map, solve  # noqa: E402

REF = dict(r_in=0.05, r_out=0.075, h0=20e-6, af=2e-6, ab=0.0, k=11, freq=28000.0)
MIXED = {**REF, "h0": 50e-6, "af": 6e-6, "ab": 2e-6}
KERNELS: dict[str, ModuleType] = {}


def _load_kernel(path: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location("_squeeze", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _use(which: str) -> None:
    """Switch sim._squeeze to the "old" or "new" kernel (forked workers inherit it)."""
    sys.modules["sim._squeeze"] = KERNELS[which]
    sim._squeeze = KERNELS[which]  # type: ignore[attr-defined]


def _side_by_side(old, new, reps: int = 3) -> tuple[list, list]:
    """Run ``old()`` and ``new()`` alternately ``reps`` times (old on the old kernel)."""
    a, b = [], []
    for _ in range(reps):
        _use("old")
        a.append(old())
        _use("new")
        b.append(new())
    return a, b


def _median_wall(results) -> float:
    return statistics.median(r.wall_s for r in results)


def _solver_rows(name: str, case: dict, fine) -> list[str]:
    """Old vs new solve at one case: with and without the error estimate, accuracy."""
    rows = []
    for est in (True, False):
        old, new = _side_by_side(lambda e=est: solve(**case, accel="anderson", error_estimate=e),
                                 lambda e=est: solve(**case, error_estimate=e))
        to, tn = _median_wall(old), _median_wall(new)
        o, n = old[-1], new[-1]
        label = "default `solve` (with the error estimate)" if est else "no error estimate"
        rows.append(
            f"| {name}, {label} | {to * 1e3:.0f} ms ({o.periods} periods) | "
            f"{tn * 1e3:.0f} ms ({n.periods} periods) | **{to / tn:.1f}x** | "
            f"{o.lift_N / fine.lift_N - 1:+.2%} / {o.torque_Nm / fine.torque_Nm - 1:+.2%} | "
            f"{n.lift_N / fine.lift_N - 1:+.2%} / {n.torque_Nm / fine.torque_Nm - 1:+.2%} | "
            f"{abs(n.lift_N / o.lift_N - 1):.1e} / {abs(n.torque_Nm / o.torque_Nm - 1):.1e} |")
    return rows


def _per_period(prob, kernel: str, periods: int) -> float:
    q = np.ones(prob.shape)
    t = time.perf_counter()
    period_map(prob, q, periods, -1.0, 6, kernel=kernel)  # fixed 6 corrections per step
    return (time.perf_counter() - t) / periods


def _mol_to_one_percent(case: dict, ref_lift: float, ref_torque: float, nth: int,
                        chunk: int, max_periods: int) -> dict:
    """Method of lines on the solver's clustered radial grid, from ambient, chunk by chunk.

    Stops at the first period whose averaged lift and torque are both within 1 % of the
    grid-converged reference (an oracle no real run has: generous to the MOL). The wall time
    counts the finished chunks and the used fraction of the last one (one BDF restart per
    chunk of 25 periods costs ~1 %). Returns the wall time, the periods used and the
    right-hand-side evaluations per period of the last chunk.
    """
    from test_squeeze_mol import mol_forces

    from sim.squeeze import radial_grid

    sigma = 12 * 1.81e-5 * 2 * np.pi * case["freq"] * case["r_out"]**2 / (101325.0
                                                                          * case["h0"]**2)
    rho = radial_grid(case["r_in"] / case["r_out"], 32, sigma)
    state, done, wall = None, 0, 0.0
    while done < max_periods:
        t = time.perf_counter()
        m = mol_forces(**case, nth=nth, periods=chunk, rtol=1e-6, rho=rho, all_periods=True,
                       y0=state, samples=32)
        dt = time.perf_counter() - t
        state = m["state"]
        el = m["lift_per_period"] / ref_lift - 1
        et = m["torque_per_period"] / ref_torque - 1
        ok = np.nonzero((np.abs(el) <= 0.01) & (np.abs(et) <= 0.01))[0]
        if ok.size:
            i = int(ok[0])
            return {"wall": wall + dt * (i + 1) / chunk, "periods": done + i + 1,
                    "lift_err": float(el[i]), "torque_err": float(et[i]), "reached": True,
                    "nfev_per_period": m["nfev"] / chunk}
        wall += dt
        done += chunk
    return {"wall": wall, "periods": done, "lift_err": float(el[-1]),
            "torque_err": float(et[-1]), "reached": False, "nfev_per_period": m["nfev"] / chunk}


def _mol_section(r_default, fine) -> list[str]:
    """MOL / BDF against this solver at equal accuracy (both within 1 % of a fine grid)."""
    rows = []
    cases = [(REF, fine, 25, 200)]
    for h0 in (10e-6, 5e-6):
        case = {**REF, "h0": h0}
        ref = solve(**case, nr=64, nth=48, nsteps=96, error_estimate=False, tol=1e-10)
        cases.append((case, ref, 25, 1500))
    for case, ref, chunk, max_periods in cases:
        ours = min((solve(**case, error_estimate=False) for _ in range(3)),
                   key=lambda r: r.wall_s)
        loose = min((solve(**case, error_estimate=False, tol=1e-5) for _ in range(3)),
                    key=lambda r: r.wall_s)
        mol = _mol_to_one_percent(case, ref.lift_N, ref.torque_Nm, 24, chunk, max_periods)
        rows.append((case, ref, ours, loose, mol))
    out = ["Method of lines (independent code, tests/test_squeeze_mol.py: P-form finite "
           "volumes on the **same edge-clustered 32-interval radial grid** and 24 theta nodes "
           "per wavelength, scipy `solve_ivp` BDF with the sparse Jacobian pattern, rtol 1e-6, "
           "integrated period after period from ambient) against this solver at **equal "
           "accuracy**: both within 1 % on lift and torque of a grid-converged solve (64 x 64 "
           "x 128 at 20 um, 64 x 48 x 96 below). The MOL is stopped at the first period "
           "inside 1 % of that reference (an oracle a real run would not have: generous to "
           "the MOL); A_f = 2 um, A_b = 0.", "",
           "| h0 | sigma | MOL periods | MOL wall | this solver (tol 1e-9, default) | ratio "
           "| this solver, tol 1e-5 (still < 1 %) | ratio |",
           "|---|---|---|---|---|---|---|---|"]
    for case, ref, ours, loose, mol in rows:
        reached = "" if mol["reached"] else " (not reached)"
        out.append(
            f"| {case['h0'] * 1e6:.0f} um | {ours.sigma:.3g} | {mol['periods']}{reached} | "
            f"{mol['wall']:.2f} s | {ours.wall_s * 1e3:.0f} ms ({ours.periods} periods; lift "
            f"{ours.lift_N / ref.lift_N - 1:+.2%}, torque "
            f"{ours.torque_Nm / ref.torque_Nm - 1:+.2%}) | **{mol['wall'] / ours.wall_s:.0f}x** | "
            f"{loose.wall_s * 1e3:.0f} ms "
            f"({loose.periods} periods; {loose.lift_N / ref.lift_N - 1:+.2%}, "
            f"{loose.torque_Nm / ref.torque_Nm - 1:+.2%}) | {mol['wall'] / loose.wall_s:.0f}x |")
    ref_row = rows[0]
    per_period_mol = ref_row[4]["wall"] / ref_row[4]["periods"]
    per_period_ours = ref_row[2].wall_s / ref_row[2].periods
    out += ["",
            ("Why the ratio is below the 100x target at the reference case"
             if ref_row[4]["wall"] / ref_row[2].wall_s < 100 else
             "Where the ratio comes from at the reference case")
            + ": the MOL is not slow per period. BDF takes large adaptive steps on the smooth "
            "periodic solution ("
            f"{ref_row[4]['nfev_per_period']:.0f} right-hand sides per period) and its sparse LU "
            f"(SuperLU, compiled) on 744 unknowns is "
            f"cheap: {per_period_mol * 1e3:.0f} ms per period against "
            f"{per_period_ours * 1e3:.1f} ms for the C kernel "
            f"({per_period_mol / per_period_ours:.0f}x). The rest of the gain is periods: "
            f"{ref_row[4]['periods']} periods of plain integration to reach 1 % against "
            f"{ref_row[2].periods} accelerated ones. At sigma ~5e3 the slowest mode "
            "(the mean pressure diffusing in from the open edges) still decays by ~10 % per "
            "period, so period-after-period integration is not yet hopeless. It becomes so as "
            "the gap shrinks: the decay time grows ~ sigma (MOL periods to 1 %: "
            + ", ".join(str(r[4]["periods"]) for r in rows) + " for sigma "
            + ", ".join(f"{r[2].sigma:.2g}" for r in rows) + ") while the accelerated "
            "periods do not (slow-mode preconditioner: "
            + ", ".join(str(r[2].periods) for r in rows) + "), so the ratio passes 100x at "
            "the small gaps of the bench's range, as the table shows. (Both run on the same "
            "clustered grid, so the grid's own advantage over a uniform one is not counted in "
            "the ratio.)", ""]
    return out


def _fig4(accel: str) -> float:
    from labctl.cli.commands.sim import _map_points, swr_amplitudes

    jobs = []
    for v in np.linspace(0, 1, 11):
        a_f, a_b = swr_amplitudes(float(v), 2e-6, False)
        jobs.append({**REF, "af": a_f, "ab": a_b, "accel": accel})
    t = time.perf_counter()
    _map_points(jobs, 2, "fig4")
    return time.perf_counter() - t


def _table_in_process() -> list[str]:
    """The default table in this process (2 local workers), against the shipped table."""
    from sim import table as ft

    shipped = ft.default_table()
    t = time.perf_counter()
    data = ft.compute_table(ft.TableSpec(), workers=2)
    t_table = time.perf_counter() - t
    d_lift = float(np.max(np.abs(data.lift / shipped.lift - 1)))
    d_torque = float(np.max(np.abs(data.torque / shipped.torque - 1)))
    return [f"`sim table` default (720 solves, 32 x 32 x 64 with error estimates, 2 "
            f"processes, chains of neighbours with warm starts): {t_table:.1f} s (the shipped "
            f"table, made by the previous solver, recorded "
            f"{float(shipped.attrs['wall_total_s']):.0f} s). Against the shipped table: lift "
            f"within {d_lift:.1e}, torque within {d_torque:.1e} (relative, max over the 720 "
            "nodes; the largest, at 5 um and the smallest closure, is the previous solver's: "
            "docs/simulator.md).", ""]


def _run_table_cli(tree: Path, out: Path) -> tuple[float, float, dict]:
    """``labctl sim table`` (default grid, 2 workers) of the checkout ``tree``: (wall s, CPU s
    of the command and its worker processes, the --json summary)."""
    import json
    import resource
    import subprocess

    out.mkdir(parents=True, exist_ok=True)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    proc = subprocess.run([str(tree / ".venv" / "bin" / "labctl"), "sim", "table", "--workers",
                           "2", "--out", str(out), "-o", "table.h5", "--json"],
                          capture_output=True, text=True, check=True, cwd=str(tree))
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, json.loads(proc.stdout)


def _table_side_by_side(old_tree: Path, reps: int = 3) -> list[str]:
    """The default table by the previous checkout and by this one, alternating, median of 3,
    and the two tables' largest relative differences."""
    import tempfile

    from sim import table as ft

    walls: dict[str, list[float]] = {"old": [], "new": []}
    cpus: dict[str, list[float]] = {"old": [], "new": []}
    loads = []
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(reps):
            for which, tree in (("old", old_tree), ("new", ROOT)):
                loads.append(os.getloadavg()[0])
                wall, cpu, _ = _run_table_cli(tree, Path(tmp) / f"{which}{rep}")
                walls[which].append(wall)
                cpus[which].append(cpu)
        old = ft.FilmTable.load(Path(tmp) / "old0" / "table.h5")
        new = ft.FilmTable.load(Path(tmp) / f"new{reps - 1}" / "table.h5")
        shipped = ft.default_table()
        d_lift = float(np.max(np.abs(new.lift / old.lift - 1)))
        d_torque = float(np.max(np.abs(new.torque / old.torque - 1)))
        s_lift = float(np.max(np.abs(new.lift / shipped.lift - 1)))
        s_torque = float(np.max(np.abs(new.torque / shipped.torque - 1)))
        err = max(float(np.max(new.error_lift)), float(np.max(new.error_torque)))
    wo, wn = statistics.median(walls["old"]), statistics.median(walls["new"])
    co, cn = statistics.median(cpus["old"]), statistics.median(cpus["new"])
    n = old.lift.size
    return [
        f"`sim table` default ({n} solves, 32 x 32 x 64 with error estimates, `labctl sim "
        f"table --workers 2`, whole command): previous checkout (`--old-tree`) against this "
        f"one, alternating, median of {reps}: wall **{wo:.1f} s -> {wn:.1f} s** "
        f"({wo / wn:.2f}x); CPU of the command and its two workers {co:.1f} s -> {cn:.1f} s, "
        f"i.e. **{co / n * 1e3:.0f} -> {cn / n * 1e3:.0f} ms per solve** ({co / cn:.2f}x; "
        f"CPU time is the less noisy figure on a shared machine). 1-min load average before "
        f"each run: {', '.join(f'{x:.1f}' for x in loads)} (2 cores: above 2 the wall times "
        "include waiting for other jobs). New table against the previous code's: lift within "
        f"{d_lift:.1e}, torque within {d_torque:.1e} (relative, max over the nodes); against "
        f"the shipped table: {s_lift:.1e} / {s_torque:.1e}; largest solver error estimate "
        f"{err:.2%}.", ""]


def _splice_table_paragraph(lines: list[str]) -> None:
    """Replace only the ``sim table`` paragraph of the existing squeeze-film section."""
    from _report import DOC

    text = DOC.read_text()
    begin = text.index("<!-- begin squeeze-film-solver -->")
    end = text.index("<!-- end squeeze-film-solver -->")
    section = text[begin:end]
    start = section.index("`sim table` default")
    stop = section.index("\n\n", start)
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    para = (lines[0] + f" (measured {stamp} with `benchmarks/squeeze_bench.py --table-only "
            "--old-tree OLD`; the rest of this section is from the full run named above)")
    DOC.write_text(text[:begin] + section[:start] + para + section[stop:] + text[end:])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--old-kernel", help="_squeeze*.so of the previous solver")
    parser.add_argument("--no-mol", action="store_true", help="skip the method-of-lines rows")
    parser.add_argument("--old-tree", type=Path,
                        help="checkout of the previous commit with its .venv (made by `make "
                             "venv`): the table is then measured side by side through its CLI")
    parser.add_argument("--table-only", action="store_true",
                        help="only the side-by-side table run (needs --old-tree); replaces "
                             "just that paragraph of the section")
    args = parser.parse_args()
    if args.table_only:
        if args.old_tree is None:
            parser.error("--table-only needs --old-tree")
        lines = _table_side_by_side(args.old_tree)
        _splice_table_paragraph(lines)
        print("\n".join(lines))
        return
    from sim import _squeeze

    KERNELS["new"] = _squeeze
    KERNELS["old"] = _load_kernel(args.old_kernel) if args.old_kernel else _squeeze
    old_desc = ("the kernel of the previous commit (`--old-kernel`)" if args.old_kernel
                else "today's kernel")
    load0 = os.getloadavg()
    solve(**REF)  # imports, caches
    lines = [f"Load average when the run started: {load0[0]:.1f} (1 min), {load0[1]:.1f} (5 min) "
             "on 2 cores: other jobs slow both columns alike, compare the ratios.", ""]
    # 0. old vs new at the two cases, against grid-converged values
    fine_ref = solve(**REF, nr=64, nth=64, nsteps=128, error_estimate=False, tol=1e-10)
    fine_mix = solve(**MIXED, nr=64, nth=64, nsteps=128, error_estimate=False, tol=1e-10)
    lines += [
        "### New periodic-steady-state solver against the previous one", "",
        f"Previous: `accel=\"anderson\"` (Anderson(8) on exact periods from ambient) on "
        f"{old_desc}; new: the default (slow-mode preconditioned Anderson, inexact early "
        "periods, trajectory predictor, coarse-grid start). Same grid (32 x 24 x 48), same "
        "discrete scheme, tol 1e-9; errors against 64 x 64 x 128 (tol 1e-10). Median of 3, "
        "alternating.", "",
        "| case | previous | new | speed-up | previous: lift / torque error | new: lift / "
        "torque error | new vs previous |", "|---|---|---|---|---|---|---|"]
    lines += _solver_rows("20 um, A_f 2 um", REF, fine_ref)
    lines += _solver_rows("50 um, A_f 6 um, A_b 2 um", MIXED, fine_mix)
    for name, case in (("5 um, A_f 1 um", {**REF, "h0": 5e-6, "af": 1e-6}),
                       ("200 um, A_f 60, A_b 30 um", {**REF, "h0": 200e-6, "af": 60e-6,
                                                       "ab": 30e-6})):
        fine = solve(**case, nr=64, nth=48, nsteps=96, error_estimate=False, tol=1e-10)
        lines += _solver_rows(name, case, fine)[:1]
    # Fig. 4
    t_old, t_new = _side_by_side(lambda: _fig4("anderson"), lambda: _fig4("precond"))
    lines += ["", f"Fig. 4 curve (21 points of SWR^-1, 11 solved by symmetry, 2 processes, "
              f"with error estimates, `_map_points` as `labctl sim torque-curve`): previous "
              f"{statistics.median(t_old):.2f} s, new {statistics.median(t_new):.2f} s "
              f"({statistics.median(t_old) / statistics.median(t_new):.1f}x).", ""]
    # the film table
    if args.old_tree is not None:
        lines += _table_side_by_side(args.old_tree)
    else:
        lines += _table_in_process()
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
        f"| wall time to periodic steady state (C, default driver, no error estimate) | "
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
    anderson = solve(**REF, error_estimate=False, accel="anderson")
    lines += ["| periodic steady state (tol 1e-9 on Delta Q per period) | periods | wall |",
              "|---|---|---|",
              f"| new default (preconditioned, from ambient without the coarse start) | "
              f"{r_noerr.periods} | {r_noerr.wall_s * 1e3:.0f} ms |",
              f"| Anderson(8) on the period map | {anderson.periods} | "
              f"{anderson.wall_s * 1e3:.0f} ms |",
              f"| plain integration period after period | {plain.periods} | "
              f"{plain.wall_s * 1e3:.0f} ms |", ""]
    # 4. method of lines (scipy BDF) at equal accuracy: the reference case and smaller gaps
    if not args.no_mol:
        lines += _mol_section(r_noerr, fine)
    # 6. cost against grid size
    lines += ["| grid nr x nth | ms per period | ns per point per correction |", "|---|---|---|"]
    for nr, nth in ((32, 24), (64, 24), (128, 24), (32, 48), (64, 48), (128, 96)):
        p = _discrete(s, nr, nth, 48)
        tp = _per_period(p, "c", 5)
        lines.append(f"| {nr} x {nth} | {tp * 1e3:.2f} | "
                     f"{tp / ((nr - 1) * nth * 48 * 6) * 1e9:.1f} |")
    load1 = os.getloadavg()
    lines += ["", f"Load average at the end: {load1[0]:.1f} (1 min)."]
    cmd = "benchmarks/squeeze_bench.py" + (" --old-kernel OLD.so" if args.old_kernel else "")
    write_section("squeeze-film-solver", "## Squeeze-film solver\n\n"
                  f"Command: `.venv/bin/python {cmd}` (see the script's docstring for OLD.so)."
                  "\n\n" + "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
