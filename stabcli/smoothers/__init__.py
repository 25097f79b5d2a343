"""stabcli.smoothers."""
