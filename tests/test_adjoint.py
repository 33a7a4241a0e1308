"""The continuous plant's hand-written reverse pass (`diffmuscle.adjoint`)
against JAX's reverse mode of the plain computations: the velocity factor's
solve on every branch, and whole trial losses with every input differentiated."""

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import make_params

from diffmuscle import ContinuousPlant, SecondOrderLoad, simulate_load
from diffmuscle.simulate import load_trial_loss

N = 60
K = np.arange(N)


@pytest.mark.parametrize("h2", [0.01, 0.0])
def test_solve_vjp_equals_reverse_mode_of_the_solve_on_every_branch(h2):
    """`Dynamic.solve_implicit_vjp` against `jax.vjp` of `solve_implicit`,
    over random coefficients that reach the root below thr, the line above
    it, the zero factor above it and the jump at thr."""
    fvel = make_params("dynamic", h2=h2).f_velocity
    rng = np.random.default_rng(2)
    n = 20000
    alpha = rng.uniform(0.005, 0.2, n)
    beta = rng.uniform(-1.0, 0.3, n)
    K_ = rng.uniform(0.0, 0.3, n)
    E = np.where(rng.uniform(size=n) < 0.2, 0.0, np.exp(-rng.uniform(0, 3, n)))
    ct = rng.normal(size=(3, n))
    h = 0.01

    def solve(al, ia, b, k, e, f):
        v, fv, e_new = f.solve_implicit(al, ia, b, k, e, h)
        return v, fv, e_new

    def by_autodiff(al, b, k, e, c):
        out, vjp = jax.vjp(solve, al, 1.0 / al, b, k, e, fvel)
        ct_in = vjp(tuple(c))
        return out[0], ct_in

    v, (c_al, c_ia, c_b, c_k, c_e, c_f) = jax.vmap(by_autodiff)(alpha, beta, K_, E, ct.T)
    q = np.exp(-h / float(fvel.tau_s))
    mine = jax.vmap(lambda al, b, k, e, vv, c: fvel.solve_implicit_vjp(q, al, 1.0 / al, b, k, e, vv, *c))(
        alpha, beta, K_, E, v, ct.T
    )
    (m_al, m_ia, m_b, m_k, m_e), (m_h1, m_h2, m_thr, m_q) = mine
    for got, want in ((m_al, c_al), (m_ia, c_ia), (m_b, c_b), (m_k, c_k), (m_e, c_e), (m_h1, c_f.h1), (m_h2, c_f.h2_s_per_deg)):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(m_thr, c_f.thr_deg_per_s, rtol=1e-12, atol=1e-12)
    # q = exp(-h/tau): the cotangent of tau is that of q times dq/dtau
    np.testing.assert_allclose(m_q * q * h / float(fvel.tau_s) ** 2, c_f.tau_s, rtol=1e-12, atol=1e-12)
    v = np.asarray(v)
    above = v > 8.0
    line = float(fvel.h1) - h2 * v
    # every branch is exercised
    assert np.sum(v < 8.0) > 100 and np.sum(v == 8.0) > 100 and np.sum(above & (line > 0)) > 100
    assert h2 == 0.0 or np.sum(above & (line <= 0)) > 100


def test_trial_loss_gradient_in_every_input_equals_reverse_mode_through_the_trajectory():
    """The loss's gradient in the parameters, the load, the recruitment and
    both recorded series equals `jax.grad` through `simulate_load`'s stored
    trajectory (plain reverse mode), on a light load that crosses thr often."""
    p = make_params("dynamic", h2=0.01)
    load = SecondOrderLoad.from_natural(400.0, 0.3, 4.0, 85.0)
    plant = ContinuousPlant(10)
    u = np.where((K >= 10) & (K < 35), 0.9, 0.0) + np.where((K >= 45) & (K < 50), 0.5, 0.0)
    sim = simulate_load(p, load, u, plant)
    angle = np.asarray(sim.angle_deg) + 0.4 * np.sin(0.7 * K)
    torque = 1.05 * np.asarray(sim.torque_Nm) + 0.01

    def loss(args):
        q, ld, uu, a, m = args
        return load_trial_loss(q, ld, uu, a, m, plant)

    def loss_from_trajectory(args):
        q, ld, uu, a, m = args
        out = simulate_load(q, ld, uu, plant)
        return jnp.sum((out.angle_deg - a) ** 2 + (out.torque_Nm - m) ** 2)

    args = (p, load, jnp.asarray(u), jnp.asarray(angle), jnp.asarray(torque))
    (value, g), (value_traj, g_traj) = (jax.jit(jax.value_and_grad(f))(args) for f in (loss, loss_from_trajectory))
    np.testing.assert_allclose(value, value_traj, rtol=1e-13)
    g, g_traj = (jax.flatten_util.ravel_pytree(x)[0] for x in (g, g_traj))
    scale = float(jnp.max(jnp.abs(g_traj)))
    np.testing.assert_allclose(g, g_traj, rtol=1e-10, atol=1e-13 * scale)
    assert int(jnp.sum(g_traj != 0)) > 3 * N  # the series' cotangents are there, not just the parameters'
