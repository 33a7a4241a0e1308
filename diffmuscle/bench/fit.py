"""`diffmuscle bench fit`: the gradient fit against scipy least_squares.

Both fit the standard synthetic experiment (`protocols.identification_experiment`
of the shipped ``cat_soleus_default`` truth, noise-free unless told) from the
same start: the truth with its unconstrained coordinates perturbed by
N(0, 0.1^2) (seeded) and thr moved to 10.5 deg/s (outside its gap). The
baseline is `scipy.optimize.least_squares` (trf, 2-point finite-difference
Jacobian) on a vectorised NumPy implementation of the same teacher-forcing
residuals (a loop over samples, vectorised over trials) in the same
unconstrained coordinates. Figures: wall time, function evaluations, worst
relative parameter error (thr excluded, reported as in/out of its gap; a
parameter whose truth is 0 is compared with 1e-3 of its unit). Then two
noisy experiments of the same truth (angle sd 0.02 deg, torque sd 1 %), each
fitted by the errors-in-variables estimator from a perturbed start: the
first includes compiling its programs, the second is timed warm (the
median of ``--repeats`` runs, default 3)
(``--skip-noisy`` leaves them out), and the share of `--n-truths` family
truths recovered noise-free (`recovery`; ``--skip-recovery`` leaves it
out). The goals: the first noise-free fit
under 10 s including compilation, the second under 0.36 s (what scipy needs
when handed thr), the second noisy fit under 2 s.

``--calibration``: the error bars' calibration over a truth family
(`truths.truth_family`): mean and sd of z = (estimate - truth)/SE and 2-SE
coverage per parameter, thr's interval coverage, fit time and share
converged (`calibration`, in `bench.calibration`). ``--recovery``: the
noise-free recovery check over the family (`recovery`). Both are fits of
the current estimator, `identify.fit.fit(..., velocity="dynamic")`.
"""

from __future__ import annotations

import math
import os
import sys
import time

import numpy as np


def add_arguments(parser) -> None:
    parser.add_argument("--truth", help="truth parameter JSON (default: shipped cat_soleus_default)")
    parser.add_argument(
        "--noise-angle-deg",
        type=float,
        nargs="+",
        default=None,
        help="angle noise sd (deg) of load trials (default 0; --calibration: 0.02, and one table per value given)",
    )
    parser.add_argument(
        "--noise-torque-frac", type=float, default=None, help="torque noise sd / max f_angle (default 0; --calibration: 0.01)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the start's perturbation and the noise")
    parser.add_argument("--skip-scipy", action="store_true", help="time only the gradient fit")
    parser.add_argument("--skip-noisy", action="store_true", help="skip the two noisy (errors-in-variables) fits")
    parser.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="time each second fit (noise-free and noisy) this many times and report the median (default 3)",
    )
    parser.add_argument(
        "--skip-recovery",
        action="store_true",
        help="skip the noise-free recovery of --n-truths family truths (the share recovered, reported by default)",
    )
    parser.add_argument(
        "--compare-seeds",
        type=int,
        default=0,
        help="also compare the classical procedure with the gradient fit on this many noisy experiments "
        "(angle sd 0.02 deg, torque sd 1 %%): median and worst relative error per parameter",
    )
    parser.add_argument(
        "--calibration",
        action="store_true",
        help="calibration of the error bars over family truths x noise seeds (z-scores, 2-SE coverage)",
    )
    parser.add_argument(
        "--recovery", action="store_true", help="noise-free recovery over family truths (all within 1 %%, thr in its gap)"
    )
    parser.add_argument(
        "--n-truths",
        type=int,
        default=5,
        help="family truths for --calibration, --recovery and the default run's recovery (default 5)",
    )
    parser.add_argument("--n-seeds", type=int, default=4, help="noise seeds per truth for --calibration (default 4)")
    parser.add_argument(
        "--first-seed",
        type=int,
        default=0,
        help="first noise seed for --calibration: seeds FIRST .. FIRST+N_SEEDS-1, so that sweeps can be repeated on "
        "fresh noise (default 0)",
    )
    parser.add_argument("--family-seed", type=int, default=0, help="seed of the truth family (default 0)")
    parser.add_argument("--corners", action="store_true", help="start the family with its corner truths (truths.CORNERS)")
    parser.add_argument(
        "--batch",
        type=int,
        metavar="K",
        help="time K noisy experiments of one family truth fitted one by one against fit_many (one batch), "
        "both compiled first; with --noise-angle-deg (default 0.02) and --noise-torque-frac (default 0.01)",
    )


