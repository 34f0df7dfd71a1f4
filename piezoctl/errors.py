"""Exception hierarchy.

Every error piezoctl raises on purpose derives from :class:`PiezoctlError` and
also from the builtin that fits it, so callers may catch either.  The CLI turns
any ``PiezoctlError`` into one line on stderr and a non-zero exit code; only a
genuine bug produces a traceback.
"""

from __future__ import annotations


class PiezoctlError(Exception):
    """Base of all deliberate piezoctl errors."""

    exit_code = 1


class ConfigError(PiezoctlError, ValueError):
    """A configuration file or option is invalid.

    ``problems`` holds one human-readable line per problem found, so a user
    fixes all of them in one pass.
    """

    exit_code = 2

    def __init__(self, problems: list[str] | str):
        if isinstance(problems, str):
            problems = [problems]
        self.problems = list(problems)
        super().__init__("\n".join(self.problems))


class LimitError(PiezoctlError, ValueError):
    """A value lies outside a physical limit (travel, voltage range, ...)."""

    exit_code = 2


class SimulationError(PiezoctlError, RuntimeError):
    """A run could not be completed (diverged, non-finite state, ...)."""


class DataError(PiezoctlError, ValueError):
    """A data file (traces, hysteresis table) is missing or malformed."""


class StorageError(PiezoctlError, OSError):
    """An output could not be written (disk full, read-only, no such folder, ...).

    The message names the path and the cause; nothing already written was changed.
    """


class MissingInputError(DataError, FileNotFoundError):
    """A file or folder the user named does not exist: a user error, exit code 2."""

    exit_code = 2
