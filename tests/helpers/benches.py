"""An emulated bench from TOML text, opened through the drivers as a command would."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

from drivers.bench import SerialBench
from labctl.cli.benchctx import emulated_or_real
from labctl.core.config import parse_bench


@contextlib.contextmanager
def bench_of(text: str, name: str = "test-bench.toml") -> Iterator[tuple[SerialBench, Any]]:
    """``(bench, handle)``: the bench ``text`` describes (its emulator started quietly) and
    the emulator's handle, for its truth."""
    loaded = parse_bench(text, name)
    with emulated_or_real(loaded, quiet=True) as (url, _amp, handle), \
            SerialBench(loaded.config, fpga_url=url, handle_signals=False) as bench:
        yield bench, handle
