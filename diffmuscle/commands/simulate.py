"""`diffmuscle simulate`: simulate every trial of an experiment folder."""

from __future__ import annotations

import sys

from ..outputs import add_force


def register(sub) -> None:
    p = sub.add_parser("simulate", help="simulate every trial of an experiment folder with a parameter set")
    p.add_argument("--params", required=True, help="parameter JSON (MODEL.md format)")
    p.add_argument("--experiment", required=True, help="experiment folder with experiment.json and trial CSVs")
    p.add_argument(
        "--out",
        required=True,
        help="output experiment folder, written atomically: a new path, or this command's earlier output (see --force)",
    )
    p.add_argument("--plant", choices=["discrete", "continuous"], help="override every load trial's plant")
    p.add_argument("--n-sub", type=int, default=10, help="substeps per stimulus period for the continuous plant (default 10)")
    add_force(p)
    p.set_defaults(run=run)


def run(args) -> int:
    from ..experiment import simulate_experiment
    from ..io import InputError, read_experiment, read_params, write_experiment
    from ..outputs import claim_output
    from ..plant import ContinuousPlant, DiscretePlant

    target = claim_output(args.out, "simulate", args.force, inputs=[args.params, args.experiment])
    params = read_params(args.params)
    experiment = read_experiment(args.experiment, T_sp_s=float(params.T_sp_s))
    plant = None
    if args.plant == "discrete":
        plant = DiscretePlant()
    elif args.plant == "continuous":
        if args.n_sub < 1:
            raise InputError(f"--n-sub must be >= 1, got {args.n_sub}")
        plant = ContinuousPlant(args.n_sub)
        for t in experiment.trials:
            if t.load is not None and "l1" in t.load:
                raise InputError(
                    f"{args.experiment}: trial {t.name!r}: a direct l1, l2, l3 load cannot drive the continuous plant"
                )
    out = simulate_experiment(params, experiment, plant)
    write_experiment(target.path, out, command="simulate")
    print(f"wrote {len(out.trials)} simulated trials to {args.out}", file=sys.stderr)
    return 0
