"""The errors-in-variables likelihood of recorded torques under the dynamic factor.

With teacher forcing the torque at sample k is predicted from the recorded
angles, so a noisy angle makes a noisy velocity (4), and near ``thr`` a
sample can take the wrong branch of the dynamic factor (19). Worse, the
branch resets the recovery clock ``s``, so one wrong sample moves the
predicted torque of every later sample of its trial. A first-order
error-propagation term cannot describe that: the error is a discrete event.

This module sums over the branch histories exactly. The clock, counted in
samples since the last sample above ``thr`` (``c = 0`` at such a sample,
``c = inf`` before the first), is a discrete hidden state; it follows a
Markov chain (to 0 with probability ``p_k`` of "above" at sample k, else
``c + 1``), and the recorded torque at k is Gaussian around the model's
torque in state ``c``. The forward recursion of that hidden Markov model
gives the likelihood in ``O(N^2)`` per trial of N samples, batched over the
trials and differentiable (`branch_log_contributions`).

**Probability of the upper branch** (`VelocityPrior`). The recorded velocity
is ``v_rec = v + e``, ``e ~ N(0, sigma_v^2)``, so ``p_k = P(v_k > thr |
v_rec_k)`` needs a prior for the true velocities. Those of load trials are
far from a smooth density: many samples rest at exactly 0 (the load's
equilibrium, stimulus off), many slide at exactly thr (the physical plant
slides along ``v = thr`` when ``h2 > 0``), few lie between. A flat prior
biases thr (the true velocities of a burst thin out as they rise, so it
sends too many samples above thr). So did a continuum with a local
exponential tilt (the log-slope at thr of a Gaussian kernel estimate 2
sigma_v wide, the estimator before this one): on a truth with thr 4.3 deg/s
at an angle sd of 0.1 deg (sigma_v 1.41 deg/s) the kernel blurred the pile
at rest into the continuum at thr, gave the resting samples a real chance
of being above thr (each a spurious reset of the clock) and the likelihood,
with every other parameter at the truth, preferred thr 0.7-1 deg/s higher
(likelihood ratio 5-12 at the truth). The prior here is deconvolved from
the recorded velocities once, before the fit, and held fixed
(`velocity_prior`, `deconvolve`): EM on the recorded velocities (each
convolved with its noise) of a mixture of
- an atom at exactly 0 of mass ``w_0`` (rest);
- an atom at a free location ``a``, kept in [max(2 sigma_v, 0.5), 50]
  deg/s so that it cannot take the rest (the pile of sliding samples,
  wherever it is: the prior does not assume thr);
- a continuum ``h``: Gaussians on a uniform grid of spacing ``d =
  max(sigma_v, 0.5 deg/s)`` over the recorded range, each of sd ``d``, so
  that ``h`` is smooth on the scale of the noise;
its masses from uniform ones, 500 iterations (an early-stopped, smoothed
NPMLE), the best of 6 starts of ``a``, every continuum weight floored at
1e-6. The pile is then left out (rest and continuum renormalised), and
- the likelihood adds an atom at exactly the ``thr`` it is evaluated at, of
  mass ``rho*h(thr)*sigma_v``, a share ``q`` of it just above thr (sliding
  chatters within a period); both are estimated with the other parameters.
On the truth above (seeds 0-5, the other parameters at the truth) the
likelihood ratio at the true thr is then 0.0-3.4, its maximum 0-0.6 deg/s
high; full fits hold the truth in all 6 intervals (before: none).
Under Gaussian j (mean ``m_j``) the posterior of ``v`` is Gaussian, mean
``mu_j = (m_j*s^2 + v_rec*d^2)/(d^2 + s^2)``, sd ``r = d*s/sqrt(d^2 + s^2)``
(``s = sigma_v``), so with ``w_j(v_rec) = w_j N(v_rec; m_j, d^2 + s^2)``:
``p_k = (sum_j w_j(v_rec) Phi((mu_j - thr)/r) + c q) / (sum_j w_j(v_rec) +
w_0 N(v_rec; 0, s^2) + c)``, ``c = rho h(thr) s N(v_rec; thr, s^2)``: closed
form and smooth in thr (on the scale of ``r``, at least ``s/sqrt(2)``). Each
sample sums over its 24 nearest Gaussians (the others weigh less than
``exp(-30)`` of them), and the continuum's tail and its two derivatives in
thr are written by hand (`_log_upper_tail`), so that the fit's forward-mode
Jacobians and Hessian, tens of tangents, cost an array of the samples'
shape each. Velocities known exactly (imposed trials, ``sigma_v = 0``)
switch at the model's own ``v > thr``; then the likelihood is teacher
forcing's least squares.

Approximations, stated: the prior is an empirical-Bayes estimate from the
same recordings, held fixed (its own uncertainty is not propagated), and
one prior serves every noisy sample of an experiment; the velocity errors
of consecutive samples are treated as independent (they share an angle
sample, correlation -1/2), and the angle noise is not propagated through
``f_angle``, the passive torque and ``h2*v`` (each well under the torque noise for the paper's sensors; the
README's calibration table shows what this leaves).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.scipy.stats import norm

from .._dtypes import as_array
from ..params import Dynamic, MuscleParams
from ..simulate import simulate_imposed

__all__ = [
    "VelocityPrior",
    "velocity_prior",
    "pad_priors",
    "continuum_grid",
    "deconvolve",
    "log_continuum_density",
    "upper_branch_probability",
    "branch_log_contributions",
    "branch_log_likelihood",
    "known_clock_factor",
]

_NEG = -1e30  # log of an impossible state: finite, so no inf - inf in the recursion
_THR_RANGE_DEG_PER_S = (-10.0, 50.0)  # the continuum's grid covers at least this: where thr can lie
_MIN_SPACING = 0.5  # deg/s: the grid's spacing is max(sigma_v, this)
_WINDOW = 24  # Gaussians per sample, its velocity's neighbours: the others weigh < exp(-30) of them
_EM_ITERATIONS = 500
_PILE_STARTS = 6  # EM starts of the pile's location, from max(2 sigma_v, 0.5) to 20 deg/s
_WEIGHT_FLOOR = 1e-6  # of every continuum weight: log h(thr) stays finite
_LOG_TINY = 1e-150  # probabilities are floored here before the log: 1/p^2 of the second derivative stays finite
_MIN_GRID = 4096  # Gaussians the continuum is padded to at least (2,048 deg/s at the finest spacing)


def _safe_log(p: Array) -> Array:
    """``log(max(p, tiny))`` with finite derivatives of every order (double where:
    the floored branch never sees a 1/p of 0)."""
    ok = p > _LOG_TINY
    return jnp.where(ok, jnp.log(jnp.where(ok, p, 1.0)), jnp.log(_LOG_TINY))


class VelocityPrior(eqx.Module):
    """The prior of the true velocities (module docstring), and each recorded
    velocity's noise sd.

    **Fields:**
    - `sigma_v_deg_per_s`: `(B, N)`, each recorded velocity's noise sd (0: exact).
    - `grid_start_deg_per_s`, `spacing_deg_per_s`: the continuum's Gaussians
      have means ``start + j*spacing`` and sd `spacing`, j = 0 .. J-1.
    - `log_weight`: `(J,)`, their log masses (padded ones -1e30).
    - `log_rest`: the log mass of the atom at exactly 0.
    - `noisy_trials` (static): the trials with a noisy velocity, and
      `noisy_length` (static) the samples of theirs that carry a torque (one
      past the last); `None` for both: every trial and sample. Only these
      trials need the branch-summed recursion; the others' clocks are known
      and their likelihood is teacher forcing's (`branch_log_contributions`).

    The masses (continuum and rest) sum to 1; the atom at thr is the likelihood's.
    """

    sigma_v_deg_per_s: Array
    grid_start_deg_per_s: Array
    spacing_deg_per_s: Array
    log_weight: Array
    log_rest: Array
    noisy_trials: tuple[int, ...] | None = eqx.field(static=True, default=None)
    noisy_length: int | None = eqx.field(static=True, default=None)


def continuum_grid(v_min: float, v_max: float, spacing: float) -> np.ndarray:
    """The means (deg/s) of the continuum's Gaussians: `spacing` apart over the
    recorded range [`v_min`, `v_max`] and `_THR_RANGE_DEG_PER_S`, half a
    window more on each side."""
    lo = min(v_min, _THR_RANGE_DEG_PER_S[0]) - 0.5 * _WINDOW * spacing
    hi = max(v_max, _THR_RANGE_DEG_PER_S[1]) + 0.5 * _WINDOW * spacing
    start = spacing * np.floor(lo / spacing)
    return start + spacing * np.arange(int(np.ceil((hi - start) / spacing)) + 1)


def _window(v, start, spacing, n):
    """Indices `(..., K)` of the `_WINDOW` Gaussians (of `n`) nearest to each `v`
    (NumPy or JAX arrays alike; `K = min(_WINDOW, n)`)."""
    xp = jnp if isinstance(v, jax.Array) else np
    k = min(_WINDOW, n)
    i0 = xp.clip(xp.round((v - start) / spacing).astype(int) - k // 2, 0, n - k)
    return i0[..., None] + xp.reshape(xp.arange(k), (1,) * i0.ndim + (k,))


def _normal_pdf(x, m, sd):
    return np.exp(-0.5 * ((x - m) / sd) ** 2) / (sd * np.sqrt(2.0 * np.pi))


def deconvolve(v: np.ndarray, s: np.ndarray, means: np.ndarray, n_iter: int = _EM_ITERATIONS):
    """EM for the masses of an atom at 0, a movable atom (the pile of sliding
    samples, wherever it is: its location kept in [max(2 sigma_v, 0.5), 50]
    deg/s, away from rest) and the Gaussians of means `means` (a uniform
    grid, sd its spacing) that, each convolved with its sample's noise (sd
    `s`), best explain the recorded velocities `v`: maximum likelihood over
    the masses (from uniform ones, stopped after `n_iter` iterations) and
    the pile's location (the best of `_PILE_STARTS` starts).
    **Returns:** ``(w, w_rest, w_pile, pile_deg_per_s)``, the masses summing to 1."""
    import scipy.sparse  # here, not at import: 0.2-0.3 s that only a noisy fit needs

    d = float(means[1] - means[0])
    idx = _window(v, float(means[0]), d, means.size)
    sd = np.sqrt(d * d + s * s)[:, None]
    K = idx.shape[1]
    # each sample's likelihood under the Gaussians of its window, as a sparse (samples x
    # Gaussians) matrix: the E-step's mixture density and the M-step's sums over samples are
    # then two sparse products an iteration (each Gaussian's new mass is its old one times
    # its summed likelihood over the samples' densities), about 3x faster than gathering
    # w[idx] and scattering back with bincount
    L = scipy.sparse.csr_matrix(
        (_normal_pdf(v[:, None], means[idx], sd).ravel(), idx.ravel(), np.arange(0, v.size * K + 1, K)),
        shape=(v.size, means.size),
    )
    LT = L.T.tocsr()
    lik_rest = _normal_pdf(v, 0.0, s)[:, None]
    lo, hi = max(2.0 * float(s.max()), _MIN_SPACING), _THR_RANGE_DEG_PER_S[1]
    # the starts of the pile's location run side by side, one column each: the same
    # iterations, a sixth of the NumPy calls (a sparse product takes all columns at once)
    a = np.linspace(lo, max(20.0, lo), _PILE_STARTS)
    n = means.size + 2
    w, w_rest, w_pile = np.full((means.size, a.size), 1.0 / n), np.full(a.size, 1.0 / n), np.full(a.size, 1.0 / n)
    vc, sc = v[:, None], s[:, None]
    for _ in range(n_iter):
        lik_pile = _normal_pdf(vc, a, sc)
        inv = 1.0 / np.maximum(L @ w + lik_rest * w_rest + lik_pile * w_pile, 1e-300)
        r0, ra = lik_rest * w_rest * inv, lik_pile * w_pile * inv
        w = w * (LT @ inv) / v.size
        w_rest, w_pile = r0.mean(axis=0), ra.mean(axis=0)
        mass = ra.sum(axis=0)
        moved = mass > 1e-12
        a = np.where(moved, np.clip(np.sum(ra * vc, axis=0) / np.where(moved, mass, 1.0), lo, hi), a)
    lik_pile = _normal_pdf(vc, a, sc)
    log_lik = np.sum(np.log(np.maximum(L @ w + lik_rest * w_rest + lik_pile * w_pile, 1e-300)), axis=0)
    b = int(np.argmax(log_lik))  # the first of equal maxima, as the starts' order
    return w[:, b], float(w_rest[b]), float(w_pile[b]), float(a[b])


def velocity_prior(v_rec: np.ndarray, sigma_v: np.ndarray, mask: np.ndarray) -> VelocityPrior:
    """The [`VelocityPrior`][] of recorded velocities `v_rec` `(B, N)` (deg/s)
    with noise sd `sigma_v` `(B, N)` (0 marks an exact velocity); `mask`
    `(B, N)`, the fit's (1 where a torque enters), selects the samples whose
    velocity enters the deconvolution (`deconvolve`, on the grid of
    `continuum_grid` with spacing ``max(sigma_v, 0.5)``) and bounds the
    samples the branch-summed recursion runs over (`noisy_length`; a torque
    the likelihood meets past it, where this mask had none, makes its value
    NaN, never a silently different one). The pile EM finds is left out (the
    likelihood puts its own atom at thr), the rest renormalised. Without
    noisy samples the weights are uniform (no probability uses them)."""
    v_rec, sigma_v, mask = (np.asarray(x, float) for x in (v_rec, sigma_v, mask))
    noisy = (sigma_v > 0) & (mask > 0)
    rows = np.flatnonzero((sigma_v > 0).any(axis=1))
    carries = np.flatnonzero((mask[rows] > 0).any(axis=0)) if rows.size else np.zeros(0, int)
    length = int(carries[-1]) + 1 if carries.size else 1
    if noisy.any():
        v, s = v_rec[noisy], sigma_v[noisy]
        means = continuum_grid(float(v.min()), float(v.max()), max(float(s.max()), _MIN_SPACING))
        w, w_rest, _, _ = deconvolve(v, s, means)
    else:
        means = continuum_grid(0.0, 0.0, 1.0)
        w, w_rest = np.ones(means.size), 1.0
    w = np.maximum(w, _WEIGHT_FLOOR * max(float(w.sum()), 1e-300))
    total = w.sum() + w_rest
    # the grid padded (weight 0) to one size, a power of two beyond it: experiments whose
    # recorded ranges differ (another muscle, another seed) share one shape and one compiled
    # fit; a sample's window reads `_WINDOW` of them whatever the size
    log_w = np.full(1 << int(np.ceil(np.log2(max(w.size, _MIN_GRID)))), _NEG)
    log_w[: w.size] = np.log(w / total)
    return VelocityPrior(
        as_array(np.maximum(sigma_v, 0.0)),
        as_array(means[0]),
        as_array(means[1] - means[0]),
        as_array(log_w),
        as_array(np.log(max(w_rest / total, 1e-300))),
        tuple(int(b) for b in rows),
        length,
    )


def pad_priors(priors: list[VelocityPrior]) -> list[VelocityPrior]:
    """The same priors with their continua padded (log weight -1e30) to one
    number of Gaussians, and one block of noisy trials (the union of theirs,
    the longest length: the recursion is exact for an exact velocity too), so
    the priors of several experiments stack into one batch."""
    m = max(p.log_weight.shape[0] for p in priors)
    if any(p.noisy_trials is None for p in priors):
        rows, length = None, None
    else:
        rows = tuple(sorted(set().union(*(p.noisy_trials for p in priors))))
        length = max(p.noisy_length for p in priors)

    def pad(p: VelocityPrior) -> VelocityPrior:
        k = m - p.log_weight.shape[0]
        log_w = as_array(np.pad(np.asarray(p.log_weight), (0, k), constant_values=_NEG))  # on the host: no program
        return VelocityPrior(p.sigma_v_deg_per_s, p.grid_start_deg_per_s, p.spacing_deg_per_s, log_w, p.log_rest, rows, length)

    return [pad(p) for p in priors]


def log_continuum_density(prior: VelocityPrior, v: Array) -> Array:
    """``log h(v)``, the continuum's density (1/(deg/s)) at `v` (any shape), over every Gaussian."""
    v = jnp.asarray(v)
    d = prior.spacing_deg_per_s
    means = prior.grid_start_deg_per_s + d * jnp.arange(prior.log_weight.shape[0], dtype=v.dtype)
    log_w = jnp.reshape(prior.log_weight, (1,) * v.ndim + (-1,))
    return jax.nn.logsumexp(log_w + norm.logpdf(v[..., None], jnp.reshape(means, log_w.shape), d), axis=-1)


