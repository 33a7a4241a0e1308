"""grad against central finite differences for every parameter, vmap against
a loop, and no retracing when only values change."""

import logging

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import make_params

from diffmuscle import ContinuousPlant, DiscretePlant, SecondOrderLoad, simulate_imposed, simulate_load
from diffmuscle.simulate import load_trial_loss

N = 80
K = np.arange(N)
PW = np.where((K >= 5) & (K < 45), 60.0 + 2.5 * (K - 5), 0.0)  # a pulse-width ramp across the recruitment knots
ANGLE = 98.0 + 9.0 * np.sin(2 * np.pi * 0.3 * K * 0.1)


def _leaf_paths(tree):
    leaves, _ = jax.tree_util.tree_flatten_with_path(tree)
    return [(jax.tree_util.keystr(path), leaf) for path, leaf in leaves]


def _check_grad_fd(loss, params, rel_step=1e-6, rtol=2e-5, grads=None):
    # one compiled gradient (eager, every primitive of the loss compiles on its own)
    grads = jax.jit(jax.grad(loss))(params) if grads is None else grads
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    gflat, _ = jax.flatten_util.ravel_pytree(grads)
    names = []
    for name, leaf in _leaf_paths(params):
        names += [f"{name}[{i}]" for i in range(np.size(leaf))] if np.ndim(leaf) else [name]
    f = jax.jit(lambda x: loss(unravel(x)))
    checked = 0
    for i, name in enumerate(names):
        h = rel_step * max(abs(float(flat[i])), 1e-2)
        e = jnp.zeros_like(flat).at[i].set(h)
        fd = (float(f(flat + e)) - float(f(flat - e))) / (2 * h)
        scale = max(abs(fd), 1e-6 * float(jnp.max(jnp.abs(gflat))), 1e-12)
        assert abs(float(gflat[i]) - fd) <= rtol * scale + 1e-10, (name, float(gflat[i]), fd)
        checked += abs(fd) > 0
    return checked


def test_grad_of_imposed_trial_loss_matches_finite_differences():
    p = make_params("dynamic")
    target = np.asarray(simulate_imposed(p, ANGLE, p.recruitment(PW)).torque_Nm) * 1.03 + 0.002

    def loss(q):
        out = simulate_imposed(q, ANGLE, q.recruitment(PW))
        return jnp.sum((out.torque_Nm - target) ** 2)

    assert _check_grad_fd(loss, p) >= 20  # most parameters move this loss


@pytest.mark.parametrize("kind", ["dynamic", "two_line"])
def test_grad_of_continuous_load_trial_matches_finite_differences(kind):
    p = make_params(kind)
    load = SecondOrderLoad.from_natural(200.0, 1.5, 2.0, 85.0)
    target_angle = np.asarray(simulate_load(p, load, p.recruitment(PW), ContinuousPlant(10)).angle_deg) + 0.3

    def loss(both):
        q, ld = both
        out = simulate_load(q, ld, q.recruitment(PW), ContinuousPlant(10))
        return jnp.sum((out.angle_deg - target_angle) ** 2) + jnp.sum(out.torque_Nm**2)

    assert _check_grad_fd(loss, (p, load)) >= 20  # load parameters included


def test_grad_of_discrete_load_trial_matches_finite_differences():
    p = make_params("two_line")
    load = SecondOrderLoad.from_natural(100.0, 2.0, 1.0, 85.0)
    u = 0.3 * p.recruitment(PW)

    def loss(q):
        return jnp.sum(simulate_load(q, load, u, DiscretePlant()).angle_deg ** 2)

    assert _check_grad_fd(loss, p) >= 8  # u is given, so the recruitment knots do not enter


def _trial_loss_case(kind, plant):
    p = make_params(kind)
    load = SecondOrderLoad.from_natural(100.0, 2.0, 1.0, 85.0)
    u = 0.3 * p.recruitment(PW)
    sim = simulate_load(p, load, u, plant)
    angle = np.asarray(sim.angle_deg) + 0.4 * np.sin(0.7 * K)
    torque = 1.05 * np.asarray(sim.torque_Nm) + 0.01
    return p, load, u, angle, torque


