"""Subcommands of the `diffmuscle` command, one module each (see `diffmuscle.cli`)."""
