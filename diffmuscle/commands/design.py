"""`diffmuscle design`: an identification protocol chosen by its predicted
Fisher information (`diffmuscle.design`), written as an experiment folder."""

from __future__ import annotations

import math
import sys
import time

from ..outputs import add_force


def register(sub) -> None:
    p = sub.add_parser(
        "design",
        help="design an identification protocol by its predicted Fisher information, within a sample budget",
        description=(
            "Choose trials (isometric trains, bursts, isokinetic ramps, loaded bursts and trains, the passive sinusoid) "
            "on a grid of the rig's settings, grown by imposed sequences shaped by gradient, and how often to run each, "
            "so as to maximise log det (D), minimise the "
            "trace of the inverse (A) of the predicted information J^T J / sigma^2 of the fit's residuals, or minimise "
            "the largest ratio of a predicted variance to Methods B's at its full length (R), for one parameter guess "
            "or over truth-family draws (R: the worst draw counts). A family design keeps its submaximal trains' "
            "pulse widths at most 30 us apart, so that members it was not designed for are identified too. Writes an "
            "experiment folder (the trials as the guess predicts them: inputs for a rig, or for `diffmuscle simulate`) "
            "and design.json with the predicted standard errors next to those of Methods B. thr is not designed for "
            "(the residual is piecewise constant in it)."
        ),
    )
    p.add_argument("--budget-samples", type=int, required=True, help="the most samples the protocol may take")
    who = p.add_mutually_exclusive_group()
    who.add_argument("--guess", help="parameter JSON of the guess, or a shipped set's name (default cat_soleus_default)")
    who.add_argument("--family", action="store_true", help="average the criterion over truth-family draws (Bayesian design)")
    p.add_argument("--family-draws", type=int, default=6, help="truth-family draws with --family (default 6)")
    p.add_argument("--family-seed", type=int, default=0, help="seed of the truth-family draws (default 0)")
    p.add_argument(
        "--criterion",
        choices=["D", "A", "R"],
        default="D",
        help="D: log det; A: trace of the inverse; R (minimax ratio): the largest ratio of a predicted variance to "
        "Methods B's at its full length, over the parameters and the guesses (default D)",
    )
    p.add_argument("--free", help="comma-separated parameters to design for (default all but thr: a,tau_s,h1,...)")
    p.add_argument(
        "--noise-torque-frac", type=float, default=0.01, help="torque noise sd as a fraction of max f_angle (default 0.01)"
    )
    p.add_argument("--pulse-width-us", help="LO,HI pulse widths the stimulator allows (default 40,230)")
    p.add_argument("--angle-deg", help="LO,HI imposed angles (default 80,130)")
    p.add_argument("--ramp-speed-deg-per-s", help="LO,HI isokinetic ramp speeds (default 3,80)")
    p.add_argument("--C-deg-per-Nm", dest="C_deg_per_Nm", help="LO,HI load compliances (default 100,400)")
    p.add_argument("--zeta", help="LO,HI load damping ratios (default 1,2)")
    p.add_argument("--f-n-hz", help="LO,HI load natural frequencies (default 1,4)")
    p.add_argument("--steps", type=int, default=1500, help="gradient steps of the relaxed design (default 1500)")
    p.add_argument(
        "--refine-rounds",
        type=int,
        default=3,
        help="rounds of shaped imposed sequences: the best candidates' angle and pulse width at every sample tuned by "
        "gradient within the rig's limits, added while they beat the design (default 3; 0: the grid only)",
    )
    p.add_argument(
        "--out",
        required=True,
        help="output experiment folder, written atomically: a new path, or this command's earlier output (see --force)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    add_force(p)
    p.set_defaults(run=run)


def _range(text: str | None, option: str, default: tuple[float, float]) -> tuple[float, float]:
    from ..io import InputError

    if text is None:
        return default
    parts = text.split(",")
    try:
        lo, hi = (float(x) for x in parts)
    except ValueError:
        raise InputError(f"{option}: expected LO,HI (two numbers), got {text!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
        raise InputError(f"{option}: expected finite 0 < LO <= HI, got {text!r}")
    return lo, hi


def run(args) -> int:
    import dataclasses

    from .. import design
    from ..io import InputError, dumps_json, shipped_params, write_experiment
    from ..outputs import claim_output
    from .synth import _read_truth

    if args.budget_samples < 1:
        raise InputError(f"--budget-samples must be >= 1, got {args.budget_samples}")
    if not (math.isfinite(args.noise_torque_frac) and args.noise_torque_frac > 0):
        raise InputError(f"--noise-torque-frac must be a finite number > 0, got {args.noise_torque_frac}")
    if args.family and not 1 <= args.family_draws <= 64:
        raise InputError(f"--family-draws must be from 1 to 64, got {args.family_draws}")
    if args.family_seed < 0:
        raise InputError(f"--family-seed must be an integer >= 0, got {args.family_seed}")
    if not 1 <= args.steps <= 100000:
        raise InputError(f"--steps must be from 1 to 100000, got {args.steps}")
    if not 0 <= args.refine_rounds <= 50:
        raise InputError(f"--refine-rounds must be from 0 to 50, got {args.refine_rounds}")
    free = design.DESIGN_NAMES
    if args.free is not None:
        free = tuple(s.strip() for s in args.free.split(",") if s.strip())
        bad = sorted(set(free) - set(design.DESIGN_NAMES))
        if bad or not free:
            why = " (the residual is piecewise constant in thr)" if "thr_deg_per_s" in bad else ""
            raise InputError(
                f"--free: cannot design for {', '.join(bad) or '(nothing)'}{why}; choose from {', '.join(design.DESIGN_NAMES)}"
            )
    base = design.RigLimits()
    limits = dataclasses.replace(
        base,
        pulse_width_us=_range(args.pulse_width_us, "--pulse-width-us", base.pulse_width_us),
        angle_deg=_range(args.angle_deg, "--angle-deg", base.angle_deg),
        ramp_speed_deg_per_s=_range(args.ramp_speed_deg_per_s, "--ramp-speed-deg-per-s", base.ramp_speed_deg_per_s),
        C_deg_per_Nm=_range(args.C_deg_per_Nm, "--C-deg-per-Nm", base.C_deg_per_Nm),
        zeta=_range(args.zeta, "--zeta", base.zeta),
        f_n_hz=_range(args.f_n_hz, "--f-n-hz", base.f_n_hz),
    )

    target = claim_output(args.out, "design", args.force, inputs=[args.guess])
    t0 = time.perf_counter()

    def progress(msg: str) -> None:
        if not args.quiet:
            print(f"design [{time.perf_counter() - t0:5.1f} s] {msg}", file=sys.stderr, flush=True)

    if args.family:
        from ..truths import truth_family

        progress(f"drawing {args.family_draws} truth-family members (seed {args.family_seed})")
        guesses = truth_family(args.family_draws, seed=args.family_seed)
        reference = shipped_params()
        guess_name = f"truth family ({args.family_draws} draws, seed {args.family_seed})"
    else:
        guess_name = args.guess or "cat_soleus_default"
        guesses = [_read_truth(guess_name, "--guess")]
        reference = guesses[0]
        if guesses[0].f_velocity.kind != "dynamic":
            raise InputError(
                f"--guess {guess_name}: the design needs a dynamic velocity factor, not {guesses[0].f_velocity.kind}"
            )
    try:
        result = design.design_protocol(
            guesses,
            args.budget_samples,
            kind=args.criterion,
            free=free,
            limits=limits,
            reference=reference,
            noise_torque_frac=args.noise_torque_frac,
            steps=args.steps,
            refine_rounds=args.refine_rounds,
            progress=progress,
        )
    except ValueError as e:
        raise InputError(f"design: {e}") from None
    if result.unidentified:
        import warnings

        warnings.warn(
            f"within these rig limits the design carries no information on {', '.join(result.unidentified)} "
            "(their standard errors are null in design.json)",
            stacklevel=1,
        )
    experiment = design.design_experiment(result, reference)
    summary = dict(result.to_dict(), guess=guess_name, rig_limits=dataclasses.asdict(limits))
    with target.folder() as tmp:
        write_experiment(tmp / "experiment", experiment)
        (tmp / "design.json").write_text(dumps_json(summary) + "\n")
    if not args.quiet:
        print(_table(result), file=sys.stderr)
        print(f"wrote {len(experiment.trials)} trials ({result.n_samples} samples) to {args.out}", file=sys.stderr)
    return 0


def _table(result) -> str:
    lines = [f"{'parameter':<24} {'design':>10} {'Methods B':>10} {'B at budget':>12}"]
    for lab in result.labels:
        se, b, b2 = result.predicted_se[lab], result.methods_b_se[lab], result.methods_b_se_at_budget[lab]
        lines.append(f"{lab:<24} {se:>10.3g} {b:>10.3g} {b2:>12.3g}")
    lines.append(f"predicted standard errors: design {result.n_samples} samples, Methods B {result.methods_b_n_samples}")
    return "\n".join(lines)
