"""``overlay-launch``: the plan of a run, the node processes, their supervision, the CLI."""