def _log_ndtr(u: Array) -> Array:
    """``log Phi(u)``: from ``erfc`` down to u = -30 (``Phi`` ~ 1e-198), the
    asymptotic series below (relative error < 1e-10); several times cheaper
    than `norm.logcdf`."""
    far = u < -30.0
    uc = jnp.where(far, -30.0, u)
    e = 0.5 * jax.scipy.special.erfc(jnp.abs(uc) / np.sqrt(2.0))  # Phi(-|u|)
    near = jnp.where(uc > 0.0, jnp.log1p(-e), jnp.log(e))
    uf = jnp.where(far, u, -30.0)
    z = 1.0 / (uf * uf)
    tail = -0.5 * uf * uf - jnp.log(-uf) - 0.5 * np.log(2.0 * np.pi) + jnp.log1p(-z * (1.0 - 3.0 * z))
    return jnp.where(far, tail, near)


def _log_tail_terms(thr, log_w, mu, r):
    u = (mu - thr) / r
    return u, log_w + norm.logpdf(u) - jnp.log(r)


@jax.custom_jvp
def _log_upper_tail(thr, log_w, mu, r):
    """``log sum_j exp(log_w_j) Phi((mu_j - thr)/r_j)`` over the last axis.

    Only `thr` has a derivative (the others are data, their tangents
    ignored): written by hand, so that forward-mode tangents of many
    parameters (the fit's Jacobians and Hessian) cost an array of the
    samples' shape each, not one of every sample's Gaussians."""
    return jax.nn.logsumexp(log_w + _log_ndtr((mu - thr) / r), axis=-1)


