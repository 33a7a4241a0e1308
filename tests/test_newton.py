"""The damped Newton loop against closed forms: linear least squares, the
Rosenbrock minimum, and a Gaussian likelihood whose outer-product curvature
and maximum are known."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffmuscle.identify import newton


def test_linear_least_squares_is_lstsq():
    rng = np.random.default_rng(0)
    A = jnp.asarray(rng.normal(size=(40, 5)) * np.array([1, 10, 1e-2, 1e3, 1]))  # badly scaled columns
    b = jnp.asarray(rng.normal(size=40))

    def res(x):
        return A @ x - b

    model = newton.least_squares_model(res)
    out = jax.jit(lambda x0: newton.damped_newton(model, lambda x: 0.5 * jnp.sum(res(x) ** 2), x0, max_iter=50))(jnp.zeros(5))
    want = np.linalg.lstsq(np.asarray(A), np.asarray(b), rcond=None)[0]
    np.testing.assert_allclose(np.asarray(out.x), want, rtol=1e-9)
    assert bool(out.converged)


def test_held_coordinates_stay_and_the_rest_is_the_reduced_least_squares():
    rng = np.random.default_rng(1)
    A = jnp.asarray(rng.normal(size=(40, 5)) * np.array([1, 3, 0.5, 10, 1]))
    b = jnp.asarray(rng.normal(size=40))

    def res(x):
        return A @ x - b

    model = newton.least_squares_model(res)
    x0 = jnp.asarray([0.3, -0.2, 0.7, 1e-2, 0.1])

    def solve(x0, held):  # the mask is a value: one program for every mask
        return newton.damped_newton(model, lambda x: 0.5 * jnp.sum(res(x) ** 2), x0, max_iter=50, held=held)

    run = jax.jit(solve)
    for held in ([False, False, True, False, False], [True, False, False, False, True], [False] * 5):
        h = np.asarray(held)
        out = run(x0, jnp.asarray(h))
        # with x[h] fixed, the rest solves the least squares of b - A[:, h] x0[h] on A[:, ~h]
        An, Ah = np.asarray(A)[:, ~h], np.asarray(A)[:, h]
        want = np.linalg.lstsq(An, np.asarray(b) - Ah @ np.asarray(x0)[h], rcond=None)[0]
        np.testing.assert_allclose(np.asarray(out.x)[~h], want, rtol=1e-7)
        assert np.array_equal(np.asarray(out.x)[h], np.asarray(x0)[h])  # exactly where they were
        assert bool(out.converged)
    assert run._cache_size() == 1


def test_rosenbrock_from_many_starts_vmapped():
    def f(x):
        return (1 - x[0]) ** 2 + 100 * (x[1] - x[0] ** 2) ** 2

    model = newton.hessian_model(f)
    starts = jnp.asarray([[-1.2, 1.0], [2.0, -1.0], [0.0, 0.0], [1.5, 2.5]])
    out = jax.jit(jax.vmap(lambda x0: newton.damped_newton(model, f, x0, max_iter=200, gtol=1e-12)))(starts)
    np.testing.assert_allclose(np.asarray(out.x), 1.0, atol=1e-7)
    assert bool(jnp.all(out.converged))
    assert int(jnp.max(out.n_iter)) < 200


def test_outer_product_model_of_gaussian_likelihood():
    # c_k = log N(y_k; mu, exp(ls)^2): the maximum is the sample mean and sd
    y = jnp.asarray(np.random.default_rng(1).normal(3.0, 2.0, 500))

    def contrib(x):
        mu, ls = x
        return -0.5 * ((y - mu) / jnp.exp(ls)) ** 2 - ls - 0.5 * jnp.log(2 * jnp.pi)

    def penalty(x):
        return 0.0 * x[0]

    def nll(x):
        return -jnp.sum(contrib(x))

    model = newton.outer_product_model(contrib, penalty)
    out = jax.jit(lambda x0: newton.damped_newton(model, nll, x0, max_iter=100))(jnp.asarray([0.0, 0.0]))
    np.testing.assert_allclose(float(out.x[0]), float(jnp.mean(y)), rtol=1e-8)
    np.testing.assert_allclose(float(jnp.exp(out.x[1])), float(jnp.std(y)), rtol=1e-8)
    # at the maximum the outer product estimates the Fisher information n/sigma^2 for mu
    _, _, H = model(out.x)
    n, s2 = y.size, float(jnp.var(y))
    np.testing.assert_allclose(float(H[0, 0]), n / s2, rtol=0.15)


def test_exact_diagonal_of_the_outer_product_model_is_the_hessians_where_larger():
    # the Gaussian likelihood again: the diagonal of an `exact` coordinate is max(outer product, jax.hessian)
    y = jnp.asarray(np.random.default_rng(2).normal(1.0, 0.5, 300))

    def contrib(x):
        mu, ls, k = x
        return -0.5 * ((y - mu - k * y**2) / jnp.exp(ls)) ** 2 - ls

    def penalty(x):
        return 0.5 * x[2] ** 2

    def nll(x):
        return -jnp.sum(contrib(x)) + penalty(x)

    for x in (jnp.asarray([0.7, -0.4, 0.1]), jnp.asarray([0.2, 0.3, 0.0])):
        f0, g0, H0 = newton.outer_product_model(contrib, penalty)(x)
        f1, g1, H1 = newton.outer_product_model(contrib, penalty, exact=(-2,))(x)
        H = jax.hessian(nll)(x)
        assert float(f1) == float(f0) and np.array_equal(np.asarray(g1), np.asarray(g0))
        assert float(H1[1, 1]) == pytest.approx(max(float(H0[1, 1]), float(H[1, 1])), rel=1e-12)
        off = ~np.eye(3, dtype=bool)
        np.testing.assert_array_equal(np.asarray(H1)[off], np.asarray(H0)[off])
        assert np.all(np.linalg.eigvalsh(np.asarray(H1)) > 0)  # still positive definite
    assert float(H[1, 1]) > 1.5 * float(H0[1, 1])  # at the second point the exact curvature is the larger


def test_a_small_decrement_at_an_indefinite_hessian_is_not_convergence():
    # near the saddle x1 = 0 of a double well the exact Hessian is indefinite and
    # g^T H^-1 g / 2 is a tiny negative number: that promises nothing, so go on to a well
    def f(x):
        return 0.5 * x[0] ** 2 - 0.5 * x[1] ** 2 + 0.25 * x[1] ** 4

    model = newton.hessian_model(f)
    out = jax.jit(lambda x0: newton.damped_newton(model, f, x0, max_iter=100, gtol=1e-12, decrement_tol=1e-3))(
        jnp.asarray([0.0, 0.01])
    )
    assert bool(out.converged)
    # within the decrement's promise of a well's bottom (x1 = +-1, f = -1/4), far from the saddle
    assert abs(float(out.x[1])) > 0.95 and float(out.f) < -0.25 + 1e-3


def test_saddle_free_steps_leave_a_saddle_whose_gradient_is_below_gtol():
    # at (0, 1e-9) the gradient is below gtol: plain Newton calls the saddle converged;
    # with `indefinite` the curvature must be positive definite, and |H| steps go downhill
    def f(x):
        return 0.5 * x[0] ** 2 - 0.5 * x[1] ** 2 + 0.25 * x[1] ** 4

    model = newton.hessian_model(f)

    def run(indefinite):
        return jax.jit(lambda x0: newton.damped_newton(model, f, x0, max_iter=200, gtol=1e-8, indefinite=indefinite))(
            jnp.asarray([0.0, 1e-9])
        )

    plain, free = run(False), run(True)
    assert bool(plain.converged) and abs(float(plain.x[1])) < 1e-6  # stopped at the saddle
    assert bool(free.converged) and abs(float(free.x[1])) == pytest.approx(1.0, abs=1e-6)
