"""Every mutant `mutmut results` reports as not killed is listed in docs/testing.md.

Run by ``make mutate`` after the run (not collected by pytest: the name has no ``test_``
prefix). The listing's items read ``- `module.x_function` 3, 5, 17: reason``, one function
per item; the check fails on a surviving mutant the listing does not name (unexplained) and
on a listed one that no longer survives (a stale reason), so the list stays the run's.

    .venv/bin/python tests/mutants_listed.py [--results FILE]

``--results`` reads a saved ``mutmut results`` output instead of running it.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "testing.md"
SECTION = "### Surviving mutants"
#: statuses that are not a detection (timeouts and crashes are: the test process noticed)
NOT_KILLED = {"survived", "no tests", "suspicious", "skipped"}
ITEM = re.compile(r"^\s*-\s+`((?:labctl|procedures)\.[^`\s]+)`\s+(\d+(?:\s*,\s*\d+)*)")


def listed(text: str) -> set[str]:
    """The mutant names the listing section names (up to the next section of its level)."""
    start = text.index(SECTION)
    end = text.find("\n### ", start + len(SECTION))
    items: list[str] = []
    for line in text[start:end if end > 0 else None].splitlines():
        if line.startswith("- "):
            items.append(line)
        elif line.startswith("  ") and items:      # an item's continuation line
            items[-1] += " " + line.strip()
    names: set[str] = set()
    for item in items:
        m = ITEM.match(item)
        if m:
            names.update(f"{m.group(1)}__mutmut_{int(n)}" for n in m.group(2).split(","))
    return names


def by_status(results: str, statuses: set[str]) -> set[str]:
    out: set[str] = set()
    for line in results.splitlines():
        name, sep, status = line.strip().rpartition(": ")
        if sep and status.strip() in statuses:
            out.add(name)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--results", type=Path, help="a saved `mutmut results` output")
    args = ap.parse_args(argv)
    if args.results is not None:
        results = args.results.read_text()
    else:
        mutmut = Path(sys.executable).parent / "mutmut"
        results = subprocess.run([str(mutmut), "results"], cwd=ROOT, check=True,
                                 capture_output=True, text=True).stdout
    unchecked = by_status(results, {"not checked"})
    if unchecked:
        print(f"{len(unchecked)} mutants not checked: the run is incomplete (mutmut run)")
        return 1
    alive, doc = by_status(results, NOT_KILLED), listed(DOC.read_text())
    missing, stale = sorted(alive - doc), sorted(doc - alive)
    for name in missing:
        print(f"not listed in docs/testing.md: {name}")
    for name in stale:
        print(f"listed in docs/testing.md but not surviving: {name}")
    print(f"{len(alive)} not killed, {len(doc)} listed: "
          + ("ok" if not missing and not stale else
             f"{len(missing)} unlisted, {len(stale)} stale"))
    return 1 if missing or stale else 0


if __name__ == "__main__":
    sys.exit(main())