@jax.custom_jvp
def _upper_tail_slope(thr, log_w, mu, r):
    """``d/dthr`` of `_log_upper_tail`: ``-sum_j w_j phi(u_j)/r_j / sum_j w_j Phi(u_j)``."""
    g = _log_upper_tail(thr, log_w, mu, r)
    _, log_d = _log_tail_terms(thr, log_w, mu, r)
    return -jnp.sum(jnp.exp(log_d - g[..., None]), axis=-1)


@_log_upper_tail.defjvp
def _log_upper_tail_jvp(primals, tangents):
    return _log_upper_tail(*primals), _upper_tail_slope(*primals) * tangents[0]


@_upper_tail_slope.defjvp
def _upper_tail_slope_jvp(primals, tangents):
    thr, log_w, mu, r = primals
    g = _log_upper_tail(*primals)
    g1 = _upper_tail_slope(*primals)
    u, log_d = _log_tail_terms(thr, log_w, mu, r)
    # d/dthr of -sum_j w_j phi(u_j)/r_j is -sum_j w_j u_j phi(u_j)/r_j^2; divided by the tail, less g1^2
    g2 = -jnp.sum(jnp.exp(log_d - g[..., None]) * u / r, axis=-1) - g1 * g1
    return g1, g2 * tangents[0]


