"""Pieces of the one-line error messages of the control-log readers.

Every problem with a control log raises :class:`~stabcli.errors.ControlLogError`
with a single line of text that starts with the path. The readers
(:mod:`stabcli.io.logs.csvlog`, :mod:`stabcli.io.logs.ros`,
:mod:`stabcli.io.logs.reader`) and :class:`~stabcli.io.logs.series.ControlSeries`
build those lines from the helpers here, so that a file that cannot be opened,
a quoted piece of a corrupt file and a time in seconds read the same whatever
the log format:

* :func:`read_error`: an :class:`OSError` as ``"<path>: no such file"``,
  ``"<path>: is a directory"``, ``"<path>: permission denied"`` or
  ``"<path>: cannot read (<reason>)"``;
* :func:`clip_text`: a piece of the file, cut to at most :data:`SHOW_CHARS`
  characters;
* :func:`show_name`: a column, field or topic name, quoted when it is empty or
  holds non-printable characters (a newline would break the one line);
* :func:`format_s`: a time in integer microseconds as seconds with 2 to 6
  decimals;
* :func:`format_size`: a number of bytes in kB or MB.
"""

from __future__ import annotations

from stabcli.errors import ControlLogError
from stabcli.io.files import describe_os_error

__all__ = ["SHOW_CHARS", "clip_text", "format_s", "format_size", "read_error", "show_name"]

SHOW_CHARS = 40
"""Longest piece of a file quoted in a message, in characters (before ``...``)."""

_US_PER_S = 1_000_000


def read_error(name: str, exc: OSError) -> ControlLogError:
    """Return the one-line error for a control log that cannot be opened or read.

    Parameters
    ----------
    name : str
        The path as shown to the user; starts the message.
    exc : OSError
        What ``open`` or a read raised.

    Returns
    -------
    ControlLogError
        ``"<name>: no such file"``, ``"<name>: is a directory"``,
        ``"<name>: permission denied"``, else ``"<name>: cannot read (<strerror>)"``.

    Examples
    --------
    >>> str(read_error("c.csv", FileNotFoundError(2, "No such file or directory")))
    'c.csv: no such file'
    """
    if isinstance(exc, FileNotFoundError):
        return ControlLogError(f"{name}: no such file")
    if isinstance(exc, IsADirectoryError):
        return ControlLogError(f"{name}: is a directory")
    if isinstance(exc, PermissionError):
        return ControlLogError(f"{name}: permission denied")
    return ControlLogError(f"{name}: cannot read ({describe_os_error(exc)})")


def clip_text(text: str, limit: int = SHOW_CHARS) -> str:
    """Return ``text`` cut to ``limit`` characters, with ``...`` appended when cut.

    Examples
    --------
    >>> clip_text("abcdef", 3)
    'abc...'
    """
    return text if len(text) <= limit else text[:limit] + "..."


def show_name(name: str) -> str:
    """Return a name for a message: as it is when printable, else its ``repr``.

    Examples
    --------
    >>> show_name("roll"), show_name("a\\nb"), show_name("")
    ('roll', "'a\\\\nb'", "''")
    """
    return name if name.isprintable() and name else repr(name)


def format_s(t_us: int) -> str:
    """Return a time in microseconds as seconds with at least 2 and at most 6 decimals.

    Examples
    --------
    >>> format_s(1_200_000), format_s(1_234_567), format_s(-5)
    ('1.20', '1.234567', '-0.000005')
    """
    text = f"{t_us / _US_PER_S:.6f}".rstrip("0")
    whole, _, frac = text.partition(".")
    return f"{whole}.{frac.ljust(2, '0')}"


def format_size(n: int) -> str:
    """Return a number of bytes as ``"25 kB"`` (at least 1 kB) or ``"1.2 MB"``.

    Examples
    --------
    >>> format_size(300), format_size(25_400), format_size(1_234_567)
    ('1 kB', '25 kB', '1.2 MB')
    """
    return f"{n / 1e6:.1f} MB" if n >= 1_000_000 else f"{max(1, round(n / 1000))} kB"
