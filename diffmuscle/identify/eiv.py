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

from . import newton
from .data import FitData
from .likelihood import branch_log_contributions
from .objective import stimulus_u
from .parameterisation import leaf, set_natural
from .threshold import params_at

DECREMENT_TOL = 1e-3  # nats the quadratic model may still promise at convergence: within ~0.05 SE of the maximum
N_NUISANCE = 3  # log sigma_M, log rho, logit q after thr in the likelihood's vector
LOG_RHO_PRIOR = (0.0, 4.0)  # the atom at thr relative to the continuum: weak, N(0, 4^2) on log rho
_LOGIT_Q_PRIOR_SD = 2.0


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


@eqx.filter_jit
def eiv_fit(xf0, template, fixed, data, prior, max_iter: int):
    """Maximum likelihood from ``xf0[e]`` (flat ``[x, thr, log sigma_M, log
    rho, logit q]``) for every experiment e (the leading axis of every
    argument), by damped Newton with the outer-product curvature, as one
    vmapped program. **Returns:** a `newton.NewtonResult` with a leading axis E."""
    model = newton.outer_product_model(_eiv_contributions, _eiv_penalty)

    def one(xf0, template, fixed, data, prior):
        return newton.damped_newton(
            model, _eiv_nll, xf0, template, fixed, data, prior, max_iter=max_iter, gtol=1e-9, decrement_tol=DECREMENT_TOL
        )

    return jax.vmap(one)(xf0, template, fixed, data, prior)


def _eiv_nll_natural(theta, params, layout, data, prior):
    """The same objective in natural units ``[free parameters, thr, log sigma_M, log rho, logit q]``."""
    p = set_natural(params, layout, theta[:-4])
    p = eqx.tree_at(leaf("thr_deg_per_s"), p, theta[-4])
    u = stimulus_u(p, data.stim, data.stim_is_pw)
    c = branch_log_contributions(p, data.angle_deg, data.torque_Nm, u, data.mask, prior, jnp.exp(theta[-3]), theta[-2], theta[-1])
    return -jnp.sum(c) + _eiv_penalty(theta)


@eqx.filter_jit
def _eiv_nll_along(thetas, params, layout, data, prior):
    """The negative log-likelihood at each row of ``thetas[e]`` `(E, K, P)`
    (natural units) of every experiment e, vmapped: `(E, K)`."""
    layout = list(layout)

    def one(thetas, params, data, prior):
        return jax.vmap(lambda th: _eiv_nll_natural(th, params, layout, data, prior))(thetas)

    return jax.vmap(one)(thetas, params, data, prior)


_CHI2_95 = 3.841458820694124  # 95 % quantile of chi-square with one degree of freedom
_THR_PROFILE_POINTS = 41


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
    thetas = jnp.asarray(np.stack([t for _, t in lines]))
    nll = np.asarray(_eiv_nll_along(thetas, params, layout, data, prior))
    return [_interval_from_profile(lines[e][0], nll[e], float(theta[e][i_thr]), gaps[e]) for e in range(len(gaps))]


@eqx.filter_jit
def eiv_hessian(theta, params, layout, data, prior):
    """The exact Hessian of the negative log-likelihood in natural units at
    ``theta[e]`` for every experiment e (leading axes), `(E, P, P)`."""
    layout = list(layout)
    one = jax.hessian(_eiv_nll_natural)
    return jax.vmap(lambda th, p, d, pr: one(th, p, layout, d, pr))(theta, params, data, prior)


def velocity_sd(data: FitData, measured: np.ndarray, sigma_angle_deg: float, T_sp_s: float) -> Array:
    """sd (deg/s) of each recorded velocity (4): ``sqrt(2)*sigma/T`` in trials
    whose angles are measured (load trials), 0 in imposed ones and at k = 0."""
    B, N = data.angle_deg.shape
    sv = np.zeros((B, N))
    sv[measured, 1:] = math.sqrt(2.0) * sigma_angle_deg / T_sp_s
    return jnp.asarray(sv)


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
