"""stabcli.io.logs."""
