"""`diffmuscle bench cli`: how fast the command line starts, timed as whole
processes (``python -m diffmuscle ...``, what a user waits for, interpreter
start-up included), first with an empty compilation cache folder (cold: JAX
compiles everything and writes the cache) and then again (warm: the compiled
programs are read back).

Timed, each in a fresh process (and, for reading them, ``python -c "import
jax, equinox"``: the floor under every command that computes):
- ``--version`` and ``--help`` (no JAX import; goal under 0.3 s);
- ``control``: a PID on the shipped parameter set and a load (goal 2.5 s warm);
- ``simulate``: the synthetic identification experiment (34 trials) with
  the parameter set that made it (goal 2.5 s warm);
- ``fit --free a``: cold on one synthetic experiment, warm on another one of
  the same shapes (another noise seed), so that the warm runs show cache hits
  on shapes, not on identical data. Goal: 3 s beyond the fit itself; the fit
  itself (one free parameter, a few iterations) is counted as zero, so the
  goal is judged on the whole wall time.

The experiments are written by ``diffmuscle synth`` beforehand (not timed,
without the cache, so that the cold runs start from nothing). Only this
module's own process imports JAX (to write the parameter file); the timed
processes get ``DIFFMUSCLE_CACHE_DIR`` set to a temporary folder that is
deleted at the end. The machine's file cache is warm, so "cold" is the
second-ever run of the files, not the first after install.
"""

from __future__ import annotations

import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

LOAD = "C=200,zeta=2,f_n=1,phi_nom=95"
GOALS_S = {"version": 0.3, "help": 0.3, "control": 2.5, "simulate": 2.5, "fit": 3.0}
# the floor under every command that computes: an interpreter that imports
# JAX and equinox and does nothing else (no goal; for reading the others)
FLOOR = "import"
NAMES = [*GOALS_S, FLOOR]
LABELS = {"version": "--version", "help": "--help", FLOOR: "(import jax)"}  # how the table names them


def add_arguments(p) -> None:
    p.add_argument("--runs", type=int, default=3, help="warm runs of each command (default 3; the median is judged)")
    p.add_argument(
        "--only",
        default=",".join(NAMES),
        help=f"comma-separated commands to time (default all: {','.join(NAMES)})",
    )
    p.add_argument("--quiet", action="store_true", help="no table on stdout (with --json: JSON only)")


def _timed(argv: list[str], env: dict, cwd: Path) -> float:
    """Wall seconds of one ``python -m diffmuscle ARGV`` process (ARGV None:
    the import floor); a failure raises."""
    cmd = [sys.executable, "-c", "import jax, equinox"] if argv is None else [sys.executable, "-m", "diffmuscle", *argv]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode not in (0, 1):  # fit exits 1 when it did not converge; still a timed fit
        last = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise RuntimeError(f"bench cli: `{' '.join(cmd[1:])}` exited {proc.returncode}: {last}")
    return wall


def _count_entries(folder: Path) -> int:
    return sum(1 for f in folder.rglob("*-cache") if f.is_file())


def run(args) -> dict:
    from ..io import InputError, shipped_params, write_params

    only = [s.strip() for s in args.only.split(",") if s.strip()]
    unknown = sorted(set(only) - set(NAMES))
    if unknown or not only:
        raise InputError(f"--only: unknown command(s) {', '.join(unknown) or '(none)'}; choose from {', '.join(NAMES)}")
    if args.runs < 1:
        raise InputError(f"--runs must be >= 1, got {args.runs}")

    work = Path(tempfile.mkdtemp(prefix="diffmuscle-bench-cli-"))
    try:
        cache = work / "cache"
        env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
        env["DIFFMUSCLE_CACHE_DIR"] = str(cache)
        # the timed processes run this very package, not another installed copy
        here = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = os.pathsep.join([here, env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        env.pop("DIFFMUSCLE_NO_CACHE", None)
        model = work / "model.json"
        write_params(model, shipped_params())
        if {"simulate", "fit"} & set(only):
            for name, extra in (("exp", []), ("exp2", ["--noise-angle-deg", "0.02", "--seed", "1"])):
                # without the cache: the cold runs below must find it empty
                _timed(["--no-cache", "synth", "--truth", str(model), "--out", str(work / name), "--quiet", *extra], env, work)

        def argv(name: str, run_index: int, warm: bool) -> list[str] | None:
            if name == FLOOR:
                return None
            if name in LABELS:
                return [LABELS[name]]
            out = str(work / f"out-{name}-{run_index}")
            if name == "control":
                return ["control", "--model", str(model), "--load", LOAD, "--controller", "pid", "--K", "0.02", "--out", out]
            if name == "simulate":
                return ["simulate", "--params", str(model), "--experiment", str(work / "exp"), "--out", out]
            exp = work / ("exp2" if warm else "exp")
            return ["fit", str(exp), "--free", "a", "--quiet", "--out", out + ".json"]

        cold = {name: _timed(argv(name, 0, False), env, work) for name in only}
        entries_after_cold = _count_entries(cache)
        warm: dict[str, list[float]] = {name: [] for name in only}
        for i in range(args.runs):
            for name in only:
                warm[name].append(_timed(argv(name, i + 1, True), env, work))
        entries_after_warm = _count_entries(cache)
        cache_mb = sum(f.stat().st_size for f in cache.rglob("*") if f.is_file()) / 2**20
    finally:
        shutil.rmtree(work, ignore_errors=True)

    commands = {}
    for name in only:
        median = statistics.median(warm[name])
        goal = GOALS_S.get(name)
        commands[name] = {
            "goal_s": goal,
            "cold_s": round(cold[name], 3),
            "warm_s": [round(t, 3) for t in warm[name]],
            "warm_median_s": round(median, 3),
            "met": None if goal is None else median <= goal,
        }
    figures = {
        "python": sys.executable,
        "cpus": os.cpu_count(),
        "runs": args.runs,
        "commands": commands,
        "cache_entries_after_cold": entries_after_cold,
        "cache_entries_after_warm": entries_after_warm,
        "cache_mb": round(cache_mb, 2),
    }
    if not args.quiet:
        _print_table(figures, file=sys.stderr if args.json else sys.stdout)
    return figures


def _print_table(figures: dict, file) -> None:
    print(f"diffmuscle bench cli: whole processes, {figures['cpus']} CPUs; warm = median of {figures['runs']}", file=file)
    print(f"{'command':<10} {'goal (warm)':>12} {'cold':>8} {'warm':>8}  met", file=file)
    for name, c in figures["commands"].items():
        goal = "-" if c["goal_s"] is None else f"<= {c['goal_s']:g} s"
        met = {True: "yes", False: "NO", None: "-"}[c["met"]]
        print(f"{LABELS.get(name, name):<10} {goal:>12} {c['cold_s']:>7.2f}s {c['warm_median_s']:>7.2f}s  {met}", file=file)
    print(
        f"cache: {figures['cache_entries_after_cold']} entries after the cold runs, "
        f"{figures['cache_entries_after_warm']} after the warm ones ({figures['cache_mb']:.1f} MiB)",
        file=file,
    )
