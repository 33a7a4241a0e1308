"""`diffmuscle fit`: identify the model's parameters from an experiment folder."""

from __future__ import annotations

import math
import os
import sys
import warnings

from ..outputs import add_force

MAX_STARTS = 1000  # --starts


def register(sub) -> None:
    p = sub.add_parser(
        "fit",
        help="fit the model's parameters to an experiment folder (gradient or classical)",
        description="Identify the parameters from an experiment folder (format: docs/model.md) and write them with "
        "a fit block (loss, iterations, standard errors, thr interval). Prints the table of values and standard "
        "errors on stdout. Several folders of one layout are fitted together as one batch. Exit 1 when the "
        "gradient fit stops before it converges (its result is still written).",
    )
    p.add_argument(
        "experiment",
        metavar="DIR",
        nargs="+",
        help="experiment folder with experiment.json and trial CSVs (format: docs/model.md); several folders of one "
        "layout are fitted together as one batch (the dynamic teacher fit) and --out is then a folder with one "
        "DIR-name.json each",
    )
    p.add_argument(
        "--out",
        required=True,
        help="parameter JSON to write (with several DIR: a folder of them), with its fit block, atomically: a new path, "
        "or an earlier output of this "
        "command (a parameter file whose fit block has method gradient or classical; see --force)",
    )
    p.add_argument(
        "--method", choices=["gradient", "classical"], default="gradient", help="gradient fit (default) or the paper's procedure"
    )
    p.add_argument(
        "--velocity",
        choices=["dynamic", "two_line", "piecewise"],
        default="dynamic",
        help="velocity factor to fit (default dynamic, eq. 19; piecewise: a free-form static curve, its knots "
        "from the recorded velocities; the gradient method only)",
    )
    p.add_argument(
        "--init",
        help="start from this parameter JSON (default: the classical estimate). The fit keeps its recruitment "
        "pulse-width knots and fits u at them, so they must span the recorded pulse widths: a start whose knots lie "
        "far outside them (no recorded width within the knots, or the widths reaching beyond an end knot by more "
        "than half the knots' span: identify.checks.FAR_BEYOND_SPAN) is refused (exit 2); one slightly outside, or "
        "any start when "
        "--free leaves out recruitment, gets a warning",
    )
    p.add_argument(
        "--free",
        help="comma-separated free parameters (default all that apply to --velocity): a,tau_s,h1,h2_s_per_deg,"
        "h3_s_per_deg,thr_deg_per_s,M_p0_Nm,C_p_deg_per_Nm,f_angle,recruitment, and f_velocity (a piecewise "
        "factor's knot values)",
    )
    p.add_argument(
        "--objective",
        choices=["teacher", "output_error"],
        default="teacher",
        help="teacher forcing on the recorded angles (default) or free simulation of load trials",
    )
    p.add_argument(
        "--angle-noise-deg",
        type=float,
        help="angle noise sd of the load trials for the error bars, deg > 0 (default: the experiment's "
        "angle_noise_deg, as diffmuscle import records it, else estimated from the angles)",
    )
    p.add_argument("--starts", type=int, default=1, help=f"number of starts, 1 to {MAX_STARTS} (multi-start; default 1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the extra starts' perturbations")
    p.add_argument("--max-iter", type=int, default=3000, help="L-BFGS steps per phase, >= 1 (default 3000)")
    p.add_argument("--drop-nan", action="store_true", help="mask NaN or missing samples instead of failing")
    p.add_argument("--quiet", action="store_true", help="no notes or progress on stderr (warnings and errors still print)")
    add_force(p)
    p.set_defaults(run=run)


def _fmt(x) -> str:
    if isinstance(x, str):
        return x
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.6g}"


