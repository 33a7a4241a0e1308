"""`diffmuscle study CONFIG.json`: a robustness study (see `diffmuscle.study`).

Writes to ``--out`` (default ``runs/study-<config name>``), which must be
new or an earlier output of this command (its manifest
``.diffmuscle-output.json`` names ``study``; see `diffmuscle.outputs`):
the manifest first, then ``chunks/`` and
``study_state.json`` (the checkpoint, after every chunk), then
``results.npz`` and, up to ``CSV_MAX_ROWS`` trials, ``results.csv`` (one
row per trial: every factor, status ``ok``/``diverged``, rms_deg, the
saturation counts, K and K_tuning; empty cells where a value is missing or
does not apply), ``summary.json`` (per controller n, n_diverged,
n_K_unbracketed, mean, sd, median rms), ``config.json`` (the config as
read, with its model and references) and ``plots/*.png`` (and ``.pdf``/``.svg`` with
``--format``), all streamed from the chunks.
With ``--distributed`` the same command runs in every process and process
0 alone writes. Rerunning the same command resumes; a changed config is
refused unless ``--restart``, which deletes only the study's own files. One
run at a time per folder: ``study.lock`` (a second run exits 2).
"""

from __future__ import annotations

import math
import os
import sys
import warnings
from pathlib import Path

from ..outputs import add_force, add_format_argument, figure_formats


def register(sub) -> None:
    p = sub.add_parser(
        "study",
        help="a robustness study: batched closed-loop trials over loads, model errors and controllers",
        description="Run every combination of a study config's factors as batched closed-loop trials, checkpointed "
        "after every chunk (a rerun resumes), and write one row of results per trial, a summary and figures. "
        "Give a config file, or --example NAME for a shipped one.",
    )
    p.add_argument(
        "config",
        nargs="?",
        help="study config JSON (format: docs/model.md, 'A study config'); or give --example instead",
    )
    p.add_argument(
        "--example",
        metavar="NAME",
        help="run the shipped example config NAME instead of a file (e.g. small); 'list' prints the names",
    )
    p.add_argument(
        "--out",
        help="output and checkpoint folder (default runs/study-<config name>): a new path, or this command's "
        "earlier output, which it resumes (see --force)",
    )
    p.add_argument("--max-memory-mb", type=float, default=1024.0, help="memory bound of one chunk in MiB (default 1024)")
    p.add_argument("--chunk-size", type=int, help="trials per chunk (overrides --max-memory-mb)")
    p.add_argument("--restart", action="store_true", help="discard an existing checkpoint in --out and start over")
    p.add_argument("--float32", action="store_true", help="run in float32 (faster; the config's float32 key does the same)")
    p.add_argument(
        "--distributed",
        action="store_true",
        help="several processes (hosts) on JAX's multi-controller runtime: the coordinator, process count and id "
        "from the three flags below, else from the environment or the cluster (SLURM, ...), as jax documents; "
        "start the same command in every process; process 0 writes the results",
    )
    p.add_argument("--coordinator", metavar="HOST:PORT", help="with --distributed: the address of process 0")
    p.add_argument("--num-processes", type=int, metavar="N", help="with --distributed: how many processes")
    p.add_argument("--process-id", type=int, metavar="I", help="with --distributed: this process's id, 0 .. N-1")
    p.add_argument(
        "--cpu-devices",
        type=int,
        help="split the CPU into N JAX devices so the sharded batch uses N cores "
        "(measured about 2x on a 2-core CPU; the device count must be set before JAX starts)",
    )
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    add_format_argument(p)
    p.add_argument("--quiet", action="store_true", help="no progress on stderr (warnings and errors still print)")
    add_force(p)
    p.set_defaults(run=run)


def run(args) -> int:
    import jax

    from ..errors import InputError, TuningWarning
    from ..io import shipped_example_path, shipped_examples
    from ..outputs import claim_output
    from ..study import build_table, format_summary, initialize_distributed, read_config, run_study, use_cpu_devices

    if (args.config is None) == (args.example is None):
        raise InputError("give a study config file or --example NAME (not both)")
    if args.example == "list":
        for name in shipped_examples():
            print(f"{name}\t{shipped_example_path(name)}")
        return 0
    if args.example is not None:
        args.config = str(shipped_example_path(args.example))
    if args.chunk_size is not None and args.chunk_size < 1:
        raise InputError(f"--chunk-size must be >= 1, got {args.chunk_size}")
    if not (math.isfinite(args.max_memory_mb) and args.max_memory_mb > 0):  # NaN fails every comparison
        raise InputError(f"--max-memory-mb must be a finite number > 0, got {args.max_memory_mb}")
    explicit = [args.coordinator, args.num_processes, args.process_id]
    if any(x is not None for x in explicit) and not args.distributed:
        raise InputError("--coordinator, --num-processes and --process-id need --distributed")
    if args.cpu_devices is not None:
        cores = os.cpu_count() or 1
        most = max(4 * cores, 64)  # JAX starts a thread pool per device
        if not 1 <= args.cpu_devices <= most:
            raise InputError(f"--cpu-devices must be in 1 .. {most} (this machine has {cores} cores), got {args.cpu_devices}")
        use_cpu_devices(args.cpu_devices)
    if args.distributed:
        initialize_distributed(*explicit)
    config = read_config(args.config)
    if args.float32:
        config = config.as_float32()
    # the CLI turns x64 on; a float32 study switches it off before any array is built
    jax.config.update("jax_enable_x64", not config.float32)
    out = Path(args.out) if args.out else Path("runs") / f"study-{Path(args.config).stem}"
    target = claim_output(out, "study", args.force, inputs=[args.config, *config.input_files])
    table = build_table(config)
    writer = jax.process_index() == 0
    if writer:
        target.mark()  # the folder is filled in place: mark it now, so a resumed run knows it
    if not args.quiet:
        print(
            f"study {config.source}: {table.n_rows} trials in {len(table.groups)} groups on "
            f"{jax.device_count()} device(s), {'float32' if config.float32 else 'float64'}; output {out}",
            file=sys.stderr,
        )
    result = run_study(
        config,
        table,
        out,
        chunk_rows=args.chunk_size,
        max_memory_mb=args.max_memory_mb,
        restart=args.restart,
        progress=not args.quiet,
        write=True,  # the results too, while the folder is still locked
        plots=not args.no_plots,
        formats=figure_formats(args.formats),
    )
    if result.n_resumed and not args.quiet:
        print(f"study: resumed {result.n_resumed} finished trials from {out / 'chunks'}", file=sys.stderr)
    if writer:
        summary = result.summary
        for e in summary["by_controller"]:
            if e["n_K_unbracketed"]:
                # what `control` warns for one trial: here for the rows of a batch, counted
                warnings.warn(
                    f"K tuning of controller {e['controller']!r}: the step test's search range did not bracket the "
                    f"overshoot target for {e['n_K_unbracketed']} of {e['n']} trials (K at the range's edge, or "
                    "beside a jump of the overshoot across it); they are marked K_tuning 'unbracketed' in the results",
                    TuningWarning,
                    stacklevel=1,
                )
        print(format_summary(summary["by_controller"]))
        if not args.quiet:
            print(f"study: {result.n_run} trials run in {result.seconds:.1f} s; results in {out}", file=sys.stderr)
    return 0
