"""kill -9 of the host during each long operation, against an emulator served apart from it:
the outputs are off within the watchdog time + 0.25 s (emulator truth). One case per
operation; the 20-per-operation campaign is benchmarks/kill_bench.py (docs/benchmarks.md).

Before capability ``op_watchdog`` the device held its watchdog while an operation ran, so
the outputs stayed on until the 60 s operation ended: every case here failed.
"""

from __future__ import annotations

import pytest

from drivers.fpga import UNGUARDED_CAPTURE_S, UNGUARDED_LOOP_S

from .helpers.killcase import OPS, one_kill

MARGIN_S = 0.25


@pytest.mark.parametrize("op", OPS)
def test_kill_9_during_an_operation_switches_the_outputs_off(tmp_path, op: str) -> None:
    dt, watchdog = one_kill(op, tmp_path, watchdog_s=0.5)
    assert dt <= watchdog + MARGIN_S, f"{op}: outputs still on {dt:.3f} s after the kill"


@pytest.mark.parametrize(("op", "piece_s"), [("capture", UNGUARDED_CAPTURE_S),
                                             ("run_loop", UNGUARDED_LOOP_S)])
def test_kill_9_on_a_firmware_without_the_capability(tmp_path, op: str, piece_s: float
                                                     ) -> None:
    """Its watchdog is held while an operation runs: the host cut the operation into
    pieces of at most ``piece_s``, so the outputs go off at most that much later."""
    dt, watchdog = one_kill(op, tmp_path, op_watchdog=False, watchdog_s=0.5)
    assert dt <= piece_s + watchdog + MARGIN_S, f"{op}: outputs on {dt:.3f} s after the kill"