_NOISY_ANGLE_DEG = 0.02  # angle sd (deg) of the noisy fits' experiments (torque sd 1 %)
_NAMES = ("a", "tau_s", "h1", "h2_s_per_deg", "thr_deg_per_s", "M_p0_Nm", "C_p_deg_per_Nm")


def param_values(params) -> dict[str, np.ndarray]:
    """The dynamic model's fit-able values by their names in files (docs/model.md) (natural units)."""
    fv = params.f_velocity
    return {
        "a": np.asarray(params.a, float),
        "tau_s": np.asarray(fv.tau_s, float),
        "h1": np.asarray(fv.h1, float),
        "h2_s_per_deg": np.asarray(fv.h2_s_per_deg, float),
        "thr_deg_per_s": np.asarray(fv.thr_deg_per_s, float),
        "M_p0_Nm": np.asarray(params.passive.M_p0_Nm, float),
        "C_p_deg_per_Nm": np.asarray(params.passive.C_p_deg_per_Nm, float),
        "f_angle.torque_Nm": np.asarray(params.f_angle.torque_Nm, float),
        "recruitment.u": np.asarray(params.recruitment.u, float)[1:-1],
    }


def worst_relative_error(params, truth) -> tuple[float, str]:
    """max |x - x_true| / max(|x_true|, 1e-3) over the fit-able values, thr excluded."""
    got, ref = param_values(params), param_values(truth)
    worst, where = 0.0, ""
    for k in got:
        if k == "thr_deg_per_s":
            continue
        err = np.max(np.abs(got[k] - ref[k]) / np.maximum(np.abs(ref[k]), 1e-3))
        if err > worst:
            worst, where = float(err), k
    return worst, where


