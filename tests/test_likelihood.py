"""The branch-summed likelihood against brute force over every branch history,
and against teacher forcing's Gaussian likelihood when the velocities are exact."""

import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import norm as sp_norm

from diffmuscle.identify.fit import teacher_torque
from diffmuscle.identify.likelihood import (
    branch_log_contributions,
    branch_log_likelihood,
    continuum_grid,
    deconvolve,
    known_clock_factor,
    log_continuum_density,
    upper_branch_probability,
    velocity_prior,
)
from diffmuscle.io import shipped_params
from diffmuscle.params import Dynamic
from diffmuscle.simulate import simulate_imposed


def _truth(h2):
    p = shipped_params("cat_soleus_default")
    fv = p.f_velocity
    return eqx.tree_at(lambda q: q.f_velocity, p, Dynamic(fv.h1, h2, fv.tau_s, 6.3, fv.h3_s_per_deg))


def _brute(params, angle, torque, u, mask, p_up, sM):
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
    v = np.concatenate([[0.0], np.diff(angle)]) / 0.1
    prior = velocity_prior(v[None], sv[None], np.ones((1, n)))
    p_up = np.asarray(upper_branch_probability(prior, jnp.asarray(v)[None], params.f_velocity.thr_deg_per_s))[0]
    assert np.all((p_up > 0) & (p_up < 1) | (sv == 0))
    got = branch_log_likelihood(params, *(jnp.asarray(x)[None] for x in (angle, torque, u, mask)), prior, jnp.asarray(sM))
    want = _brute(params, angle, torque, u, mask, p_up, sM)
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
    v = np.concatenate([np.zeros((B, 1)), np.diff(angle, axis=1)], axis=1) / 0.1
    prior = velocity_prior(v, np.zeros((B, n)), mask)
    got = branch_log_likelihood(params, *(jnp.asarray(x) for x in (angle, torque, u, mask)), prior, jnp.asarray(sM))
    np.testing.assert_allclose(float(got), want, rtol=1e-12)


@pytest.mark.parametrize("h2", [0.003, -0.001])
def test_known_clock_factor_is_the_models_own_step(h2):
    """The closed-form clock of exact velocities against the factor the
    model's imposed step carries sample by sample (`simulate_imposed`)."""
    params = _truth(h2)
    rng = np.random.default_rng(6)
    angle = 95 + np.cumsum(rng.normal(0.4, 0.6, (4, 50)), axis=1)  # crossings of thr = 6.3 both ways
    angle[2] = 95.0 - 0.05 * np.arange(50)  # never above: the recovered factor 1
    u = rng.uniform(0.2, 1.0, (4, 50))
    out = jax.vmap(lambda a, b: simulate_imposed(params, a, b))(jnp.asarray(angle), jnp.asarray(u))
    got = known_clock_factor(params.f_velocity, out.velocity_deg_per_s, params.T_sp_s)
    np.testing.assert_allclose(np.asarray(got), np.asarray(out.fv), rtol=1e-13, atol=1e-15)
    assert np.all(np.asarray(got)[2] == 1.0) and np.any(np.asarray(out.velocity_deg_per_s) > 6.3)