def _table(params, se: dict) -> str:
    """A table of values and standard errors (the field names of docs/model.md)."""
    import numpy as np

    fv = params.f_velocity
    rows = [("a", float(params.a), se.get("a"))]
    unused = {"h3_s_per_deg"} if hasattr(fv, "tau_s") else set()  # the dynamic factor keeps h3 for reference only
    for name in ("h1", "h2_s_per_deg", "h3_s_per_deg", "tau_s", "thr_deg_per_s"):
        val = getattr(fv, name, None)
        if val is not None:
            rows.append((name, float(val), "not used" if name in unused else se.get(name)))
    rows.append(("M_p0_Nm", float(params.passive.M_p0_Nm), se.get("M_p0_Nm")))
    rows.append(("C_p_deg_per_Nm", float(params.passive.C_p_deg_per_Nm), se.get("C_p_deg_per_Nm")))
    fa_se = se.get("f_angle.torque_Nm") or [None] * len(params.f_angle.torque_Nm)
    # host copies: iterating over a device array slices it by one compiled program per row
    for ang, tq, s in zip(np.asarray(params.f_angle.angle_deg), np.asarray(params.f_angle.torque_Nm), fa_se, strict=False):
        rows.append((f"f_angle.torque_Nm @ {float(ang):g} deg", float(tq), s))
    rc_se = se.get("recruitment.u") or [None] * len(params.recruitment.u)
    for pw, u, s in zip(np.asarray(params.recruitment.pulse_width_us), np.asarray(params.recruitment.u), rc_se, strict=False):
        rows.append((f"recruitment.u @ {float(pw):g} us", float(u), s))
    width = max(len(r[0]) for r in rows)
    lines = [f"{'parameter':<{width}}  {'value':>12}  {'std. error':>12}"]
    lines += [f"{n:<{width}}  {_fmt(v):>12}  {_fmt(s):>12}" for n, v, s in rows]
    return "\n".join(lines)


_RUNAWAY_HINT = (
    "A parameter that the experiment does not identify can run away (C_p without a passive sinusoid, say): hold it "
    "(--free without it, its value from --init), or add the protocol that identifies it"
)


def _non_finite(params, method: str) -> str | None:
    """Why a fit's parameters cannot be written (its first NaN or infinite
    parameter named), without what to do (`_RUNAWAY_HINT`); None where all
    are finite."""
    import jax
    import numpy as np

    for path, leaf in jax.tree_util.tree_leaves_with_path(params):
        if not np.all(np.isfinite(np.asarray(leaf, dtype=float))):
            return f"the {method} fit produced a non-finite {jax.tree_util.keystr(path).lstrip('.')}"
    return None


def _unwritable(params, method: str) -> str | None:
    """Why a fit's parameters cannot be written, without what to do
    (`_RUNAWAY_HINT`); None where they can.

    A non-finite parameter is named first (`_non_finite`); then the set,
    serialised as it would be written, is read back by the very validation
    that `simulate`, `control` and `fit --init` read a parameter file with
    (`io.params_from_dict`), so that `fit` never writes a file its own
    readers refuse (a fit can leave the limits when the data do not
    identify a parameter: h3 at -149 s/deg from one load trial, decreasing
    recruitment knots from noise)."""
    from ..io import InputError, params_from_dict, params_to_dict

    why = _non_finite(params, method)
    if why is not None:
        return why
    try:
        params_from_dict(params_to_dict(params), f"the {method} fit's result")
    except InputError as e:
        return f"{e}: a parameter file the readers (simulate, control, fit --init) refuse, so the data do not identify it"
    return None


def _refuse_unwritable(params, method: str) -> None:
    """InputError saying why the fit's parameters cannot be written (`_unwritable`); nothing is written."""
    from ..io import InputError

    why = _unwritable(params, method)
    if why is not None:
        raise InputError(f"{why}; nothing written. {_RUNAWAY_HINT}")


def _check_start_knots(args, init, experiment, free) -> None:
    """Refuse or warn about a start whose recruitment knots do not span the
    recorded pulse widths (see --init and `identify.checks`)."""
    from ..identify.checks import recruitment_knots_problem
    from ..io import InputError

    problem = recruitment_knots_problem(init.recruitment, experiment)
    if problem is None:
        return
    severity, sentence = problem
    fixed = free is not None and "recruitment" not in free
    if severity == "far" and not fixed:
        raise InputError(f"--init {args.init}: {sentence}; nothing fitted")
    note = "; recruitment is not in --free, so the curve is used as given" if fixed else ""
    warnings.warn(f"--init {args.init}: {sentence}{note}", stacklevel=2)


