"""Benchmarks run by `diffmuscle bench NAME`: each module has
``add_arguments(parser)`` and ``run(args) -> dict`` (the figures, printed as
JSON with ``--json``). Every figure is a ratio against a baseline measured in
the same process, except `cli`'s: whole ``diffmuscle`` processes against
the start-up goals. The modules import JAX at their top: `commands/bench.py`
imports one only when its subcommand is chosen."""
