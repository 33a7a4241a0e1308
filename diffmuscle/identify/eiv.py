"""The errors-in-variables fit of the dynamic factor: maximum likelihood of
`likelihood.branch_log_contributions` (thr smooth there), its exact Hessian
for the standard errors and a likelihood-ratio interval for thr."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .. import _exported
from .._dtypes import as_array
from . import newton
from .data import FitData
from .likelihood import branch_log_contributions
from .objective import stimulus_u
from .parameterisation import leaf, set_natural
from .threshold import POLISH_ITERS, params_at

DECREMENT_TOL = 1e-3  # nats the exact quadratic model may still promise at convergence: within ~0.05 SE of the maximum
_GTOL = 1e-9  # relative gradient max-norm that also stops the likelihood's Newton loops (the decrement usually stops them first)
EXACT_ITERS = 6  # exact-Hessian steps at most where the exact check rejects a maximum
N_NUISANCE = 3  # log sigma_M, log rho, logit q after thr in the likelihood's vector
LOG_RHO_PRIOR = (0.0, 4.0)  # the atom at thr relative to the continuum: weak, N(0, 4^2) on log rho
# logit q's prior only keeps q identifiable where no sample lies at thr; it must not decide
# where thr is. The synthetic data's pile of sliding samples often lies on one side of thr
# entirely (which side is the quotients' rounding), so q near 0 or 1: at sd 2 the prior cost
# 1-1.5 nats there, more than half the likelihood ratio that put the true thr outside its
# 95 % interval (measured 2026-12-25, `truth_family(6, 11)[4]`: 2.34 nats at the truth, 1.37
# of them the penalty), and thr's interval held the truth in 35 of 48 fits of two held-out
# families at 0.02 deg; at sd 10, 46 of 48 (README, "Identification")
_LOGIT_Q_PRIOR_SD = 10.0


def eiv_split(xf):
    return xf[:-4], xf[-4], xf[-3], xf[-2], xf[-1]


def _eiv_contributions(xf, template, fixed, data, prior):
    """Per-sample log-likelihood of the flat vector ``[x, thr, log sigma_M, log rho, logit q]``, `(B, N)`."""
    x, thr, log_sM, log_rho, logit_q = eiv_split(xf)
    p = params_at(x, template, fixed, thr)
    u = stimulus_u(p, data.stim, data.stim_is_pw)
    return branch_log_contributions(p, data.angle_deg, data.torque_Nm, u, data.mask, prior, jnp.exp(log_sM), log_rho, logit_q)


def _eiv_penalty(xf, *_):
    # weak priors keep the atom's two nuisance parameters identifiable when no sample lies near thr
    mu, sd = LOG_RHO_PRIOR
    return 0.5 * ((xf[-2] - mu) / sd) ** 2 + 0.5 * (xf[-1] / _LOGIT_Q_PRIOR_SD) ** 2


def _eiv_nll(xf, template, fixed, data, prior):
    return -jnp.sum(_eiv_contributions(xf, template, fixed, data, prior)) + _eiv_penalty(xf)


def _curvature(contributions_fn):
    """The outer-product (BHHH) model of a likelihood vector plus the
    penalty's Hessian (`newton.outer_product_model`). Positive semi-definite.
    The outer product underestimates the curvature of the atom's weakly
    informed log rho and logit q 2-7 fold, so where the likelihood is flat
    along them the steps zigzag; the fit gives these steps `fit._OUTER_ITERS`
    and lets exact-Hessian steps finish. Exact rows for the two (forward
    over forward through the recursion) had been the remedy before; they
    cost 3.7 s of the first fit's compilation (9.4 s against 5.7 s for this
    program) for no gain once the exact steps finish (estimates within 0.07
    SE and error bars within 5 % on 36 family fits, 2026-12-24)."""
    return newton.outer_product_model(contributions_fn, lambda x, *_: _eiv_penalty(x))


def eiv_fit(xf0, template, fixed, data, prior, max_iter: int) -> newton.NewtonResult:
    """Maximum likelihood from ``xf0[e]`` (flat ``[x, thr, log sigma_M, log
    rho, logit q]``) for every experiment e (the leading axis of every
    argument): damped Newton with the outer-product curvature
    (`_curvature`), until its decrement is below
    `DECREMENT_TOL`, at most `max_iter` steps. It runs in the program of
    thr's profile (`eiv_profile_outward`), as that program's single point
    with thr free: one compilation serves the maximum, the wall's maximum
    and the interval (5-7 s of compilation and 2 s of tracing less on a
    first fit than a program of its own). The fit then checks the maximum
    with the exact Hessian (`eiv_gradient_hessian`, `exact_decrement`),
    which the standard errors need anyway, and polishes it by exact steps
    (`eiv_polish`) only where that check fails.

    **Returns:** a `newton.NewtonResult` with a leading axis E."""
    steps, nll_hat = _one_point(np.asarray(xf0)[:, _I_THR]), np.full(xf0.shape[0], np.inf)
    xf0 = as_array(xf0)
    r = _newton_path(xf0, nll_hat, steps, False, template, fixed, data, prior, max_iter, DECREMENT_TOL)
    return _first_point(r)


@jax.jit  # one program: indexed eagerly, each field's slice compiled two small ones
def _first_point(r: newton.NewtonResult) -> newton.NewtonResult:
    """The first point of each experiment's first side, ``[:, 0, 0]`` of every field."""
    return jax.tree.map(lambda z: z[:, 0, 0], r)


