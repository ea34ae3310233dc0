"""Where output goes: human text on stderr, the one JSON summary on stdout.

Every command prints progress, tables and messages to :data:`err` (stderr) so that
``--json`` output on stdout stays machine-readable.
"""

from __future__ import annotations

import json
import math
import sys
from typing import Any

from rich.console import Console

err = Console(stderr=True, highlight=False)


def _jsonable(obj: Any) -> Any:
    """Convert numpy scalars/arrays and non-finite floats into strict JSON values."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if hasattr(obj, "tolist"):  # numpy arrays and scalars
        return _jsonable(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None  # strict JSON has no NaN/inf; null means "undefined"
    if isinstance(obj, complex):
        return {"re": obj.real, "im": obj.imag}
    return obj


def emit_json(obj: dict[str, Any]) -> None:
    """Print the command's summary as one JSON object on stdout (NaN becomes null)."""
    sys.stdout.write(json.dumps(_jsonable(obj), indent=2, allow_nan=False) + "\n")
    sys.stdout.flush()


def info(message: str) -> None:
    err.print(message)


def warn(message: str) -> None:
    err.print(f"[yellow]warning:[/yellow] {message}")
