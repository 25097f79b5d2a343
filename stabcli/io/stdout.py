"""Lines for stdout that survive a closed pipe (``stabcli ... --json-lines | head -n1``)."""

from __future__ import annotations

import os
import sys


class StdoutLines:
    """Writes lines to stdout; a reader that went away is not a failure of the inputs.

    The run goes on, the remaining lines are dropped, and the exit code is the
    run's own (what Unix tools do under the SIGPIPE convention, minus the dying).
    """

    def __init__(self) -> None:
        self.closed = False

    def line(self, text: str) -> None:
        if self.closed:
            return
        try:
            sys.stdout.write(text + "\n")
            sys.stdout.flush()
        except BrokenPipeError:
            self.closed = True
            # Python would report the broken pipe again when it flushes at exit.
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            os.close(devnull)
