"""The hinge form of piecewise-linear curves against NumPy's interpolation,
its derivatives against finite differences and the one-sided slopes, and the
hinge's derivative against `jnp.maximum`'s."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffmuscle._piecewise import HingeCurve, hinge_interp, relu


def _knots(seed, n):
    rng = np.random.default_rng(seed)
    xp = np.sort(rng.uniform(60.0, 140.0, n))
    return xp, rng.uniform(0.5, 8.0, n)


@pytest.mark.parametrize("seed,n", [(0, 2), (1, 3), (2, 6), (3, 9)])
def test_hinge_form_equals_interpolation(seed, n):
    xp, fp = _knots(seed, n)
    # below, between, at and far beyond the knots: constant outside
    x = np.concatenate([np.linspace(-200.0, 400.0, 2001), xp])
    np.testing.assert_allclose(hinge_interp(jnp.asarray(x), xp, fp), np.interp(x, xp, fp), rtol=0, atol=1e-12)


def test_batched_curve_equals_one_curve_per_row():
    xs, fs = zip(*(_knots(s, 5) for s in range(4)), strict=True)
    curve = HingeCurve.from_knots(jnp.asarray(np.stack(xs)), jnp.asarray(np.stack(fs)))
    x = jnp.asarray(np.linspace(50.0, 150.0, 4 * 7).reshape(7, 4))
    expect = np.stack([np.interp(x[:, i], xs[i], fs[i]) for i in range(4)], axis=1)
    # each row of x holds one point per curve
    np.testing.assert_allclose(jax.vmap(curve)(x), expect, rtol=0, atol=1e-12)


def test_derivative_in_x_is_the_segment_slope_and_the_mean_slope_at_a_knot():
    xp, fp = _knots(4, 6)
    slopes = np.diff(fp) / np.diff(xp)
    d = jax.vmap(jax.grad(hinge_interp), in_axes=(0, None, None))
    mids = 0.5 * (xp[1:] + xp[:-1])
    np.testing.assert_allclose(d(jnp.asarray(mids), xp, fp), slopes, rtol=1e-12)
    # at an interior knot the mean of the two slopes, at an end knot half the
    # inner slope (the tie convention of jnp.maximum); outside, zero to
    # rounding (the hinges' coefficients cancel there)
    at = d(jnp.asarray(xp), xp, fp)
    np.testing.assert_allclose(at[1:-1], 0.5 * (slopes[1:] + slopes[:-1]), rtol=1e-12)
    np.testing.assert_allclose([at[0], at[-1]], [0.5 * slopes[0], 0.5 * slopes[-1]], rtol=1e-12)
    outside = d(jnp.asarray([xp[0] - 1.0, xp[-1] + 1.0]), xp, fp)
    np.testing.assert_allclose(outside, [0.0, 0.0], atol=1e-14 * np.max(np.abs(slopes)))


def test_gradients_to_knots_and_values_match_central_differences():
    xp, fp = _knots(5, 5)
    # points off the knots, so the curve is smooth in every knot and value there
    x = jnp.asarray(np.array([xp[0] - 3.0, *(0.3 * xp[1:] + 0.7 * xp[:-1]), xp[-1] + 2.0]))

    def f(xp, fp):
        return jnp.sum(jnp.sin(hinge_interp(x, xp, fp)))

    g_xp, g_fp = jax.grad(f, argnums=(0, 1))(jnp.asarray(xp), jnp.asarray(fp))
    eps = 1e-6
    for i in range(len(xp)):
        e = np.zeros(len(xp))
        e[i] = eps
        fd_xp = (f(xp + e, fp) - f(xp - e, fp)) / (2 * eps)
        fd_fp = (f(xp, fp + e) - f(xp, fp - e)) / (2 * eps)
        np.testing.assert_allclose(g_xp[i], fd_xp, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(g_fp[i], fd_fp, rtol=1e-7, atol=1e-9)


def test_relu_has_the_derivatives_of_maximum():
    x = jnp.asarray([-2.0, -1e-300, 0.0, 1e-300, 3.0])
    np.testing.assert_array_equal(relu(x), jnp.maximum(x, 0.0))
    ours = jax.vmap(jax.grad(relu))(x)
    theirs = jax.vmap(jax.grad(lambda x: jnp.maximum(x, 0.0)))(x)
    np.testing.assert_array_equal(ours, theirs)
    np.testing.assert_array_equal(ours, [0.0, 0.0, 0.5, 1.0, 1.0])
    # forward mode, and reverse mode through a jit, agree
    _, t = jax.jvp(relu, (x,), (jnp.full(5, 2.0),))
    np.testing.assert_array_equal(t, 2.0 * theirs)
    np.testing.assert_array_equal(jax.jit(jax.grad(lambda x: jnp.sum(3.0 * relu(x))))(x), 3.0 * theirs)