_THR_PROFILE_POINTS = 41  # points of thr's ridge line, and dampings of a polish step: one program evaluates both
_POLISH_DAMPING = np.geomspace(1e-9, 1e3, _THR_PROFILE_POINTS)  # the ladder each exact step tries at once


def eiv_polish(theta, params, layout, data, prior, nll, g, H, active=None) -> tuple[np.ndarray, ...]:
    """Exact-Hessian damped Newton steps (saddle-free where the Hessian is
    indefinite) from ``theta[e]`` (natural units; ``nll[e]``, ``g[e]`` and
    ``H[e]`` its negative log-likelihood, exact gradient and Hessian), at
    most `EXACT_ITERS`: for the fits whose maximum the
    exact check rejected. Each step takes the exact gradient and Hessian
    (`eiv_gradient_hessian`) and the likelihood at the damped steps of a
    whole ladder of dampings at once (`_eiv_nll_along`, as many rows as
    thr's ridge line), and keeps the best of them if it lowers the value.
    Both programs are the ones the fit compiles anyway for its standard
    errors and thr's interval, so a polish compiles nothing (a program of
    its own took 11.7 s to compile the first time a fit needed one).
    `active` (`(E,)` bools, default all) marks the rows to polish; the
    others are returned as given (not converged), so a batch keeps its size.

    A row whose point, value, gradient or Hessian is not finite is returned
    as given, not converged.

    **Returns:** ``(theta, nll, g, H, n_iter, converged)``, leading axis
    E, at the returned points; converged: the exact Hessian positive
    definite and the decrement at most `DECREMENT_TOL`."""
    theta, f = np.array(theta, dtype=float), np.array(nll, dtype=float)
    g, H = np.array(g, dtype=float), np.array(H, dtype=float)
    E = theta.shape[0]
    converged, done, n_iter = np.zeros(E, bool), np.zeros(E, bool), np.zeros(E, int)
    if active is not None:  # rows left as they are (a batch keeps its size, so its programs serve)
        done = ~np.asarray(active, bool)
    for it in range(EXACT_ITERS + 1):
        if it > 0:  # the exact gradient and Hessian where a step moved (all rows: one program)
            g_new, H_new = (np.asarray(z) for z in eiv_gradient_hessian(jnp.asarray(theta), params, layout, data, prior))
            g, H = np.where(done[:, None], g, g_new), np.where(done[:, None, None], H, H_new)
        rows = np.repeat(theta[:, None, :], _POLISH_DAMPING.size, axis=1)
        for e in range(E):
            if done[e]:
                continue
            if not all(np.all(np.isfinite(z)) for z in (f[e], theta[e], g[e], H[e])):
                # a search that ran away (seen on load trials alone): no exact step from there; the fit
                # falls back to least squares (`fit._keep_finite_maxima`)
                done[e] = True
                continue
            if exact_decrement(g[e], H[e]) <= DECREMENT_TOL:
                converged[e] = done[e] = True
                continue
            if n_iter[e] == EXACT_ITERS:
                done[e] = True
                continue
            He = np.asarray(H[e])
            if not np.linalg.eigvalsh(He)[0] > 0:  # saddle-free: downhill along a negative curvature
                He = np.asarray(newton._absolute(jnp.asarray(He)))
            D = np.diag(np.asarray(newton._marquardt(jnp.asarray(He))))
            for k, lam in enumerate(_POLISH_DAMPING):
                with np.errstate(all="ignore"):
                    step = -np.linalg.solve(He + lam * D, g[e])
                rows[e, k] = theta[e] + np.where(np.isfinite(step), step, 0.0)
        if done.all():
            break
        values = np.asarray(_eiv_nll_along(jnp.asarray(rows), params, layout, data, prior))
        for e in np.flatnonzero(~done):
            v = np.where(np.isfinite(values[e]), values[e], np.inf)
            k = int(np.argmin(v))
            if v[k] < f[e]:
                theta[e], f[e] = rows[e, k], v[k]
                n_iter[e] += 1
            else:  # no damping lowers the value: at the rounding floor, or stuck
                done[e] = True
    return theta, f, g, H, n_iter, converged


