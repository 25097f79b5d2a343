"""How the CLI runs a library call: stabcli's errors to exit codes, signals, Ctrl-C.

Exit codes: 0 success, 1 a stabcli error (one line on stderr naming the file
and the problem), 2 usage error (click), 3 done but an input was incomplete
(truncated: what could be decoded was stabilized, the summary says where it
stopped), 130 interrupted (Ctrl-C) and 143 terminated (SIGTERM), in both cases
after the temporaries were removed.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

import click

from stabcli.errors import OverwriteError, StabcliError, Terminated
from stabcli.jobs.processes import terminating_signals

#: Exit code when every input was processed but some input was cut short
#: (a truncated file): the frames before the damage were stabilized and written.
EXIT_INCOMPLETE = 3


def run(fn: Callable[[], Any]) -> Any:
    """Run a library call with stabcli's error -> exit code mapping."""
    try:
        with terminating_signals(ignore_file_size=True):
            return fn()
    except OverwriteError as exc:
        raise click.UsageError(str(exc)) from None
    except StabcliError as exc:
        raise click.ClickException(str(exc)) from None
    except KeyboardInterrupt:
        click.echo("stabcli: interrupted, partial outputs removed", err=True)
        sys.exit(130)
    except Terminated as exc:
        click.echo("stabcli: terminated, partial outputs removed", err=True)
        sys.exit(128 + exc.signum)
