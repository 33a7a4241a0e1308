"""`diffmuscle simulate`: simulate every trial of an experiment folder."""

from __future__ import annotations

import sys

from ..outputs import add_force


def register(sub) -> None:
    p = sub.add_parser(
        "simulate",
        help="simulate every trial of an experiment folder with a parameter set",
        description="Simulate every trial with its own inputs and write an experiment folder of the same format. "
        "A trial whose simulation diverges (NaN or infinite values) is refused with exit 2 and nothing is written.",
    )
    p.add_argument("--params", required=True, help="parameter JSON (format: docs/model.md, 'A parameter set'), or a fit result")
    p.add_argument(
        "--experiment", required=True, help="experiment folder with experiment.json and trial CSVs (format: docs/model.md)"
    )
    p.add_argument(
        "--out",
        required=True,
        help="output experiment folder, written atomically: a new path, or this command's earlier output (see --force)",
    )
    p.add_argument("--plant", choices=["discrete", "continuous"], help="override every load trial's plant")
    p.add_argument(
        "--n-sub",
        type=int,
        help="substeps per stimulus period of the continuous plant (default 10); only with --plant continuous "
        "(a trial's own plant gives its n_sub in experiment.json)",
    )
    add_force(p)
    p.set_defaults(run=run)


def run(args) -> int:
    from ..experiment import non_finite_samples, simulate_experiment
    from ..io import MAX_N_SUB, InputError, read_experiment, read_params, write_experiment
    from ..load import DiscreteLoad
    from ..outputs import claim_output
    from ..plant import ContinuousPlant, DiscretePlant

    if args.n_sub is not None and args.plant != "continuous":
        raise InputError("--n-sub applies to --plant continuous only (a trial's own plant gives its n_sub in experiment.json)")
    n_sub = 10 if args.n_sub is None else args.n_sub
    if not 1 <= n_sub <= MAX_N_SUB:
        raise InputError(f"--n-sub must be from 1 to {MAX_N_SUB}, got {n_sub}")

    target = claim_output(args.out, "simulate", args.force, inputs=[args.params, args.experiment])
    params = read_params(args.params)
    experiment = read_experiment(args.experiment, T_sp_s=float(params.T_sp_s))
    plant = None
    if args.plant == "discrete":
        plant = DiscretePlant()
    elif args.plant == "continuous":
        plant = ContinuousPlant(n_sub)
        for t in experiment.trials:
            if isinstance(t.load, DiscreteLoad):
                raise InputError(
                    f"{args.experiment}: trial {t.name!r}: a direct l1, l2, l3 load cannot drive the continuous plant"
                )
    out = simulate_experiment(params, experiment, plant)
    bad = non_finite_samples(out)
    if bad:
        raise InputError(_diverged_message(args, experiment, bad))
    write_experiment(target.path, out, command="simulate")
    print(f"wrote {len(out.trials)} simulated trials to {args.out}", file=sys.stderr)
    return 0


def _diverged_message(args, experiment, bad) -> str:
    """Name the trials whose simulation diverged, and the likely cause."""
    from ..experiment import trial_plant

    trials = {t.name: t for t in experiment.trials}

    def on_discrete_plant(t) -> bool:
        return t.protocol == "load" and (args.plant or trial_plant(t).kind) == "discrete"

    listed = ", ".join(f"{name!r} ({column}, sample {k})" for name, column, k in bad[:5])
    more = f" and {len(bad) - 5} more" if len(bad) > 5 else ""
    if any(on_discrete_plant(trials[name]) for name, _, _ in bad):
        hint = (
            "The discrete model is often unstable against a load (docs/model.md, 'Two plants, and why'): try --plant continuous"
        )
    else:
        hint = "Check the parameters (C_p_deg_per_Nm, f_angle, f_velocity) and those trials' loads in experiment.json"
    return (
        f"{args.params} on {args.experiment}: the simulation produced NaN or infinite values in trial(s) {listed}{more}; "
        f"nothing written. {hint}"
    )
