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
v_rec_k)`` needs a prior for the true velocities near thr. A flat prior
biases thr: the true velocities of a burst thin out as they rise (and pile
up at 0 below a low thr), so a flat prior sends too many samples above thr,
and the fit lifts thr to compensate (by about 1 deg/s at an angle sd of
0.1 deg). The prior here has two parts:
- a continuum with a local exponential tilt ``g(v) ~ exp(beta*(v - thr))``,
  ``beta`` the log-density slope of the recorded velocities at thr (a
  Gaussian kernel estimate, smooth in thr; a tilt survives the convolution
  with the noise unchanged). Under it the posterior of ``v`` is
  ``N(v_rec + beta*sigma_v^2, sigma_v^2)``;
- an atom at exactly ``thr`` (the physical plant slides along ``v = thr``
  when ``h2 > 0``), of mass ``rho`` relative to the continuum's density
  times ``sigma_v``, a share ``q`` of it just above thr (sliding chatters
  within a period); both are estimated with the other parameters.
With ``z = (v_rec - thr)/sigma_v`` and ``c = exp(beta*sigma_v*z +
(beta*sigma_v)^2/2)``: ``p_k = (c*Phi(z + beta*sigma_v) + rho*q*phi(z)) /
(c + rho*phi(z))``. Velocities known exactly (imposed trials, ``sigma_v =
0``) switch at the model's own ``v > thr``; then the likelihood is teacher
forcing's least squares.

