"""How tests start child processes: with the default signal dispositions.

A test run started as a background job of a script inherits SIGINT (and SIGQUIT) ignored,
and a child started from it would too: Ctrl-C / SIGINT sent by a test would then do nothing.
Every child that a test signals is started with :func:`default_signals` as ``preexec_fn``.
"""

from __future__ import annotations

import signal


def default_signals() -> None:
    """``preexec_fn``: SIGINT and SIGTERM back to their default dispositions."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def ignore_sigint() -> None:
    """``preexec_fn``: the dispositions a background job of a script gets (SIGINT ignored)."""
    default_signals()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
