"""Write one benchmark's section into docs/benchmarks.md between its own markers."""

from __future__ import annotations

import platform
import re
from datetime import datetime, timezone
from pathlib import Path

DOC = Path(__file__).resolve().parents[1] / "docs" / "benchmarks.md"
HEADER = ("# Benchmarks\n\nSpeed and memory figures, each measured by the script named in its "
          "section (run on request, never as timed unit tests). Absolute times on a 2-core "
          "machine are noisy: compare the ratios measured side by side in one run.\n")


def write_section(name: str, body: str) -> None:
    """Replace (or append) the section ``name`` of docs/benchmarks.md with ``body``."""
    text = DOC.read_text() if DOC.exists() else HEADER
    stamp = (f"_measured {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC on "
             f"{platform.machine()}, Python {platform.python_version()}_\n\n")
    block = f"<!-- begin {name} -->\n{stamp}{body.rstrip()}\n<!-- end {name} -->"
    pattern = re.compile(rf"<!-- begin {re.escape(name)} -->.*?<!-- end {re.escape(name)} -->",
                         re.S)
    text = pattern.sub(lambda _: block, text) if pattern.search(text) else (
        text.rstrip() + "\n\n" + block + "\n")
    DOC.parent.mkdir(exist_ok=True)
    DOC.write_text(text)
