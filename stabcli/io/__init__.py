"""stabcli.io."""