@pytest.mark.parametrize("plant", [DiscretePlant(), ContinuousPlant(10)], ids=["discrete", "continuous"])
@pytest.mark.parametrize("kind", ["dynamic", "two_line"])
def test_grad_of_load_trial_loss_matches_finite_differences_and_the_stored_trajectory(kind, plant):
    # load_trial_loss stores no trajectory and recomputes most of each step in
    # reverse mode; its gradient must equal the one through simulate_load's
    # stored trajectory, and central differences.
    p, load, u, angle, torque = _trial_loss_case(kind, plant)

    def loss(both):
        return load_trial_loss(*both, u, angle, torque, plant)

    def loss_from_trajectory(both):
        out = simulate_load(*both, u, plant)
        return jnp.sum((out.angle_deg - angle) ** 2 + (out.torque_Nm - torque) ** 2)

    np.testing.assert_allclose(jax.jit(loss)((p, load)), jax.jit(loss_from_trajectory)((p, load)), rtol=1e-13)
    grads = jax.jit(jax.grad(loss))((p, load))
    g, g_traj = (jax.flatten_util.ravel_pytree(z)[0] for z in (grads, jax.jit(jax.grad(loss_from_trajectory))((p, load))))
    np.testing.assert_allclose(g, g_traj, rtol=1e-9, atol=1e-12 * float(jnp.max(jnp.abs(g_traj))))
    assert _check_grad_fd(loss, (p, load), grads=grads) >= 10  # muscle and load parameters; u is given


def _stored_per_sample(jaxpr, n_samples):
    """The values the forward scans over `n_samples` stack for reverse mode."""
    count = 0
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "scan" and not eqn.params["reverse"] and eqn.params["length"] == n_samples:
            count += len(eqn.outvars) - eqn.params["num_carry"]
        for sub in eqn.params.values():
            inner = getattr(sub, "jaxpr", sub)
            if hasattr(inner, "eqns"):
                count += _stored_per_sample(inner, n_samples)
    return count


def test_reverse_mode_of_the_discrete_trial_loss_keeps_the_carry_and_three_values_per_sample():
    # model.SAVED_IN_REVERSE as the checkpoint policy: at most the carry's 6
    # values (state and sum) and f_angle, fv and the torque per sample,
    # instead of the ~24 intermediates JAX would store.
    p, load, u, angle, torque = _trial_loss_case("dynamic", DiscretePlant())
    jaxpr = jax.make_jaxpr(jax.grad(lambda q: load_trial_loss(q, load, u, angle, torque)))(p)
    assert 3 <= _stored_per_sample(jaxpr.jaxpr, N) <= 9


def _batch(trees):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def test_vmap_over_parameters_and_loads_equals_a_loop():
    plist = [make_params("dynamic", a=a, h2=h2) for a, h2 in [(0.15, 0.0), (0.22, 0.002), (0.3, 0.001)]]
    lists = [SecondOrderLoad.from_natural(C, z, f, 85.0) for C, z, f in [(100.0, 1.0, 1.0), (200.0, 2.0, 3.0), (400.0, 1.0, 4.0)]]
    u = np.stack([np.where((K >= 10) & (K < 50), lvl, 0.0) for lvl in (0.3, 0.7, 1.0)])
    batched = eqx.filter_vmap(lambda p, ld, uu: simulate_load(p, ld, uu, ContinuousPlant(10)))(_batch(plist), _batch(lists), u)
    for i in range(3):
        single = simulate_load(plist[i], lists[i], u[i], ContinuousPlant(10))
        np.testing.assert_allclose(batched.angle_deg[i], single.angle_deg, rtol=0, atol=1e-12)
        np.testing.assert_allclose(batched.torque_Nm[i], single.torque_Nm, rtol=0, atol=1e-12)


class _CompileCounter(logging.Handler):
    def __init__(self):
        super().__init__()
        self.count = 0

    def emit(self, record):
        if "Compiling" in record.getMessage():
            self.count += 1


@pytest.mark.parametrize("plant", [DiscretePlant(), ContinuousPlant(10)])
def test_new_parameter_values_do_not_recompile(plant):
    load = SecondOrderLoad.from_natural(100.0, 2.0, 1.0, 85.0)  # stable for the discrete model
    u = np.full(N, 0.3)
    simulate_load(make_params("dynamic", a=0.2), load, u, plant)  # warm up
    simulate_imposed(make_params("dynamic", a=0.2), ANGLE, u)
    handler = _CompileCounter()
    logger = logging.getLogger("jax")
    logger.addHandler(handler)
    try:
        with jax.log_compiles(True):
            for a, h2, C in [(0.25, 0.001, 90.0), (0.12, 0.003, 110.0)]:
                simulate_load(make_params("dynamic", a=a, h2=h2), SecondOrderLoad.from_natural(C, 2.0, 1.0, 80.0), u, plant)
                simulate_imposed(make_params("dynamic", a=a, h2=h2), ANGLE + 1.0, u)
    finally:
        logger.removeHandler(handler)
    assert handler.count == 0
