"""Every example command in README.md runs and exits as the README says.

A console block line ``$ labctl ...`` is a command; a following line ``# exit N`` (optional)
states an expected non-zero exit code. The commands of one block run in order in one scratch
directory (so a block can calibrate, then step-test), writing runs to its ``./runs``.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from .conftest import ROOT, run_labctl

README = (ROOT / "README.md").read_text()


def readme_blocks() -> list[list[tuple[str, int]]]:
    """The commands of each console block, in order (a block shares one working directory)."""
    blocks = []
    for block in re.findall(r"```console\n(.*?)```", README, flags=re.S):
        cmds = []
        lines = block.splitlines()
        for i, line in enumerate(lines):
            if line.startswith("$ labctl "):
                code = 0
                if i + 1 < len(lines) and (m := re.match(r"# exit (\d+)", lines[i + 1])):
                    code = int(m.group(1))
                cmds.append((line[2:], code))
        if cmds:
            blocks.append(cmds)
    return blocks


def test_readme_has_examples() -> None:
    assert sum(len(b) for b in readme_blocks()) >= 5


@pytest.mark.parametrize("block", readme_blocks(), ids=lambda b: b[-1][0][:60])
def test_readme_block_runs(block: list[tuple[str, int]], tmp_path: Path) -> None:
    for command, code in block:
        args = shlex.split(command)[1:]
        # files of the repository (e.g. the built-in bench) are named relative to its root
        args = [str(ROOT / a) if not a.startswith("-") and "/" in a and (ROOT / a).exists()
                else a for a in args]
        if args[:2] == ["runs", "show"]:
            # show the newest run made by the map example
            made = run_labctl("map", "--resolution", "31", "--out", str(tmp_path), "--json")
            assert made.returncode == 0, made.stderr
            args = ["runs", "show", str(sorted(tmp_path.glob("*.h5"))[-1])] + args[3:]
        res = run_labctl(*args, cwd=tmp_path, timeout=300)
        assert res.returncode == code, f"{command}\n{res.stderr}"
