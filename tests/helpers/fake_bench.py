"""An in-process fake bench: a legitimate :class:`drivers.Bench` to the type checker.

``tests/test_drivers_api.py`` runs mypy on this file (and on a copy with a member missing,
which must fail), and drives a procedure step with it. The bottom lines state that the real
implementations satisfy the protocols too.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from drivers import (
    Bench,
    ControlPath,
    EncoderLog,
    Limits,
    LoopLog,
    LoopSettings,
    Position,
    RestSettings,
    SensorCapture,
    SerialBench,
    TrackingSettings,
    TrackStatus,
)
from labctl.core.config import BenchConfig
from labctl.core.sink import RunSink
from labctl.core.store.writer import Run


class FakeFpga:
    """Records the drive; captures return zeros."""

    def __init__(self) -> None:
        self.frequency_hz = 28e3
        self.drive: tuple[list[float], list[float]] = ([0.0] * 3, [0.0] * 3)
        self.outputs = False
        self._path: ControlPath | None = None

    @property
    def n_channels(self) -> int:
        return 3

    @property
    def encoder_cpr(self) -> int:
        return 16384

    @property
    def path(self) -> ControlPath | None:
        return self._path

    def output_enable(self, on: bool) -> None:
        self.outputs = on

    def set_drive(self, amplitudes: Sequence[float] | np.ndarray,
                  phases_rad: Sequence[float] | np.ndarray, *, ramp_s: float | None = None,
                  wait: bool = True) -> float:
        self.drive = ([float(a) for a in amplitudes], [float(p) for p in phases_rad])
        return 0.0

    def ramp_to_zero(self, wait: bool = True, ramp_s: float | None = None) -> float:
        return self.set_drive([0.0] * 3, [0.0] * 3, ramp_s=ramp_s)

    def wait_device(self, duration_s: float, rate_hz: float = 200.0
                    ) -> tuple[np.ndarray, np.ndarray] | None:
        return None           # this fake cannot capture: callers poll

    def load_calibration(self, cal: Mapping[str, Any], *, source: str = "") -> ControlPath:
        path = ControlPath.from_calibration(cal, 3, source=source)
        self.load_path(path)
        return path

    def load_path(self, path: ControlPath) -> int:
        self._path = path
        return path.crc()

    def set_u(self, u: float) -> None:
        pass

    def ramp_to_u(self, u: float, *, wait: bool = True) -> None:
        pass

    def finish_ramp(self) -> None:
        pass

    def capture_sensors(self, n_periods: int, repeats: int = 1) -> SensorCapture:
        return SensorCapture(np.zeros((repeats, 3), complex), self.frequency_hz, n_periods,
                             0.0, 0.0)

    def configure_loop(self, settings: LoopSettings | None = None, **overrides: Any
                       ) -> LoopSettings:
        return settings or LoopSettings()

    def modulate(self, u0: float, amp_u: float, freq_hz: float, duration_s: float, *,
                 closed_loop: bool = False, log_every: int = 1) -> LoopLog:
        return _empty_log()

    def run_loop(self, reference: Sequence[tuple[float, float]] | np.ndarray,
                 duration_s: float, *, relative: bool = True, log_every: int = 1,
                 on_done: Callable[[], None] | None = None) -> LoopLog:
        if on_done is not None:
            on_done()
        return _empty_log()

    @property
    def has_loop_rest(self) -> bool:
        return False

    def configure_rest(self, settings: RestSettings) -> RestSettings:
        return settings

    @property
    def has_tracking(self) -> bool:
        return False

    def configure_tracking(self, settings: TrackingSettings | None) -> None:
        raise AssertionError("the fake FPGA has no tracker")

    def track_status(self) -> TrackStatus | None:
        return None


def _empty_log() -> LoopLog:
    z = np.zeros(0)
    return LoopLog(z, z.astype(np.int64), z.astype(np.int64), z, 16384)


class FakeAmplifiers:
    def __init__(self) -> None:
        self.enabled = False

    def enable(self) -> None:
        self.enabled = True


class FakeEncoder:
    def capture(self, rate_hz: float, duration_s: float) -> EncoderLog:
        return EncoderLog(np.zeros(0), np.zeros(0, np.int64), 16384)

    def read(self) -> Position:
        return Position(0, 0.0, True, 0.0)


class FakeBench:
    """Every member of :class:`drivers.Bench`, nothing on a wire."""

    def __init__(self) -> None:
        self.config = BenchConfig("fake", True, {}, {}, {}, {}, {})
        self.bench_id = "FAKE"
        self.limits = Limits()
        self.fpga = FakeFpga()
        self.amplifiers = FakeAmplifiers()
        self.encoder = FakeEncoder()
        self.calibration: dict[str, Any] | None = None

    def check(self) -> None:
        pass

    def safe_off(self) -> list[str]:
        self.fpga.ramp_to_zero()
        self.fpga.output_enable(False)
        return []

    def info(self) -> dict[str, Any]:
        return {"bench_id": self.bench_id}


def as_bench(bench: FakeBench | SerialBench) -> Bench:
    return bench


def as_sink(run: Run) -> RunSink:
    return run


fake: Bench = FakeBench()
