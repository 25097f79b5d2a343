"""Exceptions for broken input.

Expected per-frame estimation failures are *values* (see :mod:`stabcli.types`);
these exceptions are for inputs that cannot be processed at all. The CLI maps
every :class:`StabcliError` to exit code 1 with its one-line message.
"""

from __future__ import annotations


class StabcliError(Exception):
    """Base class of every error stabcli raises on purpose."""


class InputError(StabcliError):
    """A file given by the user is missing, unreadable or of the wrong kind."""


class VideoError(InputError):
    """A video cannot be opened, decoded or written."""


class ControlLogError(InputError):
    """A control-command log is malformed (message names file and line)."""


class ModelError(InputError):
    """A vehicle model JSON file is malformed."""


class ConfigError(StabcliError):
    """An invalid combination of settings."""


class OutputError(StabcliError):
    """An output cannot be written (folder not writable, disk full, ...)."""


class OverwriteError(ConfigError):
    """An output would replace one of the run's inputs: refused before any work (the CLI exits 2)."""


class Terminated(BaseException):
    """SIGTERM or SIGHUP received (raised by the signal handler; like KeyboardInterrupt,
    not an error of the input: temporaries are removed on the way out)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum
