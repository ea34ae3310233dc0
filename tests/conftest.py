from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import settings

from tests.helpers.children import default_signals

ROOT = Path(__file__).resolve().parents[1]

# CI replays the same examples every run (a failure there is reproducible, never luck);
# a developer's run explores new ones and keeps failures in .hypothesis/.
settings.register_profile("ci", derandomize=True, database=None)
if os.environ.get("CI"):
    settings.load_profile("ci")

# Emulators (in this process and in every labctl subprocess) let no idle time pass between
# requests: a seeded run then gives the same numbers every time, whatever the machine's load.
# Tests of what the wall clock does (watchdogs, holds between requests) ask for "wall".
os.environ.setdefault("LABCTL_EMULATOR_IDLE", "frozen")


def run_labctl(*args: str, cwd: Path | None = None, timeout: float = 120.0,
               env: dict | None = None) -> subprocess.CompletedProcess:
    """Run ``python -m labctl ARGS`` in a subprocess, as a user would (with the default
    signal dispositions, however the test run itself was started)."""
    full_env = {**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}
    return subprocess.run([sys.executable, "-m", "labctl", *args], cwd=cwd or ROOT,
                          capture_output=True, text=True, timeout=timeout, env=full_env,
                          preexec_fn=default_signals)


@pytest.fixture
def labctl():
    return run_labctl
