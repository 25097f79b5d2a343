"""stabcli.compensation."""