def test_only_the_noisy_trials_run_the_recursion():
    """Trials of exact velocities mixed with noisy ones of other lengths: the
    likelihood that runs the recursion over the noisy block only (their
    first samples, teacher forcing's Gaussian elsewhere) equals the one that
    runs it over every trial and sample, sample by sample and in its
    gradient; a prior whose mask misses a noisy trial's torque gives NaN."""
    params = _truth(0.002)
    rng = np.random.default_rng(8)
    B, n = 4, 20
    angle = 95 + np.cumsum(rng.normal(0.6, 0.5, (B, n)), axis=1)  # velocities around thr = 6.3
    u = rng.uniform(0.2, 1, (B, n))
    torque = rng.normal(0.1, 0.05, (B, n))
    mask = np.ones((B, n))
    mask[1, 12:] = mask[3, 16:] = 0.0  # noisy trials of 12 and 16 samples
    mask[3, 7] = 0.0
    sv = np.zeros((B, n))
    sv[[1, 3], 1:] = 0.9
    v = np.concatenate([np.zeros((B, 1)), np.diff(angle, axis=1)], axis=1) / 0.1
    prior = velocity_prior(v, sv, mask)
    assert prior.noisy_trials == (1, 3) and prior.noisy_length == 16
    fields = ("sigma_v_deg_per_s", "grid_start_deg_per_s", "spacing_deg_per_s", "log_weight", "log_rest")
    whole = type(prior)(*(getattr(prior, f) for f in fields))  # no block: every trial, every sample
    assert whole.noisy_trials is None
    args = [jnp.asarray(x) for x in (angle, torque, u, mask)]

    @jax.jit
    def total_and_grad(prior, thr, sM):
        # the contributions and the gradient of their sum in thr and sigma_M: one program a prior
        def total(thr, sM):
            p = eqx.tree_at(lambda q: q.f_velocity.thr_deg_per_s, params, thr)
            c = branch_log_contributions(p, *args, prior, sM, jnp.log(0.7), 0.4)
            return jnp.sum(c), c

        return jax.value_and_grad(total, argnums=(0, 1), has_aux=True)(thr, sM)

    x = (jnp.asarray(6.3), jnp.asarray(0.03))
    (_, got), g_got = total_and_grad(prior, *x)
    (_, want), g_want = total_and_grad(whole, *x)
    assert np.all(np.isfinite(np.asarray(got)))
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(g_got), np.asarray(g_want), rtol=1e-11)
    # thr moves the noisy trials' likelihood (the block is not scored as exact)
    assert float(g_want[0]) != 0.0
    # a torque past the block, which the prior's mask did not have
    narrow = mask.copy()
    narrow[3, 14:] = 0.0
    short = velocity_prior(v, sv, narrow)
    assert short.noisy_length == 14
    assert np.all(np.isnan(np.asarray(total_and_grad(short, *x)[0][1])))


def test_deconvolved_prior_against_the_exact_posterior_and_continuous_in_thr():
    # true velocities thinning out as they rise (density ~ exp(-0.15 v) on [0, 40]): a flat prior
    # sends too many recorded velocities above thr
    rng = np.random.default_rng(2)
    lam, sd, thr = 0.15, 0.7, 8.0
    true = -np.log(1 - rng.uniform(size=4000) * (1 - np.exp(-lam * 40))) / lam
    v_rec = true + rng.normal(0, sd, true.size)
    probe = np.linspace(5.0, 11.0, 25)
    # the probes ride along masked out: they get a probability but do not enter the deconvolution
    v_all = np.concatenate([v_rec, probe])[None]
    mask = np.concatenate([np.ones(v_rec.size), np.zeros(probe.size)])[None]
    prior = velocity_prior(v_all, np.full(v_all.shape, sd), mask)
    ubp = jax.jit(upper_branch_probability)  # one program for every call below (eager, each op compiles)
    # no rest in these data (the atom takes a little of the density's edge at 0), and the
    # continuum's density follows the true one near thr
    assert float(jnp.exp(prior.log_rest)) < 0.03
    dens_thr = lam * np.exp(-lam * thr) / (1 - np.exp(-lam * 40))
    np.testing.assert_allclose(float(jnp.exp(log_continuum_density(prior, thr))), dens_thr, rtol=0.15)
    grid = np.linspace(0, 40, 80001)
    dens = np.exp(-lam * grid)

    def exact_posterior(x):
        w = dens * sp_norm.pdf(x, grid, sd)
        return w[grid > thr].sum() / w.sum()

    want = np.array([exact_posterior(x) for x in probe])
    got = np.asarray(ubp(prior, jnp.asarray(v_all), thr, -jnp.inf, 0.0))[0, v_rec.size :]
    flat = sp_norm.cdf((probe - thr) / sd)
    assert np.max(np.abs(got - want)) < 0.02, np.c_[probe, got, want, flat]
    assert np.max(np.abs(flat - want)) > 0.04
    # an atom at thr, all of it below (q -> 0), pulls P(above) down near thr and nowhere up
    at_thr = np.asarray(ubp(prior, jnp.asarray(v_all), thr, jnp.log(2.0), -30.0))[0, v_rec.size :]
    assert np.all(at_thr <= got + 1e-12) and np.any(at_thr < got - 0.05)
    # smooth in thr: the derivative against central differences
    v = jnp.asarray(v_all)
    f = jax.jit(lambda t: upper_branch_probability(prior, v, t, jnp.log(0.5), 0.3)[0])
    t0, h = 7.37, 1e-6
    fd = (np.asarray(f(t0 + h)) - np.asarray(f(t0 - h))) / (2 * h)
    np.testing.assert_allclose(np.asarray(jax.jacfwd(f)(jnp.asarray(t0))), fd, atol=1e-6)
    p_all = np.asarray(f(t0))
    assert np.all((p_all >= 0) & (p_all <= 1))
    # exact velocities switch at the model's own v > thr
    exact = velocity_prior(v_all, np.zeros(v_all.shape), mask)
    np.testing.assert_array_equal(np.asarray(ubp(exact, v, 5.0, -jnp.inf, 0.0)), (v_all > 5.0).astype(float))


