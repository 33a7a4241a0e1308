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
trials, differentiable, and smooth in ``thr`` (through ``p_k``), so thr has
a gradient and a curvature like every other parameter.

**Probability of the upper branch.** The recorded velocity is
``v_rec = v + e`` with ``e ~ N(0, sigma_v^2)``. Near ``thr`` the true
velocities of a load trial are a continuum plus a point mass at exactly
``thr``: the physical plant slides along ``v = thr`` for whole periods when
``h2 > 0`` (MODEL.md: the root ``v = thr`` counts as ``v <= thr``). With a
locally flat continuum of density ``g`` and a point mass ``pi`` at thr,
``P(above | v_rec) = Phi(z) / (1 + rho*phi(z))``, ``z = (v_rec - thr)/sigma_v``,
``rho = pi/(g*sigma_v)`` (dimensionless, estimated with the rest: ``rho = 0``
is the flat prior). Sliding chatters within a period, so a sample of a
sliding period can also end just above thr: a share ``q`` of the point mass
(estimated too) is counted above, ``P(above) = (Phi(z) + rho*q*phi(z)) /
(1 + rho*phi(z))``. Without angle noise (``sigma_v = 0``) the switch is the
model's own ``v > thr``, and the likelihood is teacher forcing's least squares.

Approximations, stated: the velocity errors of consecutive samples are
treated as independent (they share an angle sample, correlation -1/2), and
the angle noise is not propagated through ``f_angle``, the passive torque and
``h2*v`` (each well under the torque noise for the paper's sensors; see the
README's calibration table for what this leaves).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array
from jax.scipy.stats import norm

from ..params import Dynamic, MuscleParams
from ..simulate import previous_inputs

__all__ = ["activation", "upper_branch_log_probs", "branch_log_contributions", "branch_log_likelihood"]

_NEG = -1e30  # log of an impossible state: finite, so no inf - inf in the recursion
_SIGMA_V_FLOOR = 1e-9  # deg/s: a noise-free velocity still gives a finite z


def activation(params: MuscleParams, u: Array) -> Array:
    """Activation ``A_k`` (2) of stimulations `u` of shape `(B, N)`, at rest before k = 0."""
    u_prev = previous_inputs(u)

    def body(carry, up):
        A1, A2 = carry
        A = params.activation_step(A1, A2, up)
        return (A, A1), A

    zero = jnp.zeros(u.shape[0], u.dtype)
    _, A = jax.lax.scan(body, (zero, zero), u_prev.T)
    return A.T


def upper_branch_log_probs(v_rec: Array, thr: Array, sigma_v: Array, log_rho: Array, logit_q: Array = 0.0) -> tuple[Array, Array]:
    """``(log P(v > thr | v_rec), log P(v <= thr | v_rec))`` elementwise.

    `v_rec` (deg/s), `sigma_v` (deg/s, 0 for an exact velocity) broadcast
    together; `log_rho` the log of the point mass at thr relative to the
    continuum (module docstring; very negative for a flat prior); `logit_q`
    the logit of the share of that point mass that lies just above thr.
    """
    z = (v_rec - thr) / jnp.maximum(sigma_v, _SIGMA_V_FLOOR)
    point = log_rho + norm.logpdf(z)
    log_den = jax.nn.softplus(point)  # log(1 + rho*phi(z))
    log_q, log_1mq = jax.nn.log_sigmoid(logit_q), jax.nn.log_sigmoid(-logit_q)
    log_up = jnp.logaddexp(norm.logcdf(z), point + log_q) - log_den
    log_down = jnp.logaddexp(norm.logcdf(-z), point + log_1mq) - log_den
    return log_up, log_down


def branch_log_likelihood(params: MuscleParams, *args) -> Array:
    """The log-likelihood: the sum of [`branch_log_contributions`][] (same arguments)."""
    return jnp.sum(branch_log_contributions(params, *args))


def branch_log_contributions(
    params: MuscleParams,
    angle_deg: Array,
    torque_Nm: Array,
    u: Array,
    mask: Array,
    sigma_v_deg_per_s: Array,
    sigma_M_Nm: Array,
    log_rho: Array,
    logit_q: Array = 0.0,
) -> Array:
    """Log-likelihood of the recorded torques, the branch histories summed out,
    in prediction-error form: ``c[b, k] = log p(M_k | M_0..M_{k-1})`` of trial b.

    **Arguments** (B trials padded to N samples):
    - `params`: a `MuscleParams` with a `Dynamic` velocity factor.
    - `angle_deg`, `torque_Nm`, `u`, `mask`: `(B, N)`; `u` the recruitment of
      each sample's stimulation, `mask` 1 where a torque enters.
    - `sigma_v_deg_per_s`: `(B, N)`, sd of each recorded velocity (0 exact).
    - `sigma_M_Nm`: torque noise sd (scalar).
    - `log_rho`, `logit_q`: the point mass at thr and its share just above
      it (see `upper_branch_log_probs`).

    **Returns:** `c` of shape `(B, N)` (0 at masked samples); its sum is the log-likelihood.
    """
    fvel = params.f_velocity
    if not isinstance(fvel, Dynamic):
        raise ValueError(f"branch_log_likelihood needs the dynamic velocity factor, not {type(fvel).__name__}")
    T = params.T_sp_s
    B, N = angle_deg.shape
    zero = jnp.zeros_like(angle_deg[:, :1])
    v = jnp.concatenate([zero, jnp.diff(angle_deg, axis=1)], axis=1) / T
    gain = activation(params, u) * params.f_angle(angle_deg)
    passive = params.passive(angle_deg)
    up = fvel.above(v)
    log_up, log_down = upper_branch_log_probs(v, fvel.thr_deg_per_s, sigma_v_deg_per_s, log_rho, logit_q)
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
        c = jax.nn.logsumexp(joint, axis=1)
        return joint - c[:, None], c

    la0 = jnp.full((B, N + 1), _NEG, angle_deg.dtype).at[:, N].set(0.0)
    xs = (gain.T, passive.T, up.T, torque_Nm.T, mask.T, log_up.T, log_down.T)
    _, c = jax.lax.scan(body, la0, xs)
    return c.T