def _over_experiments(fn, *args):
    """``vmap(fn)`` over the leading axis E of every argument (arrays); a
    batch of one (a single fit, the common case) runs unbatched with the
    axis added back. The same numbers, and a program without vmap's batched
    loop predicates and selects: on the noisy family fit, tracing `eiv_fit`
    took 1.7 s against 5.3 s, compiling it 7.3 s against 8.8 s, and a warm
    fit 20 % less time."""
    if jax.tree.leaves(args)[0].shape[0] == 1:
        out = fn(*jax.tree.map(lambda z: z[0], args))
        return jax.tree.map(lambda z: z[None], out)
    return jax.vmap(fn)(*args)


_I_THR = -N_NUISANCE - 1  # thr's index in the flat vector ``[x, thr, nuisance]``


def _one_point(thr):
    """Steps `(E, 2, R)` of a single point per experiment, at `thr` `(E,)`:
    the program of the interval's shape (R = len(`_PROFILE_FRACTIONS`)),
    its other points NaN (not evaluated)."""
    thr = np.asarray(thr, dtype=float)
    steps = np.full((thr.size, 2, len(_PROFILE_FRACTIONS)), np.nan)
    steps[:, 0, 0] = thr
    return steps


def eiv_profile_outward(xf_hat, nll_hat, thr_steps, template, fixed, data, prior, max_iter: int, decrement_tol: float):
    """The profile negative log-likelihood of thr along each side of the
    maximum, by continuation: ``thr_steps[e, s]`` `(R,)` are thr values moving
    away from ``thr_hat[e]`` (side s = 0 down, 1 up), at each of which every
    other parameter (nuisance included) is re-maximised with thr held,
    by damped Newton on the outer-product curvature (`_curvature`) until
    its decrement is below `decrement_tol` (at most `max_iter` steps).

    The first point of a side starts from the other parameters' values at
    the maximum ``xf_hat[e]``, each later one from the secant through the
    two maxima before it, so a few Newton steps reach it (a start on the
    curvature's ridge saved no step and cost a second curvature program,
    5 s of compilation). A side stops after its first point whose
    likelihood ratio ``2*(nll - nll_hat[e])`` exceeds the 95 % level (the
    interval's crossing is bracketed), or at a NaN step; the points after
    are ``inf``, unevaluated. The sides run one after another (`lax.map`),
    so a stopped side costs nothing. `max_iter` and `decrement_tol` are
    values, not compile-time constants: one program serves the interval's
    profile, the wall's maximum (`settle_on_walls`) and, with thr free, the
    maximum itself (`eiv_fit`).

    **Returns:** ``(xf, nll, converged)``: the maximising flat vectors
    `(E, 2, R, P)` (thr included) and the values and flags, `(E, 2, R)`.
    """
    r = _newton_path(xf_hat, nll_hat, thr_steps, True, template, fixed, data, prior, max_iter, decrement_tol)
    return r.x, r.f, r.converged


def _newton_path(*args):
    """`_newton_path_jit` on the arguments of `_newton_path_args`."""
    return _newton_path_jit(*_newton_path_args(*args))