def _rest_slide_sample(rng, n, sd):
    """A load trial's velocities: 35 % resting at exactly 0, 20 % sliding at exactly
    thr = 4.3, 45 % spread over a burst (normal around 0, sd 15); recorded with noise sd `sd`.
    **Returns:** ``(kind, v_rec)``, kind 0 at rest, 1 sliding, 2 in the burst."""
    kind = rng.choice(3, size=n, p=[0.35, 0.2, 0.45])
    true = np.where(kind == 0, 0.0, np.where(kind == 1, 4.3, rng.normal(0.0, 15.0, n)))
    return kind, true + rng.normal(0.0, sd, n)


@pytest.mark.parametrize(("sd", "tol"), [(1.41, 0.08), (0.28, 0.02)])
def test_rest_mass_and_probabilities_of_a_rest_and_slide_mixture(sd, tol):
    # a low thr at an angle sd of 0.1 deg (sigma_v 1.41): rest three noise sd below thr; and 0.02 deg
    rng = np.random.default_rng(11)
    thr = 4.3
    kind, v_rec = _rest_slide_sample(rng, 3000, sd)
    s = np.full(v_rec.size, sd)
    means = continuum_grid(float(v_rec.min()), float(v_rec.max()), max(sd, 0.5))
    _, w_rest, w_pile, pile = deconvolve(v_rec, s, means)
    # the masses of rest and of the pile, and where the pile is (the continuum's Gaussians, sd
    # wide, take a little of both at the larger noise)
    assert abs(w_rest - np.mean(kind == 0)) < tol, w_rest
    assert abs(w_pile - np.mean(kind == 1)) < tol, w_pile
    assert abs(pile - thr) < 0.1 * sd / 0.28, pile
    probe = np.linspace(-2.0, 9.0, 45)
    v_all = np.concatenate([v_rec, probe])[None]
    mask = np.concatenate([np.ones(v_rec.size), np.zeros(probe.size)])[None]
    prior = velocity_prior(v_all, np.full(v_all.shape, sd), mask)
    np.testing.assert_allclose(float(jnp.exp(prior.log_rest)), w_rest / (1 - w_pile), rtol=1e-3)
    # p_k against the exact posterior under the true prior, the atom at thr given its true mass
    # (0.2 of all, 0.2/0.8 of the prior's rest and continuum = rho*h(thr)*sd) and all of it
    # below thr (sliding counts as v <= thr)
    h_thr = float(jnp.exp(log_continuum_density(prior, thr)))
    log_rho = np.log(0.2 / 0.8 / (h_thr * sd))
    got = np.asarray(upper_branch_probability(prior, jnp.asarray(v_all), thr, log_rho, -40.0))[0, v_rec.size :]
    grid = np.linspace(-80, 80, 160001)
    dv = grid[1] - grid[0]
    cont = 0.45 * sp_norm.pdf(grid, 0.0, 15.0)

    def exact(x):
        lik = cont * sp_norm.pdf(x, grid, sd)
        num = np.sum(lik[grid > thr]) * dv
        return num / (np.sum(lik) * dv + 0.35 * sp_norm.pdf(x, 0.0, sd) + 0.2 * sp_norm.pdf(x, thr, sd))

    want = np.array([exact(x) for x in probe])
    assert np.max(np.abs(got - want)) < 0.03, np.c_[probe, got, want]


