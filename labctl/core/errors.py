"""Error types and the exit codes every labctl command uses.

Exit codes (fixed; scripts rely on them):

====  ===============================================================================
0     success
2     bad input or configuration (:class:`InputError`)
3     hardware, link or storage fault (:class:`HardwareError`, :class:`StorageError`)
4     the run finished but missed its own criterion (:class:`CriterionNotMet`)
130   interrupted (Ctrl-C / SIGINT)
143   terminated (SIGTERM)
====  ========================================================================"""

from __future__ import annotations

import errno

EXIT_OK = 0
EXIT_INPUT = 2
EXIT_HARDWARE = 3
EXIT_CRITERION = 4
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143


class Terminated(KeyboardInterrupt):
    """Raised in the main thread by a SIGTERM handler (exit code 143, run status
    ``aborted``).

    A KeyboardInterrupt subclass, so everything that cleans up after Ctrl-C (the bench's
    safe shutdown, closing the run) does so after SIGTERM too; the CLI tells them apart by
    the exit code.
    """

    def __init__(self, signum: int = 15, message: str | None = None) -> None:
        import signal

        self.signum = int(signum)
        super().__init__(message or f"terminated by signal {signal.Signals(signum).name}")

#: errno values that mean "the storage cannot take this write" (full, size limit, quota,
#: read-only, I/O error), as opposed to a bad path: exit 3, not 2.
STORAGE_ERRNOS = frozenset({errno.ENOSPC, errno.EFBIG, errno.EDQUOT, errno.EIO, errno.EROFS})


class LabctlError(Exception):
    """Base of every error labctl reports to a user without a traceback."""

    exit_code = 1

    def __init__(self, message: str, *, hint: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.hint = hint

    def __str__(self) -> str:
        return self.message if not self.hint else f"{self.message}\n  hint: {self.hint}"


class InputError(LabctlError, ValueError):
    """Bad input: an option value, a config file, a data file. Exit code 2."""

    exit_code = EXIT_INPUT


class ConfigError(InputError):
    """A config file is invalid; the message names the file and the key."""

    def __init__(self, message: str, *, path: str | None = None, key: str | None = None,
                 hint: str | None = None) -> None:
        parts = [p for p in (path, f"key '{key}'" if key else None) if p]
        prefix = ": ".join(parts)
        super().__init__(f"{prefix}: {message}" if prefix else message, hint=hint)
        self.path = path
        self.key = key


class HardwareError(LabctlError):
    """A device or link fault: timeout, corrupt frame, amplifier fault. Exit code 3."""

    exit_code = EXIT_HARDWARE


class CriterionNotMet(LabctlError):
    """The run completed but missed its own acceptance criterion. Exit code 4."""

    exit_code = EXIT_CRITERION


class StorageError(LabctlError):
    """The disk cannot take a write (full, file-size limit, read-only, I/O error). Exit code 3.

    The message names the file; what was written before the error is kept.
    """

    exit_code = EXIT_HARDWARE
