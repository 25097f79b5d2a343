"""stabcli.synth."""
