"""`diffmuscle reproduce`: the paper re-run in silico (`diffmuscle.reproduce`:
the run in `pipeline`, the files in `output`).

Writes, atomically, into ``--out`` (default ``runs/reproduce-<timestamp>/``) the
files `diffmuscle.reproduce.output` describes.
"""

from __future__ import annotations

import contextlib
import sys
import time
from pathlib import Path

from ..outputs import add_force, add_format_argument, figure_formats


def register(sub) -> None:
    p = sub.add_parser(
        "reproduce",
        help="re-run the paper in silico: identification, controllers A-D, Table II (no arguments needed)",
        description="From the shipped cat-soleus-like truth: synthesise the identification experiment with noise, "
        "identify a dynamic and a two_line model (classical, then gradient), build the paper's controllers "
        "A (two_line compensator), B (dynamic compensator), C (PID), D (B + PID), run the ramp-hold-ramp trials on "
        "the Table I-A loads against plants perturbed within Table I-B's spreads (continuous plant, 100 Hz), "
        "print Table II beside the paper's with the pairwise sign tests, and write results and figures.",
    )
    p.add_argument(
        "--quick", action="store_true", help="a smaller run: 8 loads x 3 plants (the README's 'Measured' section gives its time)"
    )
    p.add_argument(
        "--out",
        help="output folder (default runs/reproduce-<timestamp>/), written atomically: a new path, or this "
        "command's earlier output (see --force)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the noise and the perturbations (default 0)")
    p.add_argument(
        "--model-transform",
        choices=["gain_matched", "impulse"],
        help="how the controllers' model discretises the load (default gain_matched; impulse is the paper's "
        "impulse-invariant transform, whose static gain is 0.6-0.97 C)",
    )
    p.add_argument("--no-figures", action="store_true", help="skip the figures")
    add_format_argument(p)
    add_force(p)
    p.set_defaults(run=run)


def run(args) -> int:
    from ..errors import InputError
    from ..outputs import claim_output
    from ..reproduce import ReproduceConfig, format_table, run_reproduce, write_outputs
    from ..reproduce.output import FigureDrawing

    if args.seed < 0:  # numpy's own message named no option
        raise InputError(f"--seed must be an integer >= 0, got {args.seed}")
    t0 = time.perf_counter()

    def say(msg: str) -> None:
        print(f"reproduce: {msg}", file=sys.stderr, flush=True)

    changes = {}
    if args.model_transform:
        changes["model_transform"] = args.model_transform
    cfg = ReproduceConfig.quick_config(args.seed, **changes) if args.quick else ReproduceConfig.full(args.seed, **changes)
    out = Path(args.out) if args.out else Path("runs") / f"reproduce-{time.strftime('%Y%m%d-%H%M%S')}"
    target = claim_output(out, "reproduce", args.force)
    say(f"{'quick' if args.quick else 'full'} run, seed {args.seed}, output {out}")
    formats = figure_formats(args.formats)
    # the figures are drawn in a thread beside the run, the identification's from when it is known
    with contextlib.nullcontext() if args.no_figures else FigureDrawing(formats) as drawing:
        result = run_reproduce(cfg, progress=say, on_identification=None if drawing is None else drawing.identified)
        print(format_table(result))
        write_outputs(
            result, target.path, figures=drawing is not None, progress=say, formats=formats, started=t0, drawing=drawing
        )
    say(
        f"wrote {out}/ (results.json, results.csv, table.txt, parameter files{', figures' if not args.no_figures else ''}) "
        f"in {time.perf_counter() - t0:.1f} s"
    )
    return 0


__all__ = ["register", "run"]
