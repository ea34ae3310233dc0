"""Seeded emulated runs are reproducible: with frozen idle (the suite's default) the same
procedure gives the same numbers, to the last bit, whatever the machine's load."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import pytest

from drivers import SerialBench
from labctl.core.config import BUILTIN_BENCH, parse_bench
from labctl.core.errors import InputError
from labctl.core.store.writer import RunStore
from procedures.calibrate import CalibrateParams, calibrate
from sim.emulator import IDLE_ENV, idle_mode, start_emulator

from .replay import numbers

LOADED = parse_bench(BUILTIN_BENCH.read_text(), "b.toml")


def _calibrate_once(idle: str) -> tuple[dict, dict, float]:
    with start_emulator(LOADED.emulator, LOADED.config.stator, port="tcp", idle=idle) as h, \
            SerialBench(LOADED.config, fpga_url=h.url, handle_signals=False) as bench:
        run = RunStore(Path(tempfile.mkdtemp())).create("calibrate", params={}, bench={})
        with run:
            res = calibrate(bench, run, CalibrateParams(freq_hz=28035.0, settle_s=0.05,
                                                        verify_points=3))
        truth = h.truth()
    return res.twr_at(), res.calibration_entry()["line"], truth["time_s"]


def test_two_seeded_calibrations_with_frozen_idle_are_identical() -> None:
    a, b = _calibrate_once("frozen"), _calibrate_once("frozen")
    assert a == b                     # every number, and the device time itself, exactly
    assert a[2] > 0.5                 # the waits (ramps, settles) were device time


def test_the_idle_mode_comes_from_the_environment(monkeypatch) -> None:
    monkeypatch.delenv(IDLE_ENV, raising=False)
    assert idle_mode() == "wall"
    monkeypatch.setenv(IDLE_ENV, "Frozen ")
    assert idle_mode() == "frozen"
    monkeypatch.setenv(IDLE_ENV, "paused")
    with pytest.raises(InputError, match="expected 'wall' or 'frozen'"):
        idle_mode()


def test_a_bad_idle_mode_is_refused_by_the_cli(labctl, tmp_path) -> None:
    res = labctl("calibrate", "--out", str(tmp_path), env={IDLE_ENV: "paused"})
    assert res.returncode == 2 and "LABCTL_EMULATOR_IDLE" in res.stderr
    assert "Traceback" not in res.stderr and not list(tmp_path.glob("*.h5"))


def test_three_processes_print_the_same_numbers(labctl, tmp_path) -> None:
    # three separate labctl processes, as three runs of the suite would start them: each
    # starts its own seeded emulator; every printed number is the same to the last digit
    runs = []
    for i in range(3):
        out = tmp_path / f"run{i}"
        res = labctl("calibrate", "--freq", "28035", "--verify-points", "3", "--json",
                     "--out", str(out))
        assert res.returncode == 0, res.stderr[-2000:]
        runs.append(numbers(json.loads(res.stdout)))
    assert runs[0] == runs[1] == runs[2]
    assert runs[0]["twr_at"]["1"] < 0.01 and runs[0]["measurements"] > 0