def _newton_path_args(xf_start, nll_hat, thr_steps, hold_thr, template, fixed, data, prior, max_iter, decrement_tol):
    # values of one dtype, never weakly typed: every call shares one compiled program
    xf_start = as_array(xf_start)
    dtype = xf_start.dtype
    nll_hat, thr_steps = (as_array(z, dtype) for z in (nll_hat, thr_steps))
    values = as_array(hold_thr, bool), as_array(max_iter, jnp.int32), as_array(decrement_tol, dtype)
    return (xf_start, nll_hat, thr_steps, template, fixed, data, prior, *values)


def compile_ahead(xf, theta, params, layout, template, fixed, data, prior) -> None:
    """Start compiling, in the background (`_exported.program`'s `ahead`),
    the programs that the errors-in-variables stage of a fit of these
    experiments calls: the Newton path (`eiv_fit`, `settle_on_walls`,
    `eiv_profile_outward`), the exact gradient and Hessian and the
    likelihood along rows (`eiv_polish`, thr's ridge). Only the arguments'
    trees, shapes and dtypes count: `xf` `(E, P)` flat vectors ``[x, thr,
    nuisance]`` and `theta` `(E, Q)` natural ones like the fit's, `params`
    the stacked parameters and `layout` their natural layout (a tuple), and
    the rows `template`, `fixed`, `data` and `prior` the fit's own."""
    E = xf.shape[0]
    _newton_path_jit.ahead(
        *_newton_path_args(xf, np.zeros(E), _one_point(np.zeros(E)), False, template, fixed, data, prior, 0, DECREMENT_TOL)
    )
    theta = np.asarray(theta)
    eiv_gradient_hessian.ahead(as_array(theta), params, layout, data, prior)
    _eiv_nll_along.ahead(as_array(np.repeat(theta[:, None, :], _THR_PROFILE_POINTS, axis=1)), params, layout, data, prior)


@_exported.program(lambda leaves, args: newton.NewtonResult(*leaves))
def _newton_path_jit(xf_start, nll_hat, thr_steps, template, fixed, data, prior, hold_thr, max_iter, decrement_tol):
    """`eiv_profile_outward`'s continuation, with thr held (`hold_thr`) or
    free: a `newton.NewtonResult` per point, leading axes `(E, 2, R)`."""
    model = _curvature(_eiv_contributions)
    E, S, R = thr_steps.shape
    P = xf_start.shape[1]
    i = P + _I_THR
    held = hold_thr & (jnp.arange(P) == i)

    def side(lane):
        e, steps = lane // S, thr_steps.reshape(E * S, R)[lane]
        args = jax.tree.map(lambda z: z[e], (template, fixed, data, prior))

        def point(carry, thr):
            x, thr_prev, slope, done = carry
            done = done | jnp.isnan(thr)
            thr = jnp.where(done, thr_prev, thr)
            r = newton.damped_newton(
                model,
                _eiv_nll,
                (x + (thr - thr_prev) * slope).at[i].set(thr),
                *args,
                max_iter=jnp.where(done, 0, max_iter),
                gtol=_GTOL,
                decrement_tol=decrement_tol,
                indefinite=False,
                held=held,
            )
            ok = jnp.isfinite(r.f)
            # the secant through the last two maxima predicts the next one
            moved = ok & (thr != thr_prev)
            slope = jnp.where(moved, (r.x - x) / jnp.where(moved, thr - thr_prev, 1.0), slope)
            stop = done | ~ok | (2.0 * (r.f - nll_hat[e]) > _CHI2_95)
            carry = (jnp.where(ok, r.x, x), jnp.where(ok, thr, thr_prev), slope, stop)
            return carry, newton.NewtonResult(r.x, r.f, r.gnorm, r.n_iter, r.converged & ~done)

        start = (xf_start[e], xf_start[e, i], jnp.zeros_like(xf_start[e]), jnp.asarray(False))
        return jax.lax.scan(point, start, steps)[1]

    r = jax.lax.map(side, jnp.arange(E * S))
    return jax.tree.map(lambda z: z.reshape(E, S, R, *z.shape[2:]), r)


