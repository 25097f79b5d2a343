"""stabcli.motion."""
