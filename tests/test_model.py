"""The discrete model and the continuous plant against an independent
plain-Python implementation, steady states, the rest state and n_sub."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference_impl as ref
from helpers import make_params
from scipy.optimize import brentq

from diffmuscle import (
    ContinuousPlant,
    DiscretePlant,
    SecondOrderLoad,
    StabilityWarning,
    discretise,
    simulate_imposed,
    simulate_load,
)
from diffmuscle.plant import substep_residual

N = 120
K = np.arange(N)
# A burst with a ramp-up and a drop, so velocities of both signs occur.
U_BURST = np.clip(np.where(K < 10, 0.0, np.where(K < 70, 0.2 + 0.02 * (K - 10), 0.0)), 0.0, 1.0)


@pytest.mark.parametrize("kind", ["dynamic", "two_line"])
def test_imposed_matches_plain_loop(kind):
    p = make_params(kind)
    angle = 95.0 + 12.0 * np.sin(2 * np.pi * 0.4 * K * 0.1) + 0.5 * np.cos(1.3 * K)
    out = simulate_imposed(p, angle, U_BURST)
    phis, Ms, As = ref.discrete(p, U_BURST, angle=angle)
    np.testing.assert_allclose(out.torque_Nm, Ms, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.activation, As, rtol=0, atol=1e-12)
    # response at k depends on u_0..u_{k-1} only: A_0 = 0 although u_0 may be > 0
    assert out.activation[0] == 0.0


@pytest.mark.parametrize("kind", ["dynamic", "two_line"])
def test_isometric_matches_plain_loop(kind):
    p = make_params(kind)
    angle = np.full(N, 90.0)
    out = simulate_imposed(p, angle, U_BURST)
    _, Ms, _ = ref.discrete(p, U_BURST, angle=angle)
    np.testing.assert_allclose(out.torque_Nm, Ms, rtol=0, atol=1e-12)
    assert np.all(out.velocity_deg_per_s == 0.0)


@pytest.mark.parametrize("kind", ["dynamic", "two_line"])
def test_discrete_load_matches_plain_loop(kind):
    # A heavy, stiff, well-damped load on which the explicit model is stable.
    p = make_params(kind)
    load = SecondOrderLoad.from_natural(100.0, 2.0, 1.0, 85.0)
    u = 0.3 * U_BURST
    out = simulate_load(p, load, u, DiscretePlant())
    d = discretise(load, 0.1)
    phis, Ms, _ = ref.discrete(p, u, load=(float(d.l1), float(d.l2), float(d.l3), 85.0))
    np.testing.assert_allclose(out.angle_deg, phis, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.torque_Nm, Ms, rtol=0, atol=1e-12)
    assert np.ptp(phis) > 2.0  # the load actually moved


@pytest.mark.parametrize("kind", ["dynamic", "two_line"])
def test_continuous_matches_plain_loop(kind):
    p = make_params(kind)
    load = SecondOrderLoad.from_natural(200.0, 1.0, 2.0, 85.0)
    out = simulate_load(p, load, U_BURST, ContinuousPlant(10))
    phis, Ms = ref.continuous(p, U_BURST, float(load.I_Nm_s2_per_deg), float(load.B_Nm_s_per_deg), 200.0, 85.0, n_sub=10)
    np.testing.assert_allclose(out.angle_deg, phis, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.torque_Nm, Ms, rtol=0, atol=1e-12)
    assert np.ptp(phis) > 10.0


def test_discrete_model_warns_of_its_limit_cycle():
    # MODEL.md: C = 400, zeta = 1, f_n = 3 Hz puts the explicit model in a limit cycle.
    p = make_params("two_line")
    load = SecondOrderLoad.from_natural(400.0, 1.0, 3.0, 85.0)
    u = np.where(K >= 10, 1.0, 0.0)
    with pytest.warns(StabilityWarning, match="limit cycle"):
        out = simulate_load(p, load, u, DiscretePlant())
    jumps = np.abs(np.diff(np.asarray(out.angle_deg)[60:]))
    assert jumps.min() > 1.0  # sample-to-sample alternation, not a settled angle


TABLE_I_LOADS = [(C, z, f) for C in (100.0, 200.0, 400.0) for z in (1.0, 2.0) for f in (1.0, 2.0, 3.0, 4.0)]


def _equilibrium(p, C, nom, u, gain=None):
    """Algebraic steady state at constant u: A = u, v = 0, fv = 1,
    (phi - phi_nom)/G = u*f_angle(phi) + M_p0 - phi/C_p."""
    q = ref.Py(p)
    G = C if gain is None else gain
    return brentq(lambda x: (x - nom) / G - (u * q.fangle(x) + q.Mp0 - x / q.Cp), 0.0, 200.0, xtol=1e-14)


@pytest.mark.parametrize("kind", ["dynamic", "two_line"])
def test_continuous_settles_on_every_table_I_load(kind):
    p = make_params(kind)
    n, u_level, nom = 400, 0.6, 85.0
    loads = [SecondOrderLoad.from_natural(C, z, f, nom) for C, z, f in TABLE_I_LOADS]
    batch = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *loads)
    u = jnp.full((len(loads), n), u_level)
    sim = jax.vmap(lambda ld, uu: simulate_load(p, ld, uu, ContinuousPlant(10)))
    out = sim(batch, u)
    tail = np.asarray(out.angle_deg[:, -20:])
    for i, (C, z, f) in enumerate(TABLE_I_LOADS):
        eq = _equilibrium(p, C, nom, u_level)
        assert np.ptp(tail[i]) < 1e-9, (C, z, f)  # no limit cycle
        assert abs(tail[i, -1] - eq) < 1e-8, (C, z, f, tail[i, -1], eq)
        # it did move well away from rest on the way
        assert abs(eq - float(loads[i].rest_angle_deg(0.05, 1000.0))) > 5.0


def test_discrete_static_equilibrium_has_gain_l3_over_1_minus_l1_l2():
    p = make_params("dynamic")
    load = SecondOrderLoad.from_natural(100.0, 2.0, 1.0, 85.0)
    d = discretise(load, 0.1)
    u_level = 0.25
    out = simulate_load(p, load, np.full(400, u_level), DiscretePlant())
    eq = _equilibrium(p, 100.0, 85.0, u_level, gain=float(d.static_gain_deg_per_Nm))
    assert abs(float(out.angle_deg[-1]) - eq) < 1e-9
    # and not the continuous gain C: the paper's transform has a real static error
    assert abs(eq - _equilibrium(p, 100.0, 85.0, u_level)) > 0.03


def test_isometric_steady_torque():
    p = make_params("dynamic")
    out = simulate_imposed(p, np.full(200, 100.0), np.full(200, 0.4))
    np.testing.assert_allclose(out.torque_Nm[-1], 0.4 * 0.25 + 0.05 - 100.0 / 1000.0, rtol=0, atol=1e-13)


@pytest.mark.parametrize("kind", ["dynamic", "two_line"])
@pytest.mark.parametrize("plant", [DiscretePlant(), ContinuousPlant(10)])
def test_rest_state_stays_at_rest(kind, plant):
    p = make_params(kind)
    load = SecondOrderLoad.from_natural(200.0, 1.0, 3.0, 85.0)
    out = simulate_load(p, load, np.zeros(50), plant)
    rest = float(plant.rest_angle_deg(p, plant.prepare(p, load)))
    np.testing.assert_allclose(out.angle_deg, rest, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.torque_Nm, 0.05 - rest / 1000.0, rtol=0, atol=1e-14)
    np.testing.assert_allclose(out.fv, 1.0, rtol=0, atol=0)


@pytest.mark.parametrize("kind", ["dynamic", "two_line"])
def test_implicit_residual_is_zero_at_every_substep(kind):
    p = make_params(kind)
    load = SecondOrderLoad.from_natural(400.0, 1.0, 3.0, 85.0)
    plant = ContinuousPlant(10)
    h = p.T_sp_s / plant.n_sub

    @jax.jit
    def period(A, phi, v, s):
        def sub(c, _):
            phi, v, s = c
            nphi, nv, ns, _ = plant.substep(p, load, A, phi, v, s)
            return (nphi, nv, ns), (substep_residual(p, load, A, phi, v, s, h, nv), nv)

        return jax.lax.scan(sub, (phi, v, s), None, length=plant.n_sub)

    u = np.where((K >= 10) & (K < 70), 1.0, 0.0)
    state = plant.init(p, load)
    residuals, velocities = [], []
    A1 = A2 = 0.0
    phi, v, s = state.phi_deg, state.v_deg_per_s, state.fv_state
    for k in range(N):
        (phi, v, s), (res, vs) = period(A1, phi, v, s)
        residuals.append(np.asarray(res)), velocities.append(np.asarray(vs))
        A1, A2 = float(p.activation_step(A1, A2, u[k - 1] if k else 0.0)), A1
    res, vel = np.concatenate(residuals), np.concatenate(velocities)
    jump = np.isclose(vel, 8.0, rtol=0, atol=1e-12) if kind == "dynamic" else np.zeros_like(vel, bool)
    assert np.abs(res[~jump]).max() < 1e-12
    assert np.abs(vel).max() > 50.0  # fast movements were exercised


def test_n_sub_10_close_to_n_sub_1000():
    """The stated discretisation error of the physical plant: over Table I
    loads and a maximal burst, n_sub = 10 and 1000 differ by < 1.2 deg in
    angle (< 4 % of the excursion) and < 0.005 N*m in torque."""
    p = make_params("dynamic")
    u = np.where((K >= 10) & (K < 70), 1.0, 0.0)
    for C, z, f in [(400.0, 1.0, 4.0), (100.0, 2.0, 1.0), (200.0, 1.0, 2.0)]:
        load = SecondOrderLoad.from_natural(C, z, f, 85.0)
        a = simulate_load(p, load, u, ContinuousPlant(10))
        b = simulate_load(p, load, u, ContinuousPlant(1000))
        d_angle = float(np.abs(a.angle_deg - b.angle_deg).max())
        assert d_angle < 1.2 and d_angle < 0.04 * float(np.ptp(b.angle_deg))
        assert float(np.abs(a.torque_Nm - b.torque_Nm).max()) < 0.005


def test_continuous_plant_refuses_direct_discrete_load():
    from diffmuscle import DiscreteLoad

    with pytest.raises(ValueError, match="cannot drive"):
        simulate_load(make_params(), DiscreteLoad(1.2, -0.4, 10.0, 85.0), np.zeros(5), ContinuousPlant())


def test_continuous_plant_warns_for_rising_velocity_factor():
    p = make_params("dynamic", h2=-0.004)
    with pytest.warns(StabilityWarning, match="negative damping"):
        simulate_load(p, SecondOrderLoad.from_natural(200.0, 1.0, 2.0, 85.0), np.zeros(5), ContinuousPlant())


@pytest.mark.parametrize("kind", ["dynamic", "two_line"])
@pytest.mark.parametrize("h2", [0.003, 0.0, -0.004])
def test_closed_form_solve_equals_the_piecewise_solve(kind, h2):
    """Each factor's closed-form implicit solve picks the same root as the
    generic piece-by-piece solve, over random coefficients that cover every
    piece, the jump at thr and (h2 < 0) multiple roots."""
    fvel = make_params(kind, h2=h2).f_velocity
    rng = np.random.default_rng(1)
    n = 20000
    alpha = rng.uniform(0.005, 0.2, n)
    beta = rng.uniform(-0.6, 0.3, n)
    K = rng.uniform(0.0, 0.3, n)
    s = np.where(rng.uniform(size=n) < 0.2, 0.0, np.exp(-rng.uniform(0, 3, n)))  # the factor's state (E for dynamic)
    h = 0.01
    v1, fv1, s1 = jax.vmap(lambda a, b, k, ss: fvel.solve_implicit(a, 1.0 / a, b, k, ss, h))(alpha, beta, K, s)
    v2, fv2, s2 = jax.vmap(lambda a, b, k, ss: fvel.solve_by_pieces(a, b, k, ss, h))(alpha, beta, K, s)
    np.testing.assert_allclose(v1, v2, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fv1, fv2, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(s1, s2)
    assert np.sum(np.asarray(v1) > 8.0) > 100 and np.sum(np.asarray(v1) < 0) > 100  # both sides exercised


@pytest.mark.parametrize("kind", ["dynamic", "two_line"])
def test_continuous_plant_gradient_matches_central_differences(kind):
    """The reverse-mode gradient of a continuous-plant trial loss (what
    `bench sim` times) against central differences of the loss, for the
    parameters that enter the substeps: activation, velocity factor, passive
    and f_angle."""
    import equinox as eqx

    from diffmuscle.simulate import load_trial_loss

    p = make_params(kind)
    load = SecondOrderLoad.from_natural(400.0, 1.0, 3.0, 85.0)
    u = np.where((K >= 10) & (K < 70), 0.8, 0.0)
    angle, torque = np.full(N, 95.0), np.full(N, 0.1)
    plant = ContinuousPlant(10)

    def loss(q):
        return load_trial_loss(q, load, u, angle, torque, plant)

    grad = jax.jit(jax.grad(loss))(p)
    getters = [
        lambda q: q.a,
        lambda q: q.f_velocity.h1,
        lambda q: q.f_velocity.h2_s_per_deg,
        lambda q: q.passive.M_p0_Nm,
        lambda q: q.passive.C_p_deg_per_Nm,
        lambda q: q.f_angle.torque_Nm[2],
        (lambda q: q.f_velocity.tau_s) if kind == "dynamic" else (lambda q: q.f_velocity.h3_s_per_deg),
    ]
    loss_jit = jax.jit(loss)
    for get in getters:
        x0 = float(get(p))
        step = 1e-6 * abs(x0)
        if get is getters[5]:
            shifted = lambda d: eqx.tree_at(lambda q: q.f_angle.torque_Nm, p, p.f_angle.torque_Nm.at[2].add(d))  # noqa: E731
        else:
            shifted = lambda d, get=get, x0=x0: eqx.tree_at(get, p, x0 + d)  # noqa: E731
        fd = (float(loss_jit(shifted(step))) - float(loss_jit(shifted(-step)))) / (2 * step)
        assert abs(float(get(grad)) - fd) <= 1e-6 * abs(fd), (float(get(grad)), fd)
