"""Re-plant the five bugs an audit once planted in a copy of the code (and a sixth, milder
form of the last, as the resonance search now runs), and check that the suite catches each
one (docs/testing.md, "Planted bugs").

Each bug is a one-place text substitution in a fresh copy of the source tree (the built C
extensions included); the tests named for it, all part of ``make test``, are run on that copy
and must fail. The unmodified copy is run first with the same tests, which must pass: a bug
is caught only if the tests pass without it. Not part of ``make test`` (it runs the named
tests six times over, ~3 min); ``make replant`` or::

    .venv/bin/python tests/replant.py [NAME ...]

Exit 0 when every bug is caught, 1 when one survives (it is named), 2 when a substitution no
longer applies (the code moved: update its text here).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COPY = ("labctl", "drivers", "procedures", "sim", "tests", "pyproject.toml", "setup.py")


@dataclass(frozen=True)
class Bug:
    name: str
    what: str
    path: str
    edits: tuple[tuple[str, str], ...]
    tests: tuple[str, ...]


BUGS = (
    Bug("tail-mean", "the steady-state error taken from the last sample, not the tail mean",
        "procedures/steptest.py",
        (("ss = float(step - np.mean(y[-n_tail:]))", "ss = float(step - y[-1])"),),
        ("tests/test_steptest.py",)),
    Bug("no-remap", "the calibration's remap of u skipped",
        "procedures/calibrate.py",
        (("v_of_u = remap(line_swr(infl, cline, vgrid), vgrid, u, params.k)",
          "v_of_u = u.copy()"),),
        ("tests/test_calibrate.py::test_ideal_ring_detuned_gains",)),
    Bug("loose-ends", "the end-TWR target loosened by 1.0",
        "procedures/calibrate.py",
        (("if not t <= params.target_twr_ends:", "if not t <= params.target_twr_ends + 1.0:"),),
        ("tests/test_mutants_calibrate.py",)),
    Bug("move-tolerance", "move's tolerance multiplied by 100",
        "procedures/move.py",
        (("<= tolerance_rad", "<= 100 * tolerance_rad"),),
        ("tests/test_move.py",)),
    Bug("no-settle", "the resonance sweep run without settling",
        "procedures/resonance.py",
        (("coarse, params.settle_s, say)", "coarse, 0.0, say)"),
         ("settle = min(max(params.fine_settle_tc * first.time_constant_s, 1e-3), "
          "MAX_FINE_SETTLE_S)", "settle = 0.0")),
        ("tests/test_resonance_bench.py",)),
    # the search settles ~2 ring time constants and fits each capture's relaxation: its
    # unsettled captures fitted as if settled is the milder form (modes 2.8 / 4.7 Hz off)
    Bug("as-settled", "the resonance search's unsettled captures fitted as settled",
        "procedures/resonance.py",
        (("fit = fit_doublet(freqs, y, windows, start=first)",
          "fit = fit_doublet(freqs, y, None, start=first)"),),
        ("tests/test_resonance_bench.py",)),
)


def fresh_copy(dest: Path) -> None:
    for name in COPY:
        src = ROOT / name
        if src.is_dir():
            shutil.copytree(src, dest / name,
                            ignore=shutil.ignore_patterns("__pycache__", ".hypothesis"))
        else:
            shutil.copy2(src, dest / name)


def plant(tree: Path, bug: Bug) -> None:
    path = tree / bug.path
    text = path.read_text()
    for old, new in bug.edits:
        if text.count(old) != 1:
            raise LookupError(f"{bug.path}: {old!r} occurs {text.count(old)} times, not once "
                              f"(the code moved: update bug {bug.name!r} in tests/replant.py)")
        text = text.replace(old, new)
    path.write_text(text)


def run_tests(tree: Path, tests: tuple[str, ...]) -> tuple[int, str, float]:
    env = {**os.environ, "PYTHONPATH": str(tree), "LABCTL_EMULATOR_IDLE": "frozen"}
    t0 = time.monotonic()
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "-o",
           "addopts=", "--tb=line", *tests]
    res = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, timeout=1800)
    lines = res.stdout.splitlines()
    # --tb=line: "path:line: Error: message", the assertion that caught the bug
    why = [ln for ln in lines if ln.startswith(("/", "tests/")) and ": " in ln]
    failed = [ln.split(" - ")[0] for ln in lines if ln.startswith("FAILED")]
    if failed:
        return res.returncode, failed[0] + (f"\n    {why[0][:300]}" if why else ""), \
            time.monotonic() - t0
    return res.returncode, lines[-1] if lines else res.stderr[-300:], time.monotonic() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("names", nargs="*", help="bugs to re-plant (default: all): "
                    + ", ".join(b.name for b in BUGS))
    args = ap.parse_args(argv)
    unknown = set(args.names) - {b.name for b in BUGS}
    if unknown:
        print(f"unknown bug(s) {sorted(unknown)}; known: {[b.name for b in BUGS]}",
              file=sys.stderr)
        return 2
    bugs = [b for b in BUGS if not args.names or b.name in args.names]
    survived = []
    with tempfile.TemporaryDirectory(prefix="labctl-replant-") as tmp:
        clean = Path(tmp) / "clean"
        fresh_copy(clean)
        tests = tuple(dict.fromkeys(t for b in bugs for t in b.tests))
        code, last, dt = run_tests(clean, tests)
        print(f"unmodified copy: {last} ({dt:.0f} s)", flush=True)
        if code != 0:
            print("the named tests fail without any bug planted: fix them first",
                  file=sys.stderr)
            return 1
        for bug in bugs:
            tree = Path(tmp) / bug.name
            fresh_copy(tree)
            try:
                plant(tree, bug)
            except LookupError as exc:
                print(exc, file=sys.stderr)
                return 2
            code, last, dt = run_tests(tree, bug.tests)
            caught = code == 1
            print(f"{bug.name:15s} {'caught  ' if caught else 'SURVIVED'} {bug.what}: {last} "
                  f"({dt:.0f} s)", flush=True)
            if not caught:
                survived.append(bug.name)
            shutil.rmtree(tree)
    if survived:
        print(f"survived: {', '.join(survived)}", file=sys.stderr)
        return 1
    print(f"all {len(bugs)} planted bugs caught")
    return 0


if __name__ == "__main__":
    sys.exit(main())
