"""The emulator side of ``labctl scan synth --calibrated``: a synthetic vibrometer of the
emulator's *true* surface along the bench's current calibration.

A sim command's privilege, next to :mod:`labctl.cli.benchctx` (which starts emulators):
procedures never read the emulator's truth.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any


def calibrated_scan(loaded: Any, out: Path, u_values: list[float], spec: Any) -> Any:
    """A synthetic vibrometer scan of the emulator's *true* surface, driven along the
    bench's current calibration (bench state under ``out``) at each u: a sim command's
    privilege (procedures never read the emulator)."""
    import dataclasses

    from drivers import SerialBench
    from labctl.cli.benchctx import current_calibration, emulated_or_real
    from labctl.core.errors import InputError
    from procedures.capture import capture_current, energise
    from sim.scan_synth import surface_from_truth, synthesize_surfaces

    if loaded.emulator is None:
        raise InputError(f"--calibrated scans the emulator's true surface: {loaded.config.source}"
                         " is a real bench", hint="scan a real bench with the vibrometer "
                         "while `labctl calibrate --hold-at U` holds the path")
    k = int(loaded.config.stator["k"])
    with emulated_or_real(loaded, quiet=True) as (url, _amp, handle), \
            SerialBench(loaded.config, fpga_url=url) as bench:
        entry = current_calibration(bench, out)
        if entry is None or "line" not in entry:
            raise InputError(f"no calibration for bench {bench.bench_id} under --out {out}",
                             hint=f"run `labctl calibrate --out {out}` first")
        bench.load_calibration(entry)
        freq = float(entry.get("freq_hz") or loaded.config.stator["nominal_freq_Hz"])
        bench.fpga.frequency_hz = freq
        energise(bench)
        surfaces = []
        for u in u_values:
            bench.fpga.ramp_to_u(u)
            # 10 modal time constants (twice a calibration's settle): e^-10 of the step left
            capture_current(bench, k, settle_s=2.0 * float(entry.get("settle_s") or 0.05))
            surfaces.append(surface_from_truth(handle.truth(), k))
    return synthesize_surfaces(dataclasses.replace(spec, freq_hz=freq), surfaces, u_values)