def perturbed_start(truth, seed: int):
    """The truth with its unconstrained coordinates perturbed by N(0, 0.1^2) and thr = 10.5 deg/s."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from ..identify import parameterisation as P

    raw = P.to_raw(P.as_float64(truth))
    spec = P.filter_spec(raw, frozenset(P.APPLIES["dynamic"]))
    free, fixed = eqx.partition(raw, spec)
    rng = np.random.default_rng(seed)
    free = jax.tree.map(lambda x: x + 0.1 * jnp.asarray(rng.standard_normal(np.shape(x))), free)
    start = P.from_raw(eqx.combine(free, fixed))
    return eqx.tree_at(lambda p: p.f_velocity.thr_deg_per_s, start, jnp.asarray(10.5))


# --------------------------------------------------------------------------- the NumPy baseline


def _np_params(x, n_fa, n_rc):
    """Unconstrained vector -> natural values, the same maps as `identify.fit`."""
    sig = lambda z: 1.0 / (1.0 + np.exp(-z))  # noqa: E731
    a, tau, h1, h2, thr, mp0, cp = x[:7]
    fa = np.exp(x[7 : 7 + n_fa])
    z = x[7 + n_fa : 7 + n_fa + n_rc - 1]
    e = np.exp(z - z.max())
    u = np.concatenate([[0.0], np.cumsum(e / e.sum())[:-1], [1.0]])
    return sig(a), np.exp(tau), sig(h1), 0.01 * h2, 10.0 * np.logaddexp(0.0, thr), 0.1 * mp0, np.exp(cp), fa, u


def _np_start_vector(params):
    fv = params.f_velocity
    lg = lambda p: math.log(p) - math.log1p(-p)  # noqa: E731
    thr = float(fv.thr_deg_per_s) / 10.0
    head = [
        lg(float(params.a)),
        math.log(float(fv.tau_s)),
        lg(float(fv.h1)),
        float(fv.h2_s_per_deg) / 0.01,
        math.log(math.expm1(thr)),
        float(params.passive.M_p0_Nm) / 0.1,
        math.log(float(params.passive.C_p_deg_per_Nm)),
    ]
    fa = np.log(np.asarray(params.f_angle.torque_Nm, float))
    rc = np.log(np.diff(np.asarray(params.recruitment.u, float)))
    return np.concatenate([head, fa, rc])


def np_residuals(x, angle, torque, pw, mask, scale, T, fa_knots, rc_knots):
    """Teacher-forcing residuals in NumPy, shape `(B*N,)`: a loop over samples,
    vectorised over the B trials."""
    a, tau, h1, h2, thr, mp0, cp, fa_val, u_val = _np_params(x, fa_knots.size, rc_knots.size)
    u = np.interp(pw, rc_knots, u_val)
    u_prev = np.concatenate([np.zeros_like(u[:, :1]), u[:, :-1]], axis=1)
    v = np.concatenate([np.zeros_like(angle[:, :1]), np.diff(angle, axis=1)], axis=1) / T
    B, N = angle.shape
    A = np.empty((B, N))
    fv = np.empty((B, N))
    A1 = np.zeros(B)
    A2 = np.zeros(B)
    s = np.full(B, np.inf)
    for k in range(N):
        Ak = 2 * a * A1 - a * a * A2 + (1 - a) ** 2 * u_prev[:, k]
        above = v[:, k] > thr
        s = np.where(above, 0.0, s + T)
        fv[:, k] = np.where(above, np.maximum(h1 - h2 * v[:, k], 0.0), 1.0 - (1.0 - h1) * np.exp(-s / tau))
        A[:, k] = Ak
        A1, A2 = Ak, A1
    M = A * np.interp(angle, fa_knots, fa_val) * fv + mp0 - angle / cp
    return (mask * (M - torque) / scale).ravel()


def _np_to_params(x, template):
    import equinox as eqx
    import jax.numpy as jnp

    a, tau, h1, h2, thr, mp0, cp, fa, u = _np_params(x, template.f_angle.torque_Nm.shape[0], template.recruitment.u.shape[0])
    p = template
    for get, val in [
        (lambda q: q.a, a),
        (lambda q: q.f_velocity.tau_s, tau),
        (lambda q: q.f_velocity.h1, h1),
        (lambda q: q.f_velocity.h2_s_per_deg, h2),
        (lambda q: q.f_velocity.thr_deg_per_s, thr),
        (lambda q: q.passive.M_p0_Nm, mp0),
        (lambda q: q.passive.C_p_deg_per_Nm, cp),
        (lambda q: q.f_angle.torque_Nm, fa),
        (lambda q: q.recruitment.u, u),
    ]:
        p = eqx.tree_at(get, p, jnp.asarray(val, jnp.float64))
    return p


def compare_classical_gradient(truth, seeds, noise_angle_deg=0.02, noise_torque_frac=0.01) -> dict:
    """Relative error of each parameter (thr included) for the classical
    procedure and the gradient fit started from it, on the same noisy
    experiments: ``{name: {"classical": [median, max], "gradient": [median, max]}}``
    (curves: the worst knot of each experiment)."""
    from ..identify.classical import classical_fit
    from ..identify.fit import fit
    from ..protocols import identification_experiment

    ref = param_values(truth)
    errs: dict[str, dict[str, list]] = {k: {"classical": [], "gradient": []} for k in ref}
    for seed in seeds:
        exp = identification_experiment(truth, noise_angle_deg=noise_angle_deg, noise_torque_frac=noise_torque_frac, seed=seed)
        classical = classical_fit(exp).params
        for method, params in (("classical", classical), ("gradient", fit(exp, classical, quiet=True).params)):
            got = param_values(params)
            for k in ref:
                e = np.abs(got[k] - ref[k]) / np.maximum(np.abs(ref[k]), 1e-3)
                errs[k][method].append(float(np.max(e)))
    return {k: {m: [float(np.median(v)), float(np.max(v))] for m, v in d.items()} for k, d in errs.items()}


def run_family(args) -> dict:
    """``--calibration`` and/or ``--recovery``: the figures as a dict."""
    from ..errors import InputError

    if args.n_truths < 1 or args.n_seeds < 1 or args.first_seed < 0:
        raise InputError(
            f"--n-truths and --n-seeds must be >= 1 and --first-seed >= 0, got {args.n_truths}, {args.n_seeds}, {args.first_seed}"
        )
    import jax

    jax.config.update("jax_enable_x64", True)
    from ..truths import truth_family

    say = lambda m: print(f"bench fit: {m}", file=sys.stderr, flush=True)  # noqa: E731
    say(f"sampling {args.n_truths} family truths (seed {args.family_seed}{', corners first' if args.corners else ''})")
    family = truth_family(args.n_truths, args.family_seed, corners=args.corners)
    figures: dict = {"family_seed": args.family_seed, "n_truths": args.n_truths, "corners": bool(args.corners)}
    if args.recovery:
        say("noise-free recovery")
        rec = recovery(family, progress=say)
        figures["recovery"] = rec.to_dict()
        if not args.json:
            print(rec.format())
    if args.calibration:
        angles = args.noise_angle_deg if args.noise_angle_deg is not None else [0.02]
        torque = 0.01 if args.noise_torque_frac is None else args.noise_torque_frac
        figures["calibration"] = []
        for sd in angles:
            seeds = range(args.first_seed, args.first_seed + args.n_seeds)
            say(
                f"calibration at angle sd {sd:g} deg, torque sd {100 * torque:g} %: {args.n_truths} x {args.n_seeds} fits "
                f"(noise seeds {seeds.start}-{seeds.stop - 1})"
            )
            table = calibration(family, seeds, noise_angle_deg=sd, noise_torque_frac=torque, progress=say)
            figures["calibration"].append(table.to_dict())
            if not args.json:
                print(table.format())
    return figures


def batch_speedup(truth, k: int, noise_angle_deg: float = 0.02, noise_torque_frac: float = 0.01, progress=None) -> dict:
    """Wall time of fitting `k` noisy experiments of `truth` one by one
    (`fit`) and as one batch (`fit_many`), each way compiled on a first set
    of `k` experiments and timed on a second (new noise seeds), in this
    process. **Returns:** ``{"k", "one_by_one_s", "batch_s", "speedup",
    "max_param_difference"}`` (the largest relative difference between the
    two ways' parameters)."""
    import jax

    from ..identify.fit import fit, fit_many
    from ..protocols import identification_experiment

    say = progress or (lambda m: None)

    def experiments(first_seed):
        return [
            identification_experiment(
                truth, noise_angle_deg=noise_angle_deg, noise_torque_frac=noise_torque_frac, seed=first_seed + i
            )
            for i in range(k)
        ]

    warm, timed = experiments(1000), experiments(2000)
    say(f"compiling both ways on {k} experiments")
    for exp in warm:
        fit(exp, quiet=True)
    fit_many(warm, quiet=True)
    t0 = time.perf_counter()
    one = [fit(exp, quiet=True) for exp in timed]
    t1 = time.perf_counter()
    many = fit_many(timed, quiet=True)
    t2 = time.perf_counter()
    diff = 0.0
    for a, b in zip(one, many, strict=True):
        for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params), strict=True):
            x, y = np.asarray(x, float), np.asarray(y, float)
            diff = max(diff, float(np.max(np.abs(x - y) / np.maximum(np.abs(x), 1e-12))))
    return {"k": k, "one_by_one_s": t1 - t0, "batch_s": t2 - t1, "speedup": (t1 - t0) / (t2 - t1), "max_param_difference": diff}


