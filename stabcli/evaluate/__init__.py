"""stabcli.evaluate."""
