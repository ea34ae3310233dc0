"""The vectorised wave map (`labctl map`) against the same quantities point by point.

Run: .venv/bin/python benchmarks/wavemap_bench.py   (writes its section of docs/benchmarks.md)

The map at the CLI's default resolution (181 x 181 phase pairs) through
``labctl.core.wavemap.compute_map``, and a sample of its points through the T-matrix path
of ``labctl.core.waves`` (the independent model its tests compare against), one by one; the
per-point cost is scaled to the whole grid. Interleaved, median of 5.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).parent))
from _report import write_section  # noqa: E402

from labctl.core import wavemap as M  # noqa: E402
from labctl.core import waves as W  # noqa: E402

RES, SAMPLE, REPEATS = 181, 400, 5


def per_point(phis: np.ndarray) -> None:
    for p2, p3 in phis:
        C, S = W.modal_response([0.0, float(p2), float(p3)], 11)
        W.WaveState.from_modal(C, S)


def main() -> None:
    rng = np.random.default_rng(0)
    phis = rng.uniform(0, 2 * np.pi, (SAMPLE, 2))
    vec, pts = [], []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        M.compute_map(11, resolution=RES)
        vec.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        per_point(phis)
        pts.append((time.perf_counter() - t0) * RES * RES / SAMPLE)
    v, p = statistics.median(vec), statistics.median(pts)
    body = (f"## Wave map\n\nCommand: `.venv/bin/python benchmarks/wavemap_bench.py` (median of "
            f"{REPEATS} interleaved runs).\n\n"
            "| case | time |\n|---|---|\n"
            f"| `compute_map(11, resolution={RES})` (vectorised) | {v * 1e3:.0f} ms |\n"
            f"| the same {RES}x{RES} points one by one (`waves`, from {SAMPLE} sampled) "
            f"| {p * 1e3:.0f} ms |\n"
            f"| ratio | {p / v:.0f}x |\n\n"
            "It was a unit test's wall-clock bound (< 0.3 s) before; the test now checks only "
            "what the map computes.\n")
    write_section("wavemap", body)
    print(body)


if __name__ == "__main__":
    main()
