"""The ``stabcli`` command line: parse options, build one config per option bundle, make one library call,
draw the progress bar, map errors to exit codes.

=========  ==================================================================
module     what
=========  ==================================================================
app        the command group and ``main``
options    option types and bundles (each builds one config)
running    a library call's errors to exit codes; signals
progress   tqdm bars on a terminal
stabilize  ``stabcli stabilize``
identify   ``stabcli identify``
compare    ``stabcli compare``
metrics    ``stabcli metrics``
synth      ``stabcli synth``
=========  ==================================================================
"""

from stabcli.cli.app import cli, main

__all__ = ["cli", "main"]
