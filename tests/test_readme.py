"""Every example command in README.md runs and exits as the README says.

A console block line ``$ labctl ...`` is a command; a following line ``# exit N`` (optional)
states an expected non-zero exit code. Commands run in a scratch directory with ``--out``
(their default ``./runs``).
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from .conftest import ROOT, run_labctl

README = (ROOT / "README.md").read_text()


def readme_commands() -> list[tuple[str, int]]:
    cmds: list[tuple[str, int]] = []
    for block in re.findall(r"```console\n(.*?)```", README, flags=re.S):
        lines = block.splitlines()
        for i, line in enumerate(lines):
            if line.startswith("$ labctl "):
                code = 0
                if i + 1 < len(lines) and (m := re.match(r"# exit (\d+)", lines[i + 1])):
                    code = int(m.group(1))
                cmds.append((line[2:], code))
    return cmds


def test_readme_has_examples() -> None:
    assert len(readme_commands()) >= 5


@pytest.mark.parametrize(("command", "code"), readme_commands())
def test_readme_command_runs(command: str, code: int, tmp_path: Path) -> None:
    args = shlex.split(command)[1:]
    # files of the repository (e.g. the built-in bench) are named relative to its root
    args = [str(ROOT / a) if not a.startswith("-") and "/" in a and (ROOT / a).exists() else a
            for a in args]
    if args and args[0] == "runs" and len(args) > 1 and args[1] == "show":
        # show the newest run made by the map example
        made = run_labctl("map", "--resolution", "31", "--out", str(tmp_path), "--json")
        assert made.returncode == 0, made.stderr
        args = ["runs", "show", str(sorted(tmp_path.glob("*.h5"))[-1])] + args[3:]
    res = run_labctl(*args, cwd=tmp_path, timeout=300)
    assert res.returncode == code, f"{command}\n{res.stderr}"
