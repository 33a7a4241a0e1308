"""`diffmuscle synth`: write a synthetic identification experiment (Methods B)
simulated from a known parameter set, with optional measurement noise."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

from ..outputs import add_force


def register(sub) -> None:
    p = sub.add_parser(
        "synth",
        help="write a synthetic identification experiment (the paper's Methods B protocols) from a known truth",
        description=(
            "Simulate the paper's identification protocol from a parameter set: isometric trains, a passive sinusoid, "
            "isometric bursts, isokinetic ramps, loaded bursts and loaded trains. Load trials run on the continuous "
            "plant; their torque is the model's torque from the recorded angle (teacher forcing) unless "
            "--torque-source plant. Angle noise is added to load trials only (imposed angles are exact)."
        ),
    )
    p.add_argument(
        "--truth",
        required=True,
        help="parameter JSON (format: docs/model.md), or the name of a shipped set (e.g. cat_soleus_default)",
    )
    p.add_argument(
        "--out",
        required=True,
        help="output experiment folder, written atomically: a new path, or this command's earlier output (see --force)",
    )
    p.add_argument("--noise-angle-deg", type=float, default=0.0, help="sd of the angle noise on load trials, deg (default 0)")
    p.add_argument(
        "--noise-torque-frac", type=float, default=0.0, help="sd of the torque noise as a fraction of max f_angle (default 0)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of numpy.random.default_rng for the noise (default 0)")
    p.add_argument("--n-sub", type=int, default=10, help="continuous-plant substeps per stimulus period (default 10)")
    p.add_argument("--torque-source", choices=["model", "plant"], default="model", help="torque of load trials (default model)")
    p.add_argument(
        "--design",
        help="a folder written by `diffmuscle design`: synthesise its designed protocol instead of Methods B",
    )
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    add_force(p)
    p.set_defaults(run=run)


def _read_truth(spec: str, option: str = "--truth"):
    """A parameter set from a JSON file or a shipped set's name; errors name `option`."""
    from ..io import InputError, read_params, shipped_params

    path = Path(spec)
    if path.exists() or path.suffix == ".json" or "/" in spec:
        return read_params(path)
    try:
        return shipped_params(spec)
    except InputError:
        raise InputError(f"{option} {spec}: no such file, and no shipped parameter set of that name") from None


def run(args) -> int:
    from ..io import MAX_N_SUB, InputError
    from ..outputs import claim_output
    from ..protocols import identification_experiment

    # not (x >= 0): NaN fails every comparison
    if not (math.isfinite(args.noise_angle_deg) and args.noise_angle_deg >= 0):
        raise InputError(f"--noise-angle-deg must be a finite number >= 0, got {args.noise_angle_deg}")
    if not (math.isfinite(args.noise_torque_frac) and args.noise_torque_frac >= 0):
        raise InputError(f"--noise-torque-frac must be a finite number >= 0, got {args.noise_torque_frac}")
    if not 1 <= args.n_sub <= MAX_N_SUB:
        raise InputError(f"--n-sub must be from 1 to {MAX_N_SUB}, got {args.n_sub}")
    if args.seed < 0:  # numpy's own message named no option
        raise InputError(f"--seed must be an integer >= 0, got {args.seed}")

    target = claim_output(args.out, "synth", args.force, inputs=[args.truth, args.design])
    truth = _read_truth(args.truth)
    t0 = time.perf_counter()

    def progress(msg: str) -> None:
        if not args.quiet:
            print(f"synth [{time.perf_counter() - t0:5.1f} s] {msg}", file=sys.stderr, flush=True)

    if args.design is not None:
        return _run_design(args, target, truth, progress)
    try:
        experiment = identification_experiment(
            truth,
            noise_angle_deg=args.noise_angle_deg,
            noise_torque_frac=args.noise_torque_frac,
            seed=args.seed,
            n_sub=args.n_sub,
            torque_source=args.torque_source,
            progress=progress,
        )
    except ValueError as e:
        raise InputError(f"{args.truth}: {e}") from None
    _write(args, target, experiment)
    return 0


def _write(args, target, experiment) -> None:
    from ..experiment import non_finite_samples
    from ..io import InputError, write_experiment

    bad = non_finite_samples(experiment)
    if bad:
        listed = ", ".join(f"{name!r} ({column}, sample {k})" for name, column, k in bad[:5])
        raise InputError(f"{args.truth}: the simulation produced NaN or infinite values in trial(s) {listed}; nothing written")
    write_experiment(target.path, experiment, command="synth")
    n = sum(t.n_samples for t in experiment.trials)
    if not args.quiet:
        print(f"wrote {len(experiment.trials)} trials ({n} samples) to {args.out}", file=sys.stderr)


def _run_design(args, target, truth, progress) -> int:
    """Synthesise the protocol of a `diffmuscle design` folder (its design.json)."""
    from ..design import design_experiment, specs_from_dict
    from ..io import InputError, read_json

    if args.n_sub != 10 or args.torque_source != "model":
        raise InputError("--design: the designed trials use n_sub 10 and the model's torque; leave --n-sub and --torque-source")
    path = Path(args.design) / "design.json"
    summary = read_json(path, "a design.json file")
    try:
        specs_from_dict(summary, str(path), truth)  # every trial checked before the first is simulated
        progress(f"designed protocol from {path}")
        experiment = design_experiment(
            summary, truth, noise_angle_deg=args.noise_angle_deg, noise_torque_frac=args.noise_torque_frac, seed=args.seed
        )
    except ValueError as e:
        raise InputError(str(e) if str(e).startswith(str(path)) else f"{path}: {e}") from None
    if not experiment.trials:
        raise InputError(f"{path}: every designed trial has 0 repetitions; nothing to synthesise")
    _write(args, target, experiment)
    return 0
