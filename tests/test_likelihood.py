"""The branch-summed likelihood against brute force over every branch history,
and against teacher forcing's Gaussian likelihood when the velocities are exact."""

import itertools

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import norm as sp_norm

from diffmuscle.identify.fit import teacher_torque
from diffmuscle.identify.likelihood import branch_log_likelihood, upper_branch_log_probs
from diffmuscle.io import shipped_params
from diffmuscle.params import Dynamic

import equinox as eqx


def _truth(h2):
    p = shipped_params("cat_soleus_default")
    fv = p.f_velocity
    return eqx.tree_at(lambda q: q.f_velocity, p, Dynamic(fv.h1, h2, fv.tau_s, 6.3, fv.h3_s_per_deg))


def _brute(params, angle, torque, u, mask, sv, sM, log_rho):
    """Sum over all 2^N branch sequences of one trial, in NumPy."""
    T = float(params.T_sp_s)
    fv = params.f_velocity
    h1, h2, tau, thr = (float(x) for x in (fv.h1, fv.h2_s_per_deg, fv.tau_s, fv.thr_deg_per_s))
    a = float(params.a)
    n = angle.size
    v = np.concatenate([[0.0], np.diff(angle)]) / T
    up_prev = np.concatenate([[0.0], u[:-1]])
    A = np.zeros(n)
    A1 = A2 = 0.0
    for k in range(n):
        A[k] = 2 * a * A1 - a * a * A2 + (1 - a) ** 2 * up_prev[k]
        A1, A2 = A[k], A1
    g = A * np.asarray(params.f_angle(jnp.asarray(angle)))
    pas = np.asarray(params.passive(jnp.asarray(angle)))
    z = (v - thr) / np.maximum(sv, 1e-9)
    rho = np.exp(log_rho)
    p_up = sp_norm.cdf(z) / (1 + rho * sp_norm.pdf(z))
    total = 0.0
    for seq in itertools.product([0, 1], repeat=n):
        prob, like, s = 1.0, 1.0, np.inf
        for k in range(n):
            if seq[k]:
                prob *= p_up[k]
                f = max(h1 - h2 * v[k], 0.0)
                s = 0.0
            else:
                prob *= 1 - p_up[k]
                s = s + T
                f = 1 - (1 - h1) * np.exp(-s / tau)
            if mask[k]:
                like *= sp_norm.pdf(torque[k], g[k] * f + pas[k], sM)
        total += prob * like
    return np.log(total)


@pytest.mark.parametrize("h2", [0.003, -0.001])
def test_matches_brute_force_over_branch_histories(h2):
    rng = np.random.default_rng(3)
    params = _truth(h2)
    n = 9
    angle = 90 + np.cumsum(rng.normal(0.6, 0.35, n))  # velocities scattered around thr = 6.3
    u = rng.uniform(0.2, 1.0, n)
    mask = np.ones(n)
    mask[4] = 0.0
    sv = np.full(n, 0.8)
    sv[0] = 0.0
    torque = rng.normal(0.1, 0.02, n)
    sM = 0.01
    for log_rho in (-40.0, 0.7):
        got = branch_log_likelihood(
            params, *(jnp.asarray(x)[None] for x in (angle, torque, u, mask, sv)), jnp.asarray(sM), jnp.asarray(log_rho)
        )
        want = _brute(params, angle, torque, u, mask, sv, sM, log_rho)
        np.testing.assert_allclose(float(got), want, rtol=1e-10)


def test_exact_velocities_give_teacher_forcing_gaussian():
    params = _truth(0.002)
    rng = np.random.default_rng(5)
    B, n = 3, 40
    angle = 95 + np.cumsum(rng.normal(0.5, 0.6, (B, n)), axis=1)
    u = rng.uniform(0, 1, (B, n))
    torque = rng.normal(0.1, 0.05, (B, n))
    mask = (rng.uniform(size=(B, n)) > 0.1).astype(float)
    sM = 0.02
    model, _ = teacher_torque(params, jnp.asarray(angle), jnp.asarray(u))
    r = (torque - np.asarray(model)) / sM
    want = np.sum(mask * (-np.log(sM) - 0.5 * np.log(2 * np.pi) - 0.5 * r**2))
    got = branch_log_likelihood(
        params, *(jnp.asarray(x) for x in (angle, torque, u, mask)), jnp.zeros((B, n)), jnp.asarray(sM), jnp.asarray(-60.0)
    )
    np.testing.assert_allclose(float(got), want, rtol=1e-12)


def test_branch_probabilities():
    v = jnp.linspace(-3, 3, 13)
    lu, ld = upper_branch_log_probs(v, 0.5, 0.7, jnp.log(2.0))
    z = (np.asarray(v) - 0.5) / 0.7
    den = 1 + 2.0 * sp_norm.pdf(z)
    np.testing.assert_allclose(np.exp(lu), sp_norm.cdf(z) / den, rtol=1e-12)
    np.testing.assert_allclose(np.exp(lu) + np.exp(ld), 1.0, rtol=1e-12)