Approximations, stated: the velocity errors of consecutive samples are
treated as independent (they share an angle sample, correlation -1/2), and
the angle noise is not propagated through ``f_angle``, the passive torque and
``h2*v`` (each well under the torque noise for the paper's sensors; the
README's calibration table shows what this leaves).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.scipy.stats import norm

from ..params import Dynamic, MuscleParams
from ..simulate import simulate_imposed

__all__ = [
    "VelocityPrior",
    "velocity_prior",
    "pad_priors",
    "log_density_slope",
    "upper_branch_probability",
    "branch_log_contributions",
    "branch_log_likelihood",
]

_NEG = -1e30  # log of an impossible state: finite, so no inf - inf in the recursion
_KERNEL_SD = 2.0  # kernel sd of the velocity density, in noise sd
_MIN_BANDWIDTH = 0.25  # deg/s
_LOG_TINY = 1e-150  # probabilities are floored here before the log: 1/p^2 of the second derivative stays finite


def _safe_log(p: Array) -> Array:
    """``log(max(p, tiny))`` with finite derivatives of every order (double where:
    the floored branch never sees a 1/p of 0)."""
    ok = p > _LOG_TINY
    return jnp.where(ok, jnp.log(jnp.where(ok, p, 1.0)), jnp.log(_LOG_TINY))


class VelocityPrior(eqx.Module):
    """What the prior of the true velocities needs from the recordings.

    **Fields:**
    - `sigma_v_deg_per_s`: `(B, N)`, each recorded velocity's noise sd (0: exact).
    - `noisy_v_deg_per_s`: `(M,)`, the noisy recorded velocities whose
      density gives the tilt ``beta`` at thr (masked samples padded with a
      weight of 0 in `weight`).
    - `weight`: `(M,)`, 1 or 0.
    - `bandwidth_deg_per_s`: the kernel's sd.
    """

    sigma_v_deg_per_s: Array
    noisy_v_deg_per_s: Array
    weight: Array
    bandwidth_deg_per_s: Array


def velocity_prior(v_rec: np.ndarray, sigma_v: np.ndarray, mask: np.ndarray) -> VelocityPrior:
    """The [`VelocityPrior`][] of recorded velocities `v_rec` `(B, N)` (deg/s)
    with noise sd `sigma_v` `(B, N)` (0 marks an exact velocity); `mask`
    `(B, N)` selects the samples whose velocity enters the density. The
    kernel's sd is ``2*sigma_v`` (at least 0.25 deg/s): wide enough that the
    atom at thr does not tilt it, narrow enough to follow the density."""
    v_rec, sigma_v, mask = (np.asarray(x, float) for x in (v_rec, sigma_v, mask))
    noisy = (sigma_v > 0) & (mask > 0)
    s = float(np.max(sigma_v[noisy])) if noisy.any() else 0.0
    v = v_rec[noisy] if noisy.any() else np.zeros(1)
    return VelocityPrior(
        jnp.asarray(np.maximum(sigma_v, 0.0)),
        jnp.asarray(v),
        jnp.asarray(np.ones(v.size) if noisy.any() else np.zeros(1)),
        jnp.asarray(max(_KERNEL_SD * s, _MIN_BANDWIDTH)),
    )


def pad_priors(priors: list[VelocityPrior]) -> list[VelocityPrior]:
    """The same priors with their recorded velocities padded (weight 0) to
    one length, so the priors of several experiments stack into one batch."""
    m = max(p.noisy_v_deg_per_s.shape[0] for p in priors)

    def pad(p: VelocityPrior) -> VelocityPrior:
        k = m - p.noisy_v_deg_per_s.shape[0]
        return VelocityPrior(
            p.sigma_v_deg_per_s, jnp.pad(p.noisy_v_deg_per_s, (0, k)), jnp.pad(p.weight, (0, k)), p.bandwidth_deg_per_s
        )

    return [pad(p) for p in priors]


def log_density_slope(prior: VelocityPrior, thr: Array) -> Array:
    """``d log g / dv`` at `thr` of the kernel density of the noisy recorded velocities (1/(deg/s))."""
    b = prior.bandwidth_deg_per_s
    d = (prior.noisy_v_deg_per_s - thr) / b
    k = prior.weight * jnp.exp(-0.5 * d * d)
    total = jnp.sum(k)
    return jnp.where(total > 1e-100, jnp.sum(k * d) / b / jnp.where(total > 1e-100, total, 1.0), 0.0)


def upper_branch_probability(
    prior: VelocityPrior, v_rec: Array, thr: Array, log_rho: Array = -jnp.inf, logit_q: Array = 0.0
) -> Array:
    """``P(v > thr | v_rec)`` for every sample, `(B, N)` (module docstring):
    the tilted continuum plus the share ``q = sigmoid(logit_q)`` of the atom
    ``rho = exp(log_rho)`` at thr; the model's own ``v_rec > thr`` where the
    velocity is exact."""
    noisy = prior.sigma_v_deg_per_s > 0
    sd = jnp.where(noisy, prior.sigma_v_deg_per_s, 1.0)
    bs = log_density_slope(prior, thr) * sd
    z = (v_rec - thr) / sd
    # everything relative to the continuum's density at v_rec, in logs: no under- or overflow
    log_c = bs * z + 0.5 * bs * bs
    log_atom = log_rho + norm.logpdf(z)
    log_den = jnp.logaddexp(log_c, log_atom)
    log_q = jax.nn.log_sigmoid(logit_q)
    log_num = jnp.logaddexp(log_c + norm.logcdf(z + bs), log_atom + log_q)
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
    """
    fvel = params.f_velocity
    if not isinstance(fvel, Dynamic):
        raise ValueError(f"branch_log_contributions needs the dynamic velocity factor, not {type(fvel).__name__}")
    T = params.T_sp_s
    B, N = angle_deg.shape
    # activation (2) and velocity (4) from the model's own imposed step (its branch is summed out below)
    out = jax.vmap(lambda angle, u_trial: simulate_imposed(params, angle, u_trial))(angle_deg, u)
    v = out.velocity_deg_per_s
    gain = out.activation * params.f_angle(angle_deg)
    passive = params.passive(angle_deg)
    up = fvel.above(v)
    p_up = upper_branch_probability(prior, v, fvel.thr_deg_per_s, log_rho, logit_q)
    log_up, log_down = _safe_log(p_up), _safe_log(1.0 - p_up)
    # factor of each clock state: 0 = above thr now, c = 1..N-1 samples since, inf (never)
    clock_s = jnp.arange(1, N, dtype=angle_deg.dtype) * T
    below = fvel.recovery(jnp.exp(-clock_s / fvel.tau_s))
    inv_sd = 1.0 / sigma_M_Nm
    log_norm = -jnp.log(sigma_M_Nm) - 0.5 * jnp.log(2.0 * jnp.pi)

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

    la0 = jnp.full((B, N + 1), _NEG, angle_deg.dtype).at[:, N].set(0.0)
    xs = (gain.T, passive.T, up.T, torque_Nm.T, mask.T, log_up.T, log_down.T)
    _, c = jax.lax.scan(body, la0, xs)
    return c.T