def _eiv_nll_natural(theta, params, layout, data, prior):
    """The same objective in natural units ``[free parameters, thr, log sigma_M, log rho, logit q]``."""
    p = set_natural(params, layout, theta[:-4])
    p = eqx.tree_at(leaf("thr_deg_per_s"), p, theta[-4])
    u = stimulus_u(p, data.stim, data.stim_is_pw)
    c = branch_log_contributions(p, data.angle_deg, data.torque_Nm, u, data.mask, prior, jnp.exp(theta[-3]), theta[-2], theta[-1])
    return -jnp.sum(c) + _eiv_penalty(theta)


@_exported.program(lambda leaves, args: leaves[0], brief=True)
def _eiv_nll_along(thetas, params, layout, data, prior):
    """The negative log-likelihood at each row of ``thetas[e]`` `(E, K, P)`
    (natural units) of every experiment e, vmapped: `(E, K)`."""
    layout = list(layout)

    def one(thetas, params, data, prior):
        return jax.vmap(lambda th: _eiv_nll_natural(th, params, layout, data, prior))(thetas)

    return _over_experiments(one, thetas, params, data, prior)


_CHI2_95 = 3.841458820694124  # 95 % quantile of chi-square with one degree of freedom


def _profile_line(theta, H, i_thr, se_thr, gap):
    """Points along the profile ridge of thr: ``theta + delta*d`` with
    ``d = -H_oo^{-1} H_o,thr`` (the profile of the local quadratic model) and
    `_THR_PROFILE_POINTS` deltas over +-4 SE (at least twice the gap).
    **Returns:** ``(deltas, thetas)``."""
    n = theta.size
    others = np.array([j for j in range(n) if j != i_thr])
    direction = np.zeros(n)
    direction[i_thr] = 1.0
    H_oo = H[np.ix_(others, others)]
    direction[others] = -np.linalg.lstsq(H_oo, H[others, i_thr], rcond=1e-12)[0]
    lo_gap, hi_gap = gap
    width = (hi_gap - lo_gap) if (hi_gap is not None and math.isfinite(lo_gap)) else 0.0
    half = 4.0 * se_thr if math.isfinite(se_thr) and se_thr > 0 else 2.0
    half = max(half, 2.0 * width, 0.05)
    deltas = np.linspace(-half, half, _THR_PROFILE_POINTS)
    return deltas, np.asarray(theta)[None, :] + deltas[:, None] * direction[None, :]


def _interval_from_profile(deltas, nll, thr0, gap) -> tuple[float, float]:
    """``{thr: 2*(NLL - NLL_min) <= chi2_1(0.95)}`` around the best point of
    the profile (linear interpolation to the level), never narrower than the
    recorded gap that holds thr."""
    nll = np.where(np.isfinite(nll), nll, np.inf)
    best = int(np.argmin(nll))
    inside = 2.0 * (nll - nll[best]) <= _CHI2_95
    j_lo = best
    while j_lo > 0 and inside[j_lo - 1]:
        j_lo -= 1
    j_hi = best
    while j_hi < deltas.size - 1 and inside[j_hi + 1]:
        j_hi += 1

    def crossing(j_in, j_out):
        # linear interpolation of 2*dNLL to the chi-square level between two grid points
        a, b = 2.0 * (nll[j_in] - nll[best]), 2.0 * (nll[j_out] - nll[best])
        if not math.isfinite(b) or b <= a:
            return deltas[j_in]
        return deltas[j_in] + (deltas[j_out] - deltas[j_in]) * (_CHI2_95 - a) / (b - a)

    d_lo = crossing(j_lo, j_lo - 1) if j_lo > 0 else deltas[0]
    d_hi = crossing(j_hi, j_hi + 1) if j_hi < deltas.size - 1 else deltas[-1]
    lo, hi = thr0 + d_lo, thr0 + d_hi
    lo_gap, hi_gap = gap
    if hi_gap is not None and math.isfinite(lo_gap):
        lo, hi = min(lo, lo_gap), max(hi, hi_gap)
    return max(0.0, float(lo)), float(hi)