def _result_names(dirs) -> list[str]:
    """One result file name per experiment folder: its base name + .json, unique."""
    from ..io import InputError

    names, seen = [], {}
    for d in dirs:
        base = os.path.basename(os.path.normpath(d)) or "experiment"
        name = f"{base}.json"
        if name in seen:
            raise InputError(f"experiment folders {seen[name]} and {d} have the same name {base!r}: their results would collide")
        seen[name] = d
        names.append(name)
    return names


def _check_options(args, gradient) -> list[str] | None:
    from ..io import InputError

    free = None
    if args.free:
        free = [s.strip() for s in args.free.split(",") if s.strip()]
        unknown = sorted(set(free) - set(gradient.FREE_NAMES))
        if unknown:
            raise InputError(f"--free: unknown parameter(s) {', '.join(unknown)}; choose from {', '.join(gradient.FREE_NAMES)}")
    if not 1 <= args.starts <= MAX_STARTS:  # each start is a whole fit: 1e20 of them never end
        raise InputError(f"--starts must be from 1 to {MAX_STARTS}, got {args.starts}")
    if args.seed < 0:  # numpy's own message named no option
        raise InputError(f"--seed must be an integer >= 0, got {args.seed}")
    if args.max_iter < 1:  # 0 or less would take no step and report "not converged"
        raise InputError(f"--max-iter must be >= 1, got {args.max_iter}")
    if args.angle_noise_deg is not None and not (math.isfinite(args.angle_noise_deg) and args.angle_noise_deg > 0):
        raise InputError(f"--angle-noise-deg must be a finite number > 0, got {args.angle_noise_deg}")
    return free


def _classical(args, experiment, source, gradient):
    """The paper's procedure on one experiment: ``(params, fit block, notes)``."""
    from ..identify.classical import classical_fit

    res = classical_fit(experiment, velocity=args.velocity, allow_missing=True, drop_nan=args.drop_nan)
    data = gradient.pack_experiment(experiment, drop_nan=args.drop_nan, source=f"{source}: ")
    value = float(gradient.loss_exact(res.params, data))
    block = {
        "method": "classical",
        "loss": value if math.isfinite(value) else None,
        "iterations": 0,
        "converged": True,
        "standard_errors": {},
        "notes": list(res.notes),
    }
    fv = res.params.f_velocity
    if getattr(fv, "thr_deg_per_s", None) is not None:
        v = gradient.recorded_velocities(data, experiment.T_sp_s)
        lo, hi = gradient.velocity_gap(v, float(fv.thr_deg_per_s))
        block["thr_interval_deg_per_s"] = [lo if math.isfinite(lo) else 0.0, hi]
    _refuse_unwritable(res.params, "classical")
    return res.params, block, res.notes


def _outcome(result) -> str:
    """The fit's stopping message, led by "not converged" where the fit did
    not converge: a fit that stopped on ftol with a large gradient is
    ``converged=False`` (exit 1) while its message ("stopped: relative loss
    decrease below ftol ...") reads like a converged run's."""
    message = result.message
    if result.converged or message.startswith(("not converged", "diverged")):
        return message
    return f"not converged: {message}; the loss stopped falling with the gradient still far above its tolerance"


def _report(result, label: str | None) -> None:
    if label is not None:
        print(f"== {label}")
    print(_table(result.params, result.standard_errors))
    if result.thr_interval_deg_per_s is not None:
        lo, hi = result.thr_interval_deg_per_s
        if "thr_deg_per_s" in result.standard_errors:
            print(f"thr_deg_per_s 95 % interval (likelihood ratio, errors in variables): [{_fmt(lo)}, {_fmt(hi)}] deg/s")
        else:
            print(
                f"thr_deg_per_s lies in [{_fmt(lo)}, {_fmt(hi)}] deg/s, between recorded velocities "
                "(the loss cannot place it closer)"
            )
    if result.angle_noise_deg is not None:
        print(f"load-trial angle noise sd {result.angle_noise_deg:.4g} deg ({result.angle_noise_source})")
    print(f"loss {result.loss:.6g}, {result.iterations} iterations, {_outcome(result)}")
    for w in result.warnings:
        print(f"diffmuscle fit: warning: {w}{'' if label is None else f' ({label})'}", file=sys.stderr)