def run(args) -> dict:
    if args.batch:
        import jax

        jax.config.update("jax_enable_x64", True)
        from ..truths import truth_family

        say = lambda m: print(f"bench fit: {m}", file=sys.stderr, flush=True)  # noqa: E731
        noise = 0.02 if args.noise_angle_deg is None else args.noise_angle_deg[0]
        torque = 0.01 if args.noise_torque_frac is None else args.noise_torque_frac
        truth = truth_family(args.n_truths, args.family_seed, corners=args.corners)[0]
        figures = batch_speedup(truth, args.batch, noise, torque, progress=say)
        if not args.json:
            print(
                f"{figures['k']} noisy fits (angle sd {noise:g} deg): one by one {figures['one_by_one_s']:.2f} s, "
                f"one batch {figures['batch_s']:.2f} s, speed-up {figures['speedup']:.2f}x "
                f"(largest relative parameter difference {figures['max_param_difference']:.1e})"
            )
        return figures
    if args.calibration or args.recovery:
        return run_family(args)
    # before any work: a bad count is refused at once, not after a minute of fits
    from ..errors import InputError

    for name, value in (("--repeats", args.repeats), ("--n-truths", args.n_truths)):
        if value < 1:
            raise InputError(f"{name} must be >= 1, got {value}")
    import jax

    jax.config.update("jax_enable_x64", True)
    if args.noise_angle_deg is not None and len(args.noise_angle_deg) > 1:
        raise SystemExit("bench fit: --noise-angle-deg takes one value unless --calibration")
    args.noise_angle_deg = 0.0 if args.noise_angle_deg is None else args.noise_angle_deg[0]
    args.noise_torque_frac = 0.0 if args.noise_torque_frac is None else args.noise_torque_frac
    from ..identify import fit as F
    from ..identify import parameterisation as P
    from ..io import read_params, shipped_params
    from ..protocols import identification_experiment

    truth = read_params(args.truth) if args.truth else shipped_params("cat_soleus_default")
    say = lambda m: print(f"bench fit: {m}", file=sys.stderr, flush=True)  # noqa: E731
    say("simulating the standard synthetic experiment")
    exp = identification_experiment(
        truth, noise_angle_deg=args.noise_angle_deg, noise_torque_frac=args.noise_torque_frac, seed=args.seed
    )
    start = perturbed_start(truth, args.seed)
    start2 = perturbed_start(truth, args.seed + 1)
    data = F.pack_experiment(exp)
    v_rec = F.recorded_velocities(data, exp.T_sp_s)
    true_gap = F.velocity_gap(v_rec, float(truth.f_velocity.thr_deg_per_s))

    def summarise(params, wall, nfev, extra=None):
        err, where = worst_relative_error(params, truth)
        thr = float(params.f_velocity.thr_deg_per_s)
        gap = F.velocity_gap(v_rec, thr)
        out = {
            "wall_s": wall,
            "function_evaluations": nfev,
            "worst_relative_error": err,
            "worst_parameter": where,
            "thr_deg_per_s": thr,
            "thr_in_true_gap": gap == true_gap,
        }
        out.update(extra or {})
        return out

    figures = {
        "trials": len(exp.trials),
        "samples": int(np.asarray(data.mask).sum()),
        "true_thr_gap_deg_per_s": [true_gap[0], true_gap[1]],
    }

    def timed(fit_once, n):
        # the median of n runs of the same fit (the same work: the spread is the machine's)
        walls, res = [], None
        for _ in range(n):
            t0 = time.perf_counter()
            res = fit_once()
            walls.append(time.perf_counter() - t0)
        return res, float(np.median(walls)), walls

    for key, init, what, n in (
        ("gradient_first", start, "first (includes compilation)", 1),
        ("gradient_second", start2, "second (same-shaped data, another start)", args.repeats),
    ):
        say(f"gradient fit, {what}")
        res, wall, walls = timed(lambda init=init: F.fit(exp, init, quiet=True), n)
        extra = {"iterations": res.iterations, "converged": res.converged, "wall_s_runs": walls}
        figures[key] = summarise(res.params, wall, res.evaluations, extra)
    if not args.skip_noisy:
        # errors in variables: two noisy experiments of the same truth, the second timed (the first compiles)
        noisy_runs = (("noisy_first", 1, "first (includes compilation)", 1), ("noisy_second", 2, "second", args.repeats))
        for key, k, what, n in noisy_runs:
            noisy = identification_experiment(truth, noise_angle_deg=_NOISY_ANGLE_DEG, noise_torque_frac=0.01, seed=args.seed + k)
            say(f"noisy gradient fit (angle sd {_NOISY_ANGLE_DEG} deg, torque sd 1 %), {what}")
            res, wall, walls = timed(lambda noisy=noisy, k=k: F.fit(noisy, perturbed_start(truth, args.seed + k), quiet=True), n)
            figures[key] = {
                "wall_s": wall,
                "wall_s_runs": walls,
                "iterations": res.iterations,
                "converged": res.converged,
                "errors_in_variables": "errors-in-variables" in res.message,
            }

    if not args.skip_recovery:
        # the share of family truths recovered noise-free (issue 11's item 2), as `--recovery` measures it
        from ..truths import truth_family

        say(f"noise-free recovery of {args.n_truths} family truths (seed {args.family_seed})")
        rec = recovery(truth_family(args.n_truths, args.family_seed, corners=args.corners), progress=say)
        figures["family_recovery"] = {
            "family_seed": args.family_seed,
            "n_truths": args.n_truths,
            "corners": bool(args.corners),
            "share_recovered": rec.share_recovered,
            "records": rec.to_dict()["records"],
        }

    if not args.skip_scipy:
        from scipy.optimize import least_squares

        say("scipy least_squares (2-point finite differences)")
        angle, torque = np.asarray(data.angle_deg), np.asarray(data.torque_Nm)
        pw, mask, scale = np.asarray(data.stim), np.asarray(data.mask), float(data.torque_scale_Nm)
        fa_knots = np.asarray(truth.f_angle.angle_deg, float)
        rc_knots = np.asarray(truth.recruitment.pulse_width_us, float)
        x0 = _np_start_vector(start)
        fun = lambda x: np_residuals(x, angle, torque, pw, mask, scale, exp.T_sp_s, fa_knots, rc_knots)  # noqa: E731
        t0 = time.perf_counter()
        ls = least_squares(fun, x0, jac="2-point", method="trf", xtol=1e-12, ftol=1e-12, gtol=1e-12)
        t1 = time.perf_counter()
        p_ls = _np_to_params(ls.x, P.as_float64(start))
        figures["scipy_least_squares"] = summarise(p_ls, t1 - t0, int(ls.nfev + ls.njev * x0.size), {"status": int(ls.status)})
    g1, g2 = figures["gradient_first"], figures["gradient_second"]
    figures["goals"] = {
        "first_under_10_s_at_1pct": bool(g1["wall_s"] < 10 and g1["worst_relative_error"] < 0.01 and g1["thr_in_true_gap"]),
        "second_under_0.36_s": bool(g2["wall_s"] < 0.36),
    }
    if "family_recovery" in figures:
        figures["goals"]["family_all_recovered"] = bool(figures["family_recovery"]["share_recovered"] == 1.0)
    if "noisy_second" in figures:
        n2 = figures["noisy_second"]
        figures["goals"]["noisy_under_2_s"] = bool(n2["wall_s"] < 2.0 and n2["errors_in_variables"])
    figures["load_average"] = list(os.getloadavg())
    if not args.json:
        for key in ("gradient_first", "gradient_second", "scipy_least_squares"):
            if key in figures:
                f = figures[key]
                runs = f.get("wall_s_runs", [])
                spread = f" (median of {len(runs)}: {min(runs):.2f}-{max(runs):.2f})" if len(runs) > 1 else ""
                print(
                    f"{key:<22s} wall {f['wall_s']:7.2f} s{spread}  evaluations {f['function_evaluations']:6d}  "
                    f"worst rel. error {f['worst_relative_error']:.2e} ({f['worst_parameter']})  thr {f['thr_deg_per_s']:.4g} "
                    f"{'in' if f['thr_in_true_gap'] else 'NOT in'} its gap"
                )
        for key in ("noisy_first", "noisy_second"):
            if key in figures:
                f = figures[key]
                how = "errors in variables" if f["errors_in_variables"] else "least squares"
                runs = f.get("wall_s_runs", [])
                spread = f" (median of {len(runs)}: {min(runs):.2f}-{max(runs):.2f})" if len(runs) > 1 else ""
                print(f"{key:<22s} wall {f['wall_s']:7.2f} s{spread}  iterations {f['iterations']:5d}  {how}, ", end="")
                print(f"converged {f['converged']}")
        if "family_recovery" in figures:
            fr = figures["family_recovery"]
            n_ok = sum(r["recovered"] for r in fr["records"])
            print(f"family_recovery  {n_ok} of {fr['n_truths']} noise-free family truths recovered (seed {fr['family_seed']})")
        goals = ", ".join(f"{k} {v}" for k, v in figures["goals"].items())
        print(f"goals: {goals} (load average {figures['load_average'][0]:.1f})")
        if "scipy_least_squares" in figures:
            print(
                f"speed-up of the first gradient fit over scipy: {figures['scipy_least_squares']['wall_s'] / g1['wall_s']:.2f}x"
            )
    if args.compare_seeds:
        say(f"classical vs gradient on {args.compare_seeds} noisy experiments")
        table = compare_classical_gradient(truth, range(args.compare_seeds))
        figures["classical_vs_gradient"] = table
        print(f"{'parameter':20s} {'classical median / max':>24s} {'gradient median / max':>24s}")
        for k, d in table.items():
            c, g = d["classical"], d["gradient"]
            print(f"{k:20s} {c[0]:11.2%} / {c[1]:8.2%} {g[0]:11.2%} / {g[1]:8.2%}")
    return figures


# The calibration harness lives in its own module; importable from here too.
from .calibration import CalibrationTable, RecoveryTable, calibration, recovery  # noqa: E402, F401
