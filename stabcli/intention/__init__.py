"""stabcli.intention."""