def upper_branch_probability(
    prior: VelocityPrior, v_rec: Array, thr: Array, log_rho: Array = -jnp.inf, logit_q: Array = 0.0
) -> Array:
    """``P(v > thr | v_rec)`` for every sample, `(B, N)` (module docstring):
    the deconvolved continuum (each sample's `_WINDOW` nearest Gaussians)
    and the atom at rest, plus the share ``q = sigmoid(logit_q)`` of the atom
    of mass ``rho*h(thr)*sigma_v`` (``rho = exp(log_rho)``) at thr; the
    model's own ``v_rec > thr`` where the velocity is exact."""
    noisy = prior.sigma_v_deg_per_s > 0
    s = jnp.where(noisy, prior.sigma_v_deg_per_s, 1.0)
    d = prior.spacing_deg_per_s
    idx = _window(jax.lax.stop_gradient(v_rec), prior.grid_start_deg_per_s, d, prior.log_weight.shape[0])
    m = prior.grid_start_deg_per_s + d * idx.astype(v_rec.dtype)
    sk, vk = s[..., None], v_rec[..., None]
    var = d * d + sk * sk
    # each Gaussian's share of v_rec, and the posterior of v under it
    log_w = prior.log_weight[idx] + norm.logpdf(vk, m, jnp.sqrt(var))
    mu = (m * sk * sk + vk * d * d) / var
    r = d * sk / jnp.sqrt(var)
    log_w, mu, r = (jax.lax.stop_gradient(x) for x in (log_w, mu, jnp.broadcast_to(r, mu.shape)))
    log_cont_up = _log_upper_tail(thr, log_w, mu, r)
    log_cont = jax.nn.logsumexp(log_w, axis=-1)
    log_rest = prior.log_rest + norm.logpdf(v_rec, 0.0, s)
    log_atom = log_rho + log_continuum_density(prior, thr) + jnp.log(s) + norm.logpdf(v_rec, thr, s)
    log_den = jnp.logaddexp(jnp.logaddexp(log_cont, log_rest), log_atom)
    log_num = jnp.logaddexp(log_cont_up, log_atom + jax.nn.log_sigmoid(logit_q))
    log_num = jnp.where(thr < 0.0, jnp.logaddexp(log_num, log_rest), log_num)  # rest is above a negative thr
    p_noisy = jnp.clip(jnp.exp(log_num - log_den), 0.0, 1.0)
    return jnp.where(noisy, p_noisy, (v_rec > thr).astype(v_rec.dtype))