def thr_profile_intervals(theta, H, i_thr, se_thr, gaps, params, layout, data, prior) -> list[tuple[float, float]]:
    """95 % intervals for thr from the likelihood ratio along the profile
    ridge, for every experiment e (``theta[e]``, ``H[e]``, ``se_thr[e]``,
    ``gaps[e]`` and the leading axis of `params`, `data`, `prior`).

    The other parameters follow thr along the local quadratic model's
    profile, while the likelihood itself is evaluated exactly along that line
    (all experiments' points in one program), so a one-sided wall (an imposed
    trial's exact velocity) or an asymmetric profile shows in the interval.
    """
    lines = [_profile_line(np.asarray(theta[e]), H[e], i_thr, se_thr[e], gaps[e]) for e in range(len(gaps))]
    thetas = as_array(np.stack([t for _, t in lines]))
    nll = np.asarray(_eiv_nll_along(thetas, params, layout, data, prior))
    return [_interval_from_profile(lines[e][0], nll[e], float(theta[e][i_thr]), gaps[e]) for e in range(len(gaps))]


WALL_TOL = 1e-6  # deg/s: thr this close to an imposed trial's exact velocity sits on that wall
PROFILE_ITERS = 20
BETTER_NATS = 0.05  # a profile point this far below the maximum's value shows a better maximum (points are within 1e-2)
PROFILE_DECREMENT_TOL = 1e-2  # nats: a profile point's value within ~0.01 of its maximum, 0.02 of 3.84 in the ratio
# One point per experiment, from the last Newton point: may take longer than a profile point.
# The search's own budget (`threshold.POLISH_ITERS`): since logit q's prior was widened the
# likelihood can be nearly flat along logit q on a wall (every sample at thr on one side),
# and 60 steps left 2 of 60 fits of a held-out audit at 0.1 deg "not converged" on the 6 and
# 12 deg/s walls (`sample_truth(303)`, `sample_truth(101)`, 2026-12-25); both settle within
# this. A while loop's bound: steps a settled point does not need cost nothing.
SETTLE_ITERS = POLISH_ITERS


def settle_on_walls(r: newton.NewtonResult, walls, template, fixed, data, prior) -> newton.NewtonResult:
    """Experiments whose errors-in-variables maximum did not converge because
    thr ran into a wall (within `WALL_TOL` of one of ``walls[e]``, the exact
    velocities of imposed trials, where the likelihood jumps): the maximum
    over every other parameter with thr held there (the first point of
    `eiv_profile_outward`, to `DECREMENT_TOL`), which is the likelihood's
    maximum on its side of the wall when that converges. Other experiments
    are returned as they are. `r` has a leading axis E."""
    thr, converged = np.asarray(r.x)[:, -N_NUISANCE - 1], np.asarray(r.converged)  # host reads: no indexing programs
    on_wall = [
        (not bool(converged[e])) and w.size > 0 and float(np.min(np.abs(w - thr[e]))) <= WALL_TOL for e, w in enumerate(walls)
    ]
    if not any(on_wall):
        return r
    # one point, thr where it is, in the interval's program; an infinite nll_hat never stops
    # a side at the level
    xf, f, ok = eiv_profile_outward(
        r.x, np.full(thr.shape, np.inf), _one_point(thr), template, fixed, data, prior, SETTLE_ITERS, DECREMENT_TOL
    )
    use = jnp.asarray(on_wall) & ok[:, 0, 0]
    return newton.NewtonResult(
        jnp.where(use[:, None], xf[:, 0, 0], r.x),
        jnp.where(use, f[:, 0, 0], r.f),
        r.gnorm,
        r.n_iter,
        r.converged | use,
    )


_PROFILE_FRACTIONS = (0.5, 1.0, 1.6, 2.4, 3.5)  # profile points per side, in units of the ridge interval's half-width


def _profile_interval(thr_grid, nll, nll_hat, thr_hat, ridge) -> tuple[float, float]:
    """The 95 % likelihood-ratio interval from the exact profile at `thr_grid`
    (sorted, `thr_hat` among them at `nll_hat`): the level crossing on each
    side by linear interpolation, never narrower than the `ridge` interval
    (the profile lies below the ridge everywhere); where the profile stays
    below the level out to the last point, the interval reaches that point."""
    order = np.argsort(thr_grid)
    g, f = np.asarray(thr_grid)[order], np.asarray(nll)[order]
    f = np.where(np.isfinite(f), f, np.inf)
    lr = 2.0 * (f - min(float(nll_hat), float(np.min(f))))
    j0 = int(np.argmin(np.abs(g - thr_hat)))

    def walk(step):
        j = j0
        while 0 <= j + step < g.size and lr[j + step] <= _CHI2_95:
            j += step
        if not 0 <= j + step < g.size:
            return g[j]
        a, b = lr[j], lr[j + step]
        return g[j] + (g[j + step] - g[j]) * (_CHI2_95 - a) / (b - a) if math.isfinite(b) and b > a else g[j]

    lo, hi = min(walk(-1), ridge[0]), max(walk(+1), ridge[1])
    return max(0.0, float(lo)), float(hi)


