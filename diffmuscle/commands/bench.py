"""`diffmuscle bench NAME`: benchmarks against baselines run in the same process."""

from __future__ import annotations

import importlib
import json

BENCHES = {
    "sim": "the simulator against a vectorised numpy loop",
    "fit": "the gradient fit against scipy least_squares",
    "study": "a million closed-loop trials against a vectorised numpy closed loop",
}


def register(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks (ratios against baselines run in the same process)")
    bsub = p.add_subparsers(dest="bench", required=True, metavar="NAME")
    for name, help_text in BENCHES.items():
        module = importlib.import_module(f"diffmuscle.bench.{name}")
        bp = bsub.add_parser(name, help=help_text)
        bp.add_argument("--json", action="store_true", help="print the figures as JSON on stdout")
        module.add_arguments(bp)
        bp.set_defaults(run=_runner(module))


def _runner(module):
    def run(args) -> int:
        figures = module.run(args)
        if args.json:
            print(json.dumps(figures, indent=2))
        return 0

    return run