def branch_log_likelihood(params: MuscleParams, *args) -> Array:
    """The log-likelihood: the sum of [`branch_log_contributions`][] (same arguments)."""
    return jnp.sum(branch_log_contributions(params, *args))


def branch_log_contributions(
    params: MuscleParams,
    angle_deg: Array,
    torque_Nm: Array,
    u: Array,
    mask: Array,
    prior: VelocityPrior,
    sigma_M_Nm: Array,
    log_rho: Array = -jnp.inf,
    logit_q: Array = 0.0,
) -> Array:
    """Log-likelihood of the recorded torques, the branch histories summed out,
    in prediction-error form: ``c[b, k] = log p(M_k | M_0..M_{k-1})`` of trial b.

    **Arguments** (B trials padded to N samples):
    - `params`: a `MuscleParams` with a `Dynamic` velocity factor.
    - `angle_deg`, `torque_Nm`, `u`, `mask`: `(B, N)`; `u` the recruitment of
      each sample's stimulation, `mask` 1 where a torque enters.
    - `prior`: the [`VelocityPrior`][] of the recorded velocities.
    - `sigma_M_Nm`: torque noise sd (scalar).
    - `log_rho`, `logit_q`: the atom at thr (see `upper_branch_probability`).

    **Returns:** `c` of shape `(B, N)` (0 at masked samples); its sum is the log-likelihood.

    Only the trials with a noisy velocity (``prior.noisy_trials``, their
    first ``prior.noisy_length`` samples) run the recursion: in the others
    every velocity is exact, the clock is known, and the likelihood is
    teacher forcing's Gaussian around the model's torque with the clock
    known (`known_clock_factor`), which the recursion would give to 1e-150
    at ``O(N^2)`` the cost. In Methods B's experiment that is 12 of 34
    trials and 76 of 100 samples: a fifth of the recursion's work.
    """
    fvel = params.f_velocity
    if not isinstance(fvel, Dynamic):
        raise ValueError(f"branch_log_contributions needs the dynamic velocity factor, not {type(fvel).__name__}")
    B, N = angle_deg.shape
    # activation (2) and velocity (4) from the model's own imposed step (only these: its
    # factor and torque would be traced and compiled for nothing); the branch is summed out below
    out = jax.vmap(lambda angle, u_trial: simulate_imposed(params, angle, u_trial))(angle_deg, u)
    inv_sd = 1.0 / sigma_M_Nm
    log_norm = -jnp.log(sigma_M_Nm) - 0.5 * jnp.log(2.0 * jnp.pi)
    rows, length = prior.noisy_trials, prior.noisy_length
    if rows is None:
        rows, length = tuple(range(B)), N
    gain = out.activation * params.f_angle(angle_deg)
    passive = params.passive(angle_deg)
    whole = len(rows) == B and length == N
    if not whole:
        known = gain * known_clock_factor(fvel, out.velocity_deg_per_s, params.T_sp_s) + passive
        c = mask * (log_norm - 0.5 * jnp.square((torque_Nm - known) * inv_sd))
        if not rows:
            return c

    idx = np.asarray(rows)

    def block(z):
        return z if whole else z[idx, :length]

    v, gain, passive = block(out.velocity_deg_per_s), block(gain), block(passive)
    prior_b = eqx.tree_at(lambda p: p.sigma_v_deg_per_s, prior, block(prior.sigma_v_deg_per_s))
    p_up = upper_branch_probability(prior_b, v, fvel.thr_deg_per_s, log_rho, logit_q)
    fup, torque_b, mask_b = fvel.above(v), block(torque_Nm), block(mask)
    c_b = _branch_recursion(fvel, params.T_sp_s, gain, passive, fup, torque_b, mask_b, p_up, inv_sd, log_norm)
    if whole:
        return c_b
    # a torque past the block in a noisy trial (a prior built with another mask) would be
    # scored with a known clock: NaN instead of a silently different likelihood
    past = jnp.any(mask[idx, length:] > 0)
    return jnp.where(past, jnp.nan, c.at[idx, :length].set(c_b))


