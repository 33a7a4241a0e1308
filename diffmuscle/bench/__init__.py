"""Benchmarks run by `diffmuscle bench NAME`: each module has
``add_arguments(parser)`` and ``run(args) -> dict`` (the figures, printed as
JSON with ``--json``). Every figure is a ratio against a baseline measured in
the same process."""
