"""The umbrella `d2sr` command: local training, switch, status, MCAP tools, experiments."""