def thr_intervals(ridge, thr_hat, nll_hat, xf_hat, template, fixed, data, prior, min_half) -> tuple[list, list]:
    """95 % intervals for thr from the exact profile likelihood
    (`eiv_profile_outward`: every other parameter re-maximised at each
    point, outward from the maximum until the level is crossed), for every
    experiment e.

    `ridge[e]` is the cheap interval along the local quadratic model's ridge
    (`thr_profile_intervals`); the exact profile is evaluated at
    `_PROFILE_FRACTIONS` of its half-width on each side of ``thr_hat[e]``, so
    a profile flatter than its quadratic model (a maximum pressed against an
    imposed trial's exact velocity, where thr's curvature says little about
    the other side) widens the interval. `nll_hat[e]` is the negative
    log-likelihood at the maximum ``xf_hat[e]``; `min_half[e]` (deg/s) a
    floor on the half-width the points span (the velocity noise's sd: a
    maximum on a wall has no useful curvature).

    **Returns:** ``(intervals, best)``: per experiment the interval ``(lo,
    hi)``, and the profile's lowest point ``(nll, xf)`` where its value is
    below ``nll_hat[e]`` by more than `BETTER_NATS` (else None): then the
    maximum was a local one (seen on a wall, where the likelihood jumps and
    the search stopped short of a better maximum inside), and the fit starts
    again from there.
    """
    fr = np.asarray(_PROFILE_FRACTIONS)
    steps = []
    for (lo, hi), t, m in zip(ridge, thr_hat, min_half, strict=True):
        up, down = max(hi - t, m, 1e-3), max(t - lo, m, 1e-3)
        steps.append([np.maximum(t - down * fr, 0.0), t + up * fr])
    steps = np.asarray(steps)
    xf, nll, _ = eiv_profile_outward(xf_hat, nll_hat, steps, template, fixed, data, prior, PROFILE_ITERS, PROFILE_DECREMENT_TOL)
    xf, nll = np.asarray(xf), np.asarray(nll)
    out, best = [], []
    for e in range(len(ridge)):
        g = np.concatenate([steps[e].ravel(), [thr_hat[e]]])
        f = np.concatenate([nll[e].ravel(), [nll_hat[e]]])
        out.append(_profile_interval(g, f, nll_hat[e], thr_hat[e], ridge[e]))
        fe = np.where(np.isfinite(nll[e]), nll[e], np.inf)
        k = np.unravel_index(int(np.argmin(fe)), fe.shape)
        best.append((float(fe[k]), xf[e][k]) if fe[k] < nll_hat[e] - BETTER_NATS else None)
    return out, best


@_exported.program(lambda leaves, args: tuple(leaves), brief=True)
def eiv_gradient_hessian(theta, params, layout, data, prior):
    """The gradient and exact Hessian of the negative log-likelihood in
    natural units at ``theta[e]`` for every experiment e (leading axes):
    ``(g, H)``, `(E, P)` and `(E, P, P)`."""
    layout = list(layout)

    def grad_twice(th, p, d, pr):
        g = jax.grad(_eiv_nll_natural)(th, p, layout, d, pr)
        return g, g

    one = jax.jacfwd(grad_twice, has_aux=True)
    H, g = _over_experiments(one, theta, params, data, prior)
    return g, H


def exact_decrement(g: np.ndarray, H: np.ndarray, held=()) -> float:
    """The Newton decrement ``g^T H^-1 g / 2`` (nats) of the exact gradient
    and Hessian in natural units, over every coordinate but those `held`
    (thr on a wall) and those it does not depend on; ``inf`` where that
    Hessian is not positive definite (no maximum there). Scaled to unit
    diagonal first."""
    g, H = np.asarray(g), np.asarray(H)
    # a coordinate the likelihood does not depend on at all (zero row) has no maximum to check
    dead = {i for i in range(g.size) if not np.any(H[i]) and g[i] == 0}
    keep = np.array([i for i in range(g.size) if i not in {j % g.size for j in held} | dead])
    g, H = g[keep], H[np.ix_(keep, keep)]
    d = np.sqrt(np.abs(np.diag(H)))
    d = np.where(d > 0, d, 1.0)
    try:
        L = np.linalg.cholesky(H / np.outer(d, d))
    except np.linalg.LinAlgError:
        return math.inf
    y = np.linalg.solve(L, g / d)
    return float(0.5 * y @ y)


