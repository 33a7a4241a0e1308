"""`diffmuscle bench NAME`: benchmarks against baselines run in the same process.

A benchmark's module (``diffmuscle.bench.NAME``) imports JAX at its top, so it
is imported only when its subcommand is parsed (`_LazyBenchParser`): building
the parser, ``diffmuscle --help`` and ``diffmuscle bench --help`` import no
JAX. ``diffmuscle bench NAME --help`` loads the benchmark to list its options.
"""

from __future__ import annotations

import argparse
import importlib
import json

BENCHES = {
    "sim": "the simulator against a vectorised numpy loop",
    "fit": "the gradient fit against scipy least_squares",
    "study": "a million closed-loop trials against a vectorised numpy closed loop",
    "design": "a designed identification protocol against Methods B: measured and predicted errors of real fits",
    "cli": "command-line start-up: whole `diffmuscle` processes, cold and warm compilation cache",
}


class _LazyBenchParser(argparse.ArgumentParser):
    """A benchmark's parser that adds the benchmark's own options (importing
    its module) the first time it parses, i.e. only when it is the chosen one."""

    def __init__(self, *args, bench_module: str | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        self._bench_module = bench_module

    def parse_known_args(self, args=None, namespace=None):
        if self._bench_module is not None:
            module = importlib.import_module(self._bench_module)
            self._bench_module = None
            module.add_arguments(self)
            self.set_defaults(run=_runner(module))
        return super().parse_known_args(args, namespace)


def register(sub) -> None:
    p = sub.add_parser(
        "bench",
        help="benchmarks (ratios against baselines run in the same process)",
        description="Time diffmuscle against a baseline run in the same process and print the ratios "
        "(`diffmuscle bench NAME --help` lists a benchmark's options).",
    )
    bsub = p.add_subparsers(dest="bench", required=True, metavar="NAME", parser_class=_LazyBenchParser)
    for name, help_text in BENCHES.items():
        bp = bsub.add_parser(
            name, help=help_text, description=f"Benchmark: {help_text}.", bench_module=f"diffmuscle.bench.{name}"
        )
        bp.add_argument("--json", action="store_true", help="print the figures as JSON on stdout")


def _runner(module):
    def run(args) -> int:
        figures = module.run(args)
        if args.json:
            print(json.dumps(figures, indent=2))
        return 0

    return run
