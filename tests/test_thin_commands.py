"""Commands are thin: no function in ``labctl/cli/commands/*.py`` is longer than 60 lines.

A command parses options, opens the bench and the run, calls one procedure (or sim / core)
function, writes its result and figures, and prints; experiment logic lives in
``procedures/``, model logic in ``sim/`` and ``labctl/core/``. Lines are counted from the
``def`` line to the last line of the body (decorators excluded, signature and docstring
included); nested functions count within the function holding them and on their own.
"""

from __future__ import annotations

import ast
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COMMANDS = ROOT / "labctl" / "cli" / "commands"
MAX_LINES = 60


def long_functions(source: str, max_lines: int = MAX_LINES) -> list[tuple[str, int, int]]:
    """``(name, first line, length)`` of every function in ``source`` over ``max_lines``."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            # node.lineno is the ``def`` line (decorators have their own line numbers)
            length = node.end_lineno - node.lineno + 1
            if length > max_lines:
                out.append((node.name, node.lineno, length))
    return out


def test_command_functions_are_at_most_60_lines() -> None:
    files = sorted(COMMANDS.glob("*.py"))
    assert len(files) > 5, f"no command modules found in {COMMANDS}"
    offenders = [f"{path.relative_to(ROOT)}:{line} {name}() is {length} lines"
                 for path in files
                 for name, line, length in long_functions(path.read_text(encoding="utf-8"))]
    assert not offenders, ("functions over 60 lines in the command modules (move the logic to "
                           "procedures/, sim/ or labctl/core/):\n" + "\n".join(offenders))


def _function(name: str, body_lines: int, decorators: int = 0) -> str:
    deco = "".join(f"@decorator{i}\n" for i in range(decorators))
    body = "".join(f"    x{i} = {i}\n" for i in range(body_lines))
    return f"{deco}def {name}(a: int = 1) -> None:\n{body}"


def test_a_planted_long_function_is_caught() -> None:
    source = _function("long_command", 60) + "\n\n" + _function("short_command", 59)
    assert long_functions(source) == [("long_command", 1, 61)]


def test_decorators_do_not_count_but_docstring_and_signature_do() -> None:
    decorated = _function("decorated", 59, decorators=5)  # def + 59 body lines = 60: fine
    assert long_functions(decorated) == []
    with_doc = textwrap.dedent('''
        def documented(
            a: int = 1,
            b: int = 2,
        ) -> None:
            """One line.

            More.
            """
    ''') + "".join(f"    x{i} = {i}\n" for i in range(53))
    # 4 signature lines + 4 docstring lines + 53 body lines = 61
    assert long_functions(with_doc) == [("documented", 2, 61)]


def test_a_long_nested_function_is_caught() -> None:
    inner = textwrap.indent(_function("inner", 61), "    ")
    source = "def outer() -> None:\n" + inner
    assert [name for name, _, _ in long_functions(source)] == ["outer", "inner"]