def run(args) -> int:
    from ..identify import fit as gradient
    from ..io import InputError, read_experiment, read_params, write_params
    from ..outputs import claim_output

    dirs = list(args.experiment)
    several = len(dirs) > 1
    # checked before the fit runs: a refused --out costs nothing
    target = claim_output(args.out, "fit", args.force, kind="folder" if several else "file", inputs=[*dirs, args.init])
    names = _result_names(dirs) if several else None
    init = read_params(args.init) if args.init else None
    T_sp = None if init is None else float(init.T_sp_s)
    experiments = [read_experiment(d, T_sp_s=T_sp, allow_nan=args.drop_nan) for d in dirs]
    free = _check_options(args, gradient)
    from ..identify.checks import duplicated_trials_problem, shared_pulse_width_problem

    warned: dict[str, set[str]] = {}  # per experiment, the problems said as warnings: no note repeats one
    for d, experiment in zip(dirs, experiments, strict=True):
        for problem in (shared_pulse_width_problem(experiment), duplicated_trials_problem(experiment)):
            if problem is not None:
                warnings.warn(f"{d}: {problem}", stacklevel=2)
                warned.setdefault(d, set()).add(problem)

    if args.method == "classical":
        outputs = []
        for d, experiment in zip(dirs, experiments, strict=True):
            params, block, notes = _classical(args, experiment, d, gradient)
            outputs.append((params, block))
            if several:
                print(f"== {d}")
            print(_table(params, {}))
            if not args.quiet:
                for note in notes:
                    if not any(note.endswith(problem) for problem in warned.get(d, ())):
                        print(f"note: {note}", file=sys.stderr)
        _write(target, names, outputs, write_params)
        if not args.quiet:
            print(f"wrote {args.out} (classical)", file=sys.stderr)
        return 0

    if init is not None:
        for experiment in experiments:
            _check_start_knots(args, init, experiment, free)
    try:
        results = gradient.fit_many(
            experiments,
            [init] * len(experiments),
            velocity=args.velocity,
            free=free,
            method=args.objective,
            drop_nan=args.drop_nan,
            angle_noise_deg=args.angle_noise_deg,
            n_starts=args.starts,
            seed=args.seed,
            max_iter=args.max_iter,
            quiet=args.quiet,
        )
    except InputError as e:
        raise InputError(f"{dirs[0] if not several else ', '.join(dirs)}: {e}") from None
    if not several:
        _refuse_unwritable(results[0].params, "gradient")
    # several experiments: one that ran away costs only its own result, named (exit 2); the others are written
    failed = {i: f"{why}. {_RUNAWAY_HINT}" for i, r in enumerate(results) if (why := _unwritable(r.params, "gradient"))}
    if len(failed) == len(results):
        first = next(iter(failed))
        raise InputError(f"nothing written: every fit ran away ({', '.join(dirs)}); {dirs[first]}: {failed[first]}")
    good = [i for i in range(len(results)) if i not in failed]
    _write(
        target,
        None if names is None else [names[i] for i in good],
        [(results[i].params, results[i].fit_block()) for i in good],
        write_params,
    )
    for i in good:
        _report(results[i], dirs[i] if several else None)
    for i, why in failed.items():
        print(f"diffmuscle fit: error: {dirs[i]}: {why}; no {names[i]} written", file=sys.stderr)
    if not args.quiet:
        print(f"wrote {args.out}" + (f" ({len(good)} of {len(results)} experiments)" if failed else ""), file=sys.stderr)
    if failed:
        return 2
    return 0 if all(r.converged for r in results) else 1


def _write(target, names, outputs, write_params) -> None:
    """One parameter file (`names` None), or a folder of them written atomically as a whole."""
    if names is None:
        params, block = outputs[0]
        write_params(target.path, params, fit=block)
        return
    with target.folder() as tmp:
        for name, (params, block) in zip(names, outputs, strict=True):
            write_params(tmp / name, params, fit=block)
