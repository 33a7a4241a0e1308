"""The damped Newton loop against closed forms: linear least squares, the
Rosenbrock minimum, and a Gaussian likelihood whose outer-product curvature
and maximum are known."""

import jax
import jax.numpy as jnp
import numpy as np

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
