"""kill -9 of the host during each long operation, against an emulator served apart from it:
the outputs are off within the watchdog time + 0.25 s (emulator truth). One case per
operation; the 20-per-operation campaign, also on a firmware without capability
op_watchdog (whose operations the host cuts to 1 s: tests/test_watchdog_ops.py), is
benchmarks/kill_bench.py (docs/benchmarks.md).

Before capability ``op_watchdog`` the device held its watchdog while an operation ran, so
the outputs stayed on until the 60 s operation ended: every case here failed.
"""

from __future__ import annotations

import pytest

from .helpers.killcase import OPS, one_kill

MARGIN_S = 0.25


@pytest.mark.parametrize("op", OPS)
def test_kill_9_during_an_operation_switches_the_outputs_off(tmp_path, op: str) -> None:
    dt, watchdog = one_kill(op, tmp_path, watchdog_s=0.3, into_op_s=0.2)
    assert dt <= watchdog + MARGIN_S, f"{op}: outputs still on {dt:.3f} s after the kill"