def test_probability_is_the_posterior_of_its_own_prior():
    # the closed form against a direct numerical integral of the posterior under the prior it holds
    rng = np.random.default_rng(4)
    sd, thr, rho, q = 1.0, 3.7, 2.5, 0.3
    _, v_rec = _rest_slide_sample(rng, 1500, sd)
    probe = np.linspace(-3.0, 9.0, 31)
    v_all = np.concatenate([v_rec, probe])[None]
    mask = np.concatenate([np.ones(v_rec.size), np.zeros(probe.size)])[None]
    prior = velocity_prior(v_all, np.full(v_all.shape, sd), mask)
    w = np.asarray(jnp.exp(prior.log_weight))
    d = float(prior.spacing_deg_per_s)
    m = float(prior.grid_start_deg_per_s) + d * np.arange(w.size)
    t = np.full(w.size, d)
    w_rest = float(jnp.exp(prior.log_rest))
    np.testing.assert_allclose(w.sum() + w_rest, 1.0, rtol=1e-12)
    live = w > 0  # the padding's Gaussians weigh exactly 0
    w, m, t = w[live], m[live], t[live]
    grid = thr + 5e-4 * np.arange(-246000, 234001)  # -119.3 .. 120.7 deg/s, thr a node
    h = np.zeros(grid.size)
    for wj, mj, tj in zip(w, m, t, strict=True):
        # each Gaussian over its own +-15 sd (beyond, it weighs < 1e-49 of its peak)
        lo, hi = np.searchsorted(grid, [mj - 15 * tj, mj + 15 * tj])
        h[lo:hi] += wj * sp_norm.pdf(grid[lo:hi], mj, tj)
    h_thr = float(h[grid == thr][0])
    np.testing.assert_allclose(float(jnp.exp(log_continuum_density(prior, thr))), h_thr, rtol=1e-6)
    atom = rho * h_thr * sd

    def posterior_above(x):
        f = h * sp_norm.pdf(x, grid, sd)
        above = grid >= thr
        num = np.trapezoid(f[above], grid[above]) + q * atom * sp_norm.pdf(x, thr, sd)
        den = np.trapezoid(f, grid) + w_rest * sp_norm.pdf(x, 0.0, sd) + atom * sp_norm.pdf(x, thr, sd)
        return num / den

    want = np.array([posterior_above(x) for x in probe])
    logit_q = np.log(q / (1 - q))
    v = jnp.asarray(v_all)
    f = lambda t: upper_branch_probability(prior, v, t, np.log(rho), logit_q)[0, v_rec.size :]  # noqa: E731
    f, g, h = jax.jit(f), jax.jit(jax.jacfwd(f)), jax.jit(jax.jacfwd(jax.jacrev(f)))  # each compiled once
    t0 = jnp.asarray(thr)
    np.testing.assert_allclose(np.asarray(f(t0)), want, rtol=1e-6, atol=1e-12)
    # its first and second derivatives in thr (written by hand) against central differences
    eps = 1e-5
    np.testing.assert_allclose(np.asarray(g(t0)), (np.asarray(f(t0 + eps)) - np.asarray(f(t0 - eps))) / (2 * eps), atol=1e-8)
    np.testing.assert_allclose(np.asarray(h(t0)), (np.asarray(g(t0 + eps)) - np.asarray(g(t0 - eps))) / (2 * eps), atol=1e-7)
