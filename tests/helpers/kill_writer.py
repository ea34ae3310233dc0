"""A run writer for the kill tests: creates a run, appends points, prints a line per point.

Usage: python kill_writer.py OUT_DIR [--points N] [--delay S] [--mixed] [--hold]

Line protocol on stdout (flushed): ``path <run file>`` once the run exists, then ``point <i>``
after point i (0-based) is appended and flushed to the file, then ``done`` if not killed.
Point i holds u = i, twr = i / 2, A_f = i + 1j i, vec = (i, i + 1, i + 2).
``--mixed`` also writes an NXdata group and updates the results every 7 points (metadata
churn, to kill the writer in the middle of those too). ``--hold`` waits for a line on stdin
after creating the run (to test reading a live run).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from labctl.core.store.writer import RunStore


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--delay", type=float, default=0.0)
    ap.add_argument("--mixed", action="store_true")
    ap.add_argument("--hold", action="store_true")
    args = ap.parse_args()
    run = RunStore(args.out).create("killtest", params={"delay": args.delay}, seed=7,
                                    command_line=sys.argv)
    with run:
        s = run.stream("captures", {"u": "1", "twr": "1", "A_f": "m", "vec": "V"},
                       signal="twr", axes=["u"])
        print("path", run.path, flush=True)
        if args.hold:
            sys.stdin.readline()
        for i in range(args.points):
            s.append(u=float(i), twr=i / 2, A_f=complex(i, i), vec=np.arange(3.0) + i)
            print("point", i, flush=True)
            if args.mixed and i % 7 == 3:
                run.write_nxdata(f"snap{i}", signal=("x", np.full(50, float(i)), "1"),
                                 axes=[("t", np.arange(50.0), "s")])
                run.set_results({"last": i, "values": list(range(i % 13))}, key=["last"])
            if args.delay:
                time.sleep(args.delay)
    print("done", flush=True)


if __name__ == "__main__":
    main()
