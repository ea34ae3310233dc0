"""The bench drivers: what procedures (and the CLI) may use of them.

Procedures import only these names (``from drivers import Bench, LoopSettings``), never a
submodule. The names are resolved on first use (module ``__getattr__``), so ``import
drivers`` — which every ``from drivers import protocol`` of the emulator runs — stays free
of the bench, the transport and their imports.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover - the same names, for the type checker
    from drivers.amplifiers import AmplifierFault
    from drivers.bench import BenchTerminated, SerialBench, emergency_off
    from drivers.encoder import EncoderLog, Position, unwrap_counts
    from drivers.fpga import (
        ControlPath,
        Identity,
        LoopLog,
        LoopSettings,
        RestSettings,
        SensorCapture,
        TrackingSettings,
        TrackStatus,
    )
    from drivers.interface import Bench, BenchAmplifiers, BenchEncoder, BenchFpga
    from drivers.limits import Limits
    from drivers.looplaw import REST_OFF, LoopLaw
    from drivers.protocol import DeviceError, EndMode
    from drivers.transport import LinkError, PortBusyError

#: Public name -> the module that defines it.
_HOME = {
    "AmplifierFault": "drivers.amplifiers",
    "Bench": "drivers.interface",
    "BenchAmplifiers": "drivers.interface",
    "BenchEncoder": "drivers.interface",
    "BenchFpga": "drivers.interface",
    "BenchTerminated": "drivers.bench",
    "ControlPath": "drivers.fpga",
    "DeviceError": "drivers.protocol",
    "EndMode": "drivers.protocol",
    "EncoderLog": "drivers.encoder",
    "Identity": "drivers.fpga",
    "Limits": "drivers.limits",
    "LinkError": "drivers.transport",
    "LoopLaw": "drivers.looplaw",
    "REST_OFF": "drivers.looplaw",
    "LoopLog": "drivers.fpga",
    "RestSettings": "drivers.fpga",
    "LoopSettings": "drivers.fpga",
    "PortBusyError": "drivers.transport",
    "Position": "drivers.encoder",
    "SensorCapture": "drivers.fpga",
    "TrackingSettings": "drivers.fpga",
    "TrackStatus": "drivers.fpga",
    "SerialBench": "drivers.bench",
    "emergency_off": "drivers.bench",
    "unwrap_counts": "drivers.encoder",
}

__all__ = [
    "AmplifierFault",
    "Bench",
    "BenchAmplifiers",
    "BenchEncoder",
    "BenchFpga",
    "BenchTerminated",
    "ControlPath",
    "DeviceError",
    "EndMode",
    "EncoderLog",
    "Identity",
    "Limits",
    "LinkError",
    "LoopLaw",
    "LoopLog",
    "LoopSettings",
    "PortBusyError",
    "REST_OFF",
    "Position",
    "RestSettings",
    "SensorCapture",
    "TrackingSettings",
    "TrackStatus",
    "SerialBench",
    "emergency_off",
    "unwrap_counts",
]


def __getattr__(name: str) -> Any:
    home = _HOME.get(name)
    if home is None:
        raise AttributeError(f"module 'drivers' has no attribute {name!r}")
    value = getattr(importlib.import_module(home), name)
    globals()[name] = value      # resolved once
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