def known_clock_factor(fvel: Dynamic, v: Array, T_sp_s) -> Array:
    """The dynamic factor (19) of trials whose velocities `v` `(B, N)` are
    known exactly, in closed form: the clock is the samples since the last
    ``v > thr`` (a running maximum, no scan), ``E = exp(-s/tau)``, 0 before
    the first, as the factor's own step carries it. The branch recursion's
    states use the same expressions (`branch_log_contributions`)."""
    up = v > fvel.thr_deg_per_s
    k = jax.lax.broadcasted_iota(jnp.int32, v.shape, v.ndim - 1)
    last = jax.lax.cummax(jnp.where(up, k, -1), axis=v.ndim - 1)
    E = jnp.where(last >= 0, jnp.exp(-(k - last) * T_sp_s / fvel.tau_s), 0.0)
    return jnp.where(up, fvel.above(v), fvel.recovery(E))


def _branch_recursion(fvel, T, gain, passive, fup, torque_Nm, mask, p_up, inv_sd, log_norm) -> Array:
    """The forward recursion over the clock of trials `(B, N)` (module
    docstring): ``c[b, k] = log p(M_k | M_0..M_{k-1})``, `(B, N)`."""
    B, N = gain.shape
    log_up, log_down = _safe_log(p_up), _safe_log(1.0 - p_up)
    # factor of each clock state: 0 = above thr now, c = 1..N-1 samples since, inf (never)
    clock_s = jnp.arange(1, N, dtype=gain.dtype) * T
    below = fvel.recovery(jnp.exp(-clock_s / fvel.tau_s))

    def body(la, x):
        g, p, fup, M, m, lu, ld = x
        fv = jnp.concatenate([fup[:, None], jnp.broadcast_to(below, (B, N - 1)), jnp.ones((B, 1), la.dtype)], axis=1)
        r = (M[:, None] - (g[:, None] * fv + p[:, None])) * inv_sd
        log_e = m[:, None] * (log_norm - 0.5 * r * r)
        # transition: to clock 0 with P(above), else one sample older; inf stays inf
        pred = jnp.concatenate([lu[:, None], ld[:, None] + la[:, : N - 1], ld[:, None] + la[:, N:]], axis=1)
        joint = pred + log_e
        top = jax.lax.stop_gradient(jnp.max(joint, axis=1))
        c = top + jnp.log(jnp.sum(jnp.exp(joint - top[:, None]), axis=1))
        return joint - c[:, None], c

    la0 = jnp.full((B, N + 1), _NEG, gain.dtype).at[:, N].set(0.0)
    xs = (gain.T, passive.T, fup.T, torque_Nm.T, mask.T, log_up.T, log_down.T)
    _, c = jax.lax.scan(body, la0, xs)
    return c.T
