"""`diffmuscle bench design`: a designed protocol against Methods B, by real fits.

For each of `--truths` family members (seed `--truth-seed`) a pilot guess is
the member perturbed in its unconstrained coordinates, thr at 10.5 deg/s
(`bench.fit.perturbed_start`). The design (`design.design_protocol`,
criterion R by default: the largest ratio of a predicted variance to
Methods B's at its full length) at `--budget-frac` of Methods B's samples
is, with ``--mode guess`` (the default), designed for that guess; with
``--mode family``, one design over `--draws` other family members (seed
`--design-seed`) serves every member. For each of `--seeds` noise seeds
both protocols are synthesised from the member (the same noise model,
`protocols.add_noise`, noise seeds ``1000*i + 0 .. seeds-1`` for member i)
and fitted from the guess with the angle noise sd given, each protocol's
seeds as one `identify.fit.fit_many` batch.

Printed per parameter, for both protocols: the measured sd of the error
(estimate - truth), pooled over the members (the root mean square of each
member's sample sd, so that the members' different truths are not spread);
the predicted standard error (the root mean square over the members of
``sqrt(diag(I^-1))`` at each member, `design.trial_information`); measured
over predicted (the pooled sd of the errors in units of each member's
prediction); the design's measured sd over Methods B's, and the same
predicted. With ``m`` members of ``s`` seeds an sd is uncertain by about
``1/sqrt(2*m*(s-1))`` (relative), printed; a ratio of two independent sds by
sqrt(2) times that. Goals: the design's measured sd and root mean square
error (bias included: thr, found in one velocity gap from every seed, can
have sd 0 and a large error) no larger than Methods B's for every
parameter; measured within 20 % of predicted. thr has no
prediction (the design does not target it).
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np


def add_arguments(p) -> None:
    p.add_argument("--truths", type=int, default=3, help="truth-family members to fit (default 3)")
    p.add_argument("--seeds", type=int, default=5, help="noise seeds per member (default 5)")
    p.add_argument(
        "--mode", choices=["guess", "family"], default="guess", help="design per member's pilot guess, or one family design"
    )
    p.add_argument("--draws", type=int, default=6, help="family draws the design averages over with --mode family (default 6)")
    p.add_argument("--truth-seed", type=int, default=101, help="seed of the fitted members (default 101)")
    p.add_argument("--design-seed", type=int, default=0, help="seed of the design's draws (default 0)")
    p.add_argument("--budget-frac", type=float, default=0.5, help="the design's budget / Methods B's samples (default 0.5)")
    p.add_argument(
        "--criterion",
        choices=["R", "D", "A"],
        default="R",
        help="design criterion: R minimax ratio to Methods B's variances (default), D log det, A trace",
    )
    p.add_argument(
        "--units",
        choices=["guess", "methods_b"],
        default=None,
        help="the criterion's units (default methods_b for R, else guess)",
    )
    p.add_argument("--noise-angle-deg", type=float, default=0.0, help="angle noise sd of load trials, deg (default 0)")
    p.add_argument("--noise-torque-frac", type=float, default=0.01, help="torque noise sd / max f_angle (default 0.01)")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")


def _check(args) -> None:
    from ..io import InputError

    for name in ("truths", "seeds", "draws"):
        if not 1 <= getattr(args, name) <= 100:
            raise InputError(f"--{name} must be from 1 to 100, got {getattr(args, name)}")
    if not 0 < args.budget_frac <= 2:
        raise InputError(f"--budget-frac must be in (0, 2], got {args.budget_frac}")
    if not (math.isfinite(args.noise_angle_deg) and args.noise_angle_deg >= 0):
        raise InputError(f"--noise-angle-deg must be a finite number >= 0, got {args.noise_angle_deg}")
    if not (math.isfinite(args.noise_torque_frac) and args.noise_torque_frac > 0):
        raise InputError(f"--noise-torque-frac must be a finite number > 0, got {args.noise_torque_frac}")


def run(args) -> dict:
    from .. import design, protocols, truths
    from ..identify.fit import fit_many
    from ..io import shipped_params
    from .fit import perturbed_start

    _check(args)
    t0 = time.perf_counter()

    def say(msg: str) -> None:
        if not args.quiet:
            print(f"bench design [{time.perf_counter() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True)

    reference = shipped_params()
    n_b = sum(t.n_samples for t in protocols.identification_experiment(reference).trials)
    budget = int(round(args.budget_frac * n_b))
    units = args.units or ("methods_b" if args.criterion == "R" else "guess")
    opts = dict(kind=args.criterion, units=units, noise_torque_frac=args.noise_torque_frac)
    if args.mode == "family":
        say(f"designing for {args.draws} family draws, budget {budget} samples (Methods B: {n_b})")
        family_result = design.design_protocol(
            truths.truth_family(args.draws, seed=args.design_seed), budget, reference=reference, **opts
        )
    free = design.DESIGN_NAMES
    members = truths.truth_family(args.truths, seed=args.truth_seed)
    designs = []
    # per protocol and member: errors (seeds, p+1) and predicted standard errors (p,)
    err = {"design": [], "methods_b": []}
    pred = {"design": [], "methods_b": []}
    converged = {"design": 0, "methods_b": 0}
    fit_s = 0.0
    for i, truth in enumerate(members):
        start = perturbed_start(truth, 1000 + i)
        if args.mode == "family":
            result = family_result
        else:
            say(f"member {i + 1}/{len(members)}: designing for its pilot guess, budget {budget} samples (Methods B: {n_b})")
            result = design.design_protocol([start], budget, **opts)
        designs.append(result)
        labels = list(result.labels) + ["thr_deg_per_s"]
        n_samples = {"design": result.n_samples, "methods_b": n_b}
        sigma = args.noise_torque_frac * protocols.max_isometric_torque_Nm(truth)
        noise_free = {"design": design.design_experiment(result, truth), "methods_b": protocols.identification_experiment(truth)}
        for key, exp in noise_free.items():
            pred[key].append(
                design.predicted_standard_errors(design.trial_information(truth, exp.trials, free, sigma).sum(axis=0))
            )
        true_vec = np.append(np.asarray(design.parameter_vector(truth, free)), float(truth.f_velocity.thr_deg_per_s))
        noise = dict(noise_angle_deg=args.noise_angle_deg, noise_torque_frac=args.noise_torque_frac)
        # a seed of its own per member: the same seed would draw the same noise for same-shaped trials
        seeds = [1000 * i + s for s in range(args.seeds)]
        noisy = {
            "design": [design.design_experiment(result, truth, seed=s, **noise) for s in seeds],
            "methods_b": [protocols.identification_experiment(truth, seed=s, **noise) for s in seeds],
        }
        t1 = time.perf_counter()
        # one call: fit_many batches each protocol's seeds (one layout each)
        fits = fit_many(
            noisy["design"] + noisy["methods_b"], [start] * (2 * len(seeds)), angle_noise_deg=args.noise_angle_deg, quiet=True
        )
        fit_s += time.perf_counter() - t1
        for key, rs in (("design", fits[: len(seeds)]), ("methods_b", fits[len(seeds) :])):
            converged[key] += sum(int(r.converged) for r in rs)
            est = [
                np.append(np.asarray(design.parameter_vector(r.params, free)), float(r.params.f_velocity.thr_deg_per_s))
                for r in rs
            ]
            err[key].append(np.asarray(est) - true_vec)
        say(f"member {i + 1}/{len(members)}: {2 * len(seeds)} fits")
    n_fits = len(members) * args.seeds
    rows = _rows(labels, len(result.labels), err, pred)
    figures = {
        "budget_samples": budget,
        "n_samples": n_samples,
        "n_fits_each": n_fits,
        "converged": converged,
        "fit_seconds_mean": fit_s / (2 * n_fits),
        "sd_relative_standard_error": 1.0 / math.sqrt(2.0 * len(members) * max(args.seeds - 1, 1)),
        "noise_angle_deg": args.noise_angle_deg,
        "noise_torque_frac": args.noise_torque_frac,
        "mode": args.mode,
        "criterion": args.criterion,
        "units": units,
        "predicted_max_se_ratio": [d.criterion.get("max_se_ratio") for d in designs],
        "design_trials": [
            [dict(s.to_dict(), repetitions=r) for s, r in zip(d.specs, d.repetitions, strict=True)] for d in designs
        ],
        "design_samples": [d.n_samples for d in designs],
        "parameters": rows,
        "goal_no_worse_all": all(r["design_no_worse"] for r in rows),
        "goal_prediction_within_20pct": {
            key: all(abs(r[f"{key}_measured_over_predicted"] - 1) <= 0.2 for r in rows if f"{key}_predicted_se" in r)
            for key in ("design", "methods_b")
        },
        "seconds": time.perf_counter() - t0,
    }
    if not args.quiet:
        _print(figures, file=sys.stderr if args.json else sys.stdout)
    return figures


def _rows(labels, n_predicted, err, pred) -> list[dict]:
    """Per parameter: the measured spread of each protocol's errors, pooled over
    the members (the root mean square of each member's sample sd, ddof 1: the
    members' different truths do not count as spread), the predicted standard
    error (root mean square over the members), their ratio (the pooled sd of
    the errors divided by each member's own prediction), the root mean square
    error (bias included), and the design's measured sd and root mean square
    error over Methods B's; "no worse" is both no larger."""
    rows = []
    for j, lab in enumerate(labels):
        row = {"parameter": lab}
        for key in ("design", "methods_b"):
            e = np.stack([m[:, j] for m in err[key]])  # (members, seeds)
            row[f"{key}_sd_error"] = float(np.sqrt(np.mean(np.var(e, axis=1, ddof=1))))
            row[f"{key}_rms_error"] = float(np.sqrt(np.mean(e**2)))
            row[f"{key}_mean_error"] = float(np.mean(e))
            if j < n_predicted:
                p = np.asarray(pred[key])[:, j]
                row[f"{key}_predicted_se"] = float(np.sqrt(np.mean(p**2)))
                z = e / p[:, None]
                row[f"{key}_measured_over_predicted"] = float(np.sqrt(np.mean(np.var(z, axis=1, ddof=1))))
        # thr may be estimated at the same value from every seed (the same velocity gap): its sd is
        # then 0 whatever its error, so "no worse" asks for the root mean square error too
        b_sd, b_rms = row["methods_b_sd_error"], row["methods_b_rms_error"]
        row["design_over_methods_b"] = row["design_sd_error"] / b_sd if b_sd > 0 else None
        row["design_rms_over_methods_b"] = row["design_rms_error"] / b_rms if b_rms > 0 else None
        row["design_no_worse"] = row["design_sd_error"] <= b_sd and row["design_rms_error"] <= b_rms
        if j < n_predicted:
            row["predicted_design_over_methods_b"] = row["design_predicted_se"] / row["methods_b_predicted_se"]
        rows.append(row)
    return rows


def _print(f: dict, file) -> None:
    print(
        f"bench design ({f['mode']}, {f['criterion']}): {f['n_fits_each']} fits each; design {f['n_samples']['design']} samples, "
        f"Methods B {f['n_samples']['methods_b']}; noise angle {f['noise_angle_deg']:g} deg, torque {f['noise_torque_frac']:g}",
        file=file,
    )
    print(
        f"{'parameter':<22} {'sd err D':>10} {'pred D':>10} {'D/pred':>7} {'sd err B':>10} {'pred B':>10} {'B/pred':>7} "
        f"{'D/B':>6} {'pred':>6} {'rms D/B':>7}  D<=B",
        file=file,
    )
    for r in f["parameters"]:
        print(
            f"{r['parameter']:<22} {_cell(r, 'design_sd_error', '10.3g')} {_cell(r, 'design_predicted_se', '>10.3g')} "
            f"{_cell(r, 'design_measured_over_predicted', '>7.2f')} {_cell(r, 'methods_b_sd_error', '10.3g')} "
            f"{_cell(r, 'methods_b_predicted_se', '>10.3g')} {_cell(r, 'methods_b_measured_over_predicted', '>7.2f')} "
            f"{_cell(r, 'design_over_methods_b', '>6.2f')} {_cell(r, 'predicted_design_over_methods_b', '>6.2f')} "
            f"{_cell(r, 'design_rms_over_methods_b', '>7.2f')}  "
            f"{'yes' if r['design_no_worse'] else 'NO'}",
            file=file,
        )
    conv, n, secs, goal = f["converged"], f["n_fits_each"], f["fit_seconds_mean"], f["goal_prediction_within_20pct"]
    print(
        f"converged: design {conv['design']}/{n}, Methods B {conv['methods_b']}/{n}; "
        f"mean fit {secs:.1f} s (batched); an sd's relative standard error {f['sd_relative_standard_error']:.2f}; "
        f"goals: no worse everywhere {'yes' if f['goal_no_worse_all'] else 'NO'}, "
        f"prediction within 20 % (design/B) {goal['design']}/{goal['methods_b']}",
        file=file,
    )


def _cell(row: dict, key: str, fmt: str) -> str:
    v = row.get(key)
    width = "".join(c for c in fmt.lstrip("<>^").split(".")[0] if c.isdigit())
    return format(v, fmt) if v is not None else format("-", f">{width or 1}")