def velocity_noise_sd(sigma_angle_deg: float, T_sp_s: float) -> float:
    """sd (deg/s) of a velocity (4) from two angles with independent noise of sd `sigma_angle_deg`."""
    return math.sqrt(2.0) * sigma_angle_deg / T_sp_s


def velocity_sd(data: FitData, measured: np.ndarray, sigma_angle_deg: float, T_sp_s: float) -> Array:
    """sd (deg/s) of each recorded velocity (4): ``sqrt(2)*sigma/T`` in trials
    whose angles are measured (load trials), 0 in imposed ones and at k = 0."""
    B, N = data.angle_deg.shape
    sv = np.zeros((B, N))
    sv[measured, 1:] = velocity_noise_sd(sigma_angle_deg, T_sp_s)
    return as_array(sv)


def inverse_curvature(H: np.ndarray) -> np.ndarray:
    """Inverse of a Hessian in natural units, scaled to unit diagonal first
    (C_p is ~1e3, h2 ~1e-3); directions of non-positive curvature get an
    infinite variance instead of a negative one."""
    d = np.sqrt(np.abs(np.diag(H)))
    d = np.where(d > 0, d, 1.0)
    Hs = H / np.outer(d, d)
    w, V = np.linalg.eigh(Hs)
    tol = 1e-12 * max(float(np.max(np.abs(w))), 1e-300)
    inv_w = np.where(w > tol, 1.0 / np.where(w > tol, w, 1.0), np.inf)
    with np.errstate(invalid="ignore"):
        C = (V * inv_w) @ V.T
    C = np.where(np.isfinite(C), C, np.nan)
    bad = ~(w > tol)
    if bad.any():
        # a direction the data do not fix: every parameter it touches loses its SE
        touched = np.any(np.abs(V[:, bad]) > 1e-6, axis=1)
        C[touched, :] = np.nan
        C[:, touched] = np.nan
    return C / np.outer(d, d)


def covariance_given_thr_sd(H: np.ndarray, i_thr: int, thr_sd: float) -> np.ndarray:
    """The covariance of a maximum with thr's standard error set to `thr_sd`
    and every other parameter's from the curvature with thr held, plus how
    far its conditional maximum moves with thr: the law of total variance,
    ``C_rr = H_rr^-1 + thr_sd^2 s s^T``, ``C_rt = thr_sd^2 s`` with
    ``s = -H_rr^-1 H_rt`` (r: every index but `i_thr`).

    For a positive-definite `H` and ``thr_sd^2 = (H^-1)_tt`` this is ``H^-1``
    itself (the Gaussian's conditional decomposition). It also holds where
    the full `H` says nothing about thr, or says too little: a maximum on a
    wall (thr at an imposed trial's exact velocity, where the likelihood
    jumps and the curvature along thr means nothing) and a profile flatter
    than the curvature (the interval's width / 3.92 is thr's error bar); the
    other parameters then carry thr's uncertainty through `s` instead of
    losing their error bars or keeping the curvature's.

    **Arguments:** `H` of shape `(p, p)` in natural units; `i_thr`; `thr_sd`.
    **Returns:** shape `(p, p)`, NaN where `H_rr` has a non-positive direction
    (`inverse_curvature`).
    """
    p = H.shape[0]
    keep = np.array([k for k in range(p) if k != i_thr])
    C_rr = inverse_curvature(H[np.ix_(keep, keep)])
    s = -C_rr @ H[keep, i_thr]
    var = float(thr_sd) ** 2
    C = np.empty((p, p))
    C[np.ix_(keep, keep)] = C_rr + var * np.outer(s, s)
    C[keep, i_thr] = C[i_thr, keep] = var * s
    C[i_thr, i_thr] = var
    return C
