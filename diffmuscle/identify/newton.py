"""Damped second-order minimisation of a smooth function of a flat vector.

One loop serves both objectives of the fit: a sum of squares (the
Gauss-Newton model ``J^T J``, i.e. Levenberg-Marquardt) and a negative
log-likelihood (its exact Hessian). With some 25 free parameters a
second-order step needs tens of iterations where L-BFGS needed hundreds.

The loop is a `lax.while_loop`, so it is jit-compiled once and can be
`vmap`ped over many starts or many fixed values of another parameter (the
profile over thr): under `vmap` each lane stops moving when it has
converged.

Step: solve ``(H + lam*D) d = -g`` with ``D = diag(max(diag(H), eps))``
(Marquardt's scaling, which makes the damping invariant to the parameters'
units); accept when the value decreases (then ``lam /= 3``), else
``lam *= 4`` and retry from the same point. A non-finite trial value counts
as no decrease, so the loop never steps into a region where the model
diverges.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

__all__ = ["NewtonResult", "damped_newton", "least_squares_model", "outer_product_model", "hessian_model"]


class NewtonResult(eqx.Module):
    """Result of [`damped_newton`][]: the point `x`, its value `f`, the
    gradient's max-norm `gnorm`, the iterations `n_iter` and `converged`
    (gradient below `gtol`, or a relative decrease below `ftol` at a point
    where no damped step lowers the value)."""

    x: Array
    f: Array
    gnorm: Array
    n_iter: Array
    converged: Array


def least_squares_model(residual_fn: Callable[..., Array]) -> Callable[..., tuple[Array, Array, Array]]:
    """``(f, g, H)`` of ``f = 0.5*sum(r^2)`` with the Gauss-Newton
    ``H = J^T J`` (J by forward mode: one pass with a tangent per parameter)."""

    def model(x, *args):
        r = residual_fn(x, *args).ravel()
        J = jax.jacfwd(lambda y: residual_fn(y, *args).ravel())(x)
        return 0.5 * jnp.sum(r**2), J.T @ r, J.T @ J

    return model


def outer_product_model(contributions_fn: Callable[..., Array], penalty_fn: Callable[..., Array], exact=()):
    """``(f, g, H)`` of ``f = -sum(c) + penalty`` with the outer-product
    (BHHH) curvature ``H = J^T J + hess(penalty)``, ``J = dc/dx`` by forward
    mode. For a likelihood in prediction-error form (``c_k = log
    p(y_k | y_<k)``) the scores of the ``c_k`` are martingale differences, so
    ``J^T J`` estimates the Fisher information without a second derivative.

    `exact`: indices of coordinates whose diagonal entries of ``H`` are
    raised to the exact second derivative where that is larger (forward over
    forward, one pass each). Where the outer product underestimates a weakly
    informed coordinate's curvature, the steps overshoot and oscillate along
    it and converge only linearly, slowly; the exact diagonal there restores
    fast convergence, and ``H`` stays positive semi-definite (a nonnegative
    diagonal added to one)."""
    exact = tuple(int(i) for i in exact)

    def value(x, *args):
        return -jnp.sum(contributions_fn(x, *args)) + penalty_fn(x, *args)

    def model(x, *args):
        c = contributions_fn(x, *args).ravel()
        J = jax.jacfwd(lambda y: contributions_fn(y, *args).ravel())(x)
        pf, pg = jax.value_and_grad(penalty_fn)(x, *args)
        pH = jax.hessian(penalty_fn)(x, *args)
        H = J.T @ J + pH
        if exact:
            idx = jnp.asarray(exact) % x.shape[0]

            def second(v):  # v^T hess(value) v
                return jax.jvp(lambda y: jax.jvp(lambda z: value(z, *args), (y,), (v,))[1], (x,), (v,))[1]

            exact_diag = jax.vmap(second)(jnp.eye(x.shape[0], dtype=x.dtype)[idx])
            H = H.at[idx, idx].set(jnp.maximum(H[idx, idx], exact_diag))
        return -jnp.sum(c) + pf, -jnp.sum(J, axis=0) + pg, H

    return model


def hessian_model(value_fn: Callable[..., Array]) -> Callable[..., tuple[Array, Array, Array]]:
    """``(f, g, H)`` of a scalar function with its exact Hessian (forward over reverse)."""

    def model(x, *args):
        f, g = jax.value_and_grad(value_fn)(x, *args)
        H = jax.jacfwd(jax.grad(value_fn))(x, *args)
        return f, g, 0.5 * (H + H.T)

    return model


def _marquardt(H: Array) -> Array:
    """Marquardt's damping scale: the diagonal of H, floored relative to its largest entry."""
    return jnp.maximum(jnp.diag(H), 1e-12 * jnp.maximum(jnp.max(jnp.diag(H), initial=0.0), 1e-300))


def _absolute(H: Array) -> Array:
    """``V |L| V^T`` of the eigen-decomposition of H scaled to unit diagonal
    (so a 1e6 spread of units does not swamp the small eigenvalues), each
    eigenvalue's size floored at 1e-12 of the largest."""
    s = jnp.sqrt(jnp.maximum(jnp.abs(jnp.diag(H)), 1e-300))
    w, V = jnp.linalg.eigh(H / jnp.outer(s, s))
    a = jnp.maximum(jnp.abs(w), 1e-12 * jnp.max(jnp.abs(w)))
    return (V * a[None, :]) @ V.T * jnp.outer(s, s)


def damped_newton(
    model: Callable[..., tuple[Array, Array, Array]],
    value_fn: Callable[..., Array],
    x0: Array,
    *args,
    max_iter: int | Array = 100,
    gtol: float = 1e-10,
    ftol: float = 1e-14,
    lam0: float = 1e-3,
    max_tries: int = 30,
    decrement_tol: float | None = None,
    indefinite: bool = False,
    held: Array | None = None,
) -> NewtonResult:
    """Minimise `value_fn` from `x0` with damped Newton steps on `model`.

    **Arguments:**
    - `model(x, *args) -> (f, g, H)`: value, gradient `(P,)`, curvature `(P, P)`.
    - `value_fn(x, *args) -> f`: the same value alone (for trial steps).
    - `x0`: start, shape `(P,)`.
    - `max_iter`: outer iterations (one `model` evaluation each), at most; a
      traced integer is allowed (one program serves every limit; 0 returns `x0`
      with ``f = inf`` without evaluating anything).
    - `gtol`: stop when ``max|g| <= gtol*max(1, |f|)``.
    - `ftol`: stop when a nearly undamped step lowers `f` by less than ``ftol*max(1, |f|)``.
    - `max_tries`: damping increases (x4) per iteration before giving up.
    - `decrement_tol`: also stop when the Newton decrement ``g^T H^-1 g / 2``
      (the decrease the quadratic model still promises) is below it and `H`
      is positive definite (an indefinite exact Hessian never stops the
      loop this way). For a negative log-likelihood with the Fisher
      information or the exact Hessian as `H` this is scale-free: a
      decrement ``delta`` puts the estimate within about ``sqrt(2*delta)``
      standard errors of the maximum.
    - `indefinite`: the curvature may be indefinite (an exact Hessian, or
      `outer_product_model` with exact rows). Then a step at a Hessian that
      is not positive definite uses its absolute eigenvalues (saddle-free
      Newton: along a direction of negative curvature the step goes
      downhill, so saddle points repel instead of attracting), and the loop
      converges only where the Hessian is positive definite: a small
      gradient at a saddle is not a minimum.
    - `held`: optionally a boolean mask `(P,)` (a traced value is allowed) of
      coordinates that stay at their values in `x0`: their gradient entries
      are zeroed and their rows and columns of the curvature replaced by
      the identity's, so every step, the convergence tests and the
      decrement are those of the free coordinates alone. One program then
      serves a free and a held coordinate (the profile of thr and the
      maximum it starts from).

    **Returns:** a [`NewtonResult`][]. Traceable: jit or vmap it from outside.
    """
    dtype = x0.dtype

    def small_grad(f, g):
        return jnp.max(jnp.abs(g), initial=0.0) <= gtol * jnp.maximum(1.0, jnp.abs(f))

    # how: 0 running, 1 gradient below gtol, 2 decrease below ftol, 3 no damped
    # step lowers the value (at a kink or at the rounding floor), 4 the same
    # where an indefinite curvature is not positive definite (not a minimum)
    def cond(c):
        return (c[4] < max_iter) & (c[5] == 0)

    def body(c):
        x, _, _, lam, it, _ = c
        f, g, H = model(x, *args)
        if held is not None:
            g = jnp.where(held, 0.0, g)
            H = jnp.where(held[:, None] | held[None, :], 0.0, H) + jnp.diag(held.astype(dtype))
        d = _marquardt(H)
        L = jnp.linalg.cholesky(H + 1e-12 * jnp.diag(d))
        pd = jnp.all(jnp.isfinite(L))
        converged = small_grad(f, g)
        if indefinite:
            # saddle-free steps where H is not positive definite, and no convergence there
            H = jnp.where(pd, H, _absolute(H))
            d = _marquardt(H)
            converged = converged & pd
        if decrement_tol is not None:
            # by Cholesky: an indefinite curvature promises nothing
            dec = 0.5 * jnp.sum(jax.scipy.linalg.solve_triangular(L, g, lower=True) ** 2)
            converged = converged | (pd & jnp.isfinite(dec) & (dec <= decrement_tol))

        def try_cond(t):
            lam_t, f_t, _, k = t
            return ~converged & ~(jnp.isfinite(f_t) & (f_t < f)) & (k < max_tries)

        def try_body(t):
            lam_t, _, _, k = t
            lam_t = jnp.where(k > 0, 4.0 * lam_t, lam_t)
            step = -jnp.linalg.solve(H + lam_t * jnp.diag(d), g)
            x_t = x + jnp.where(jnp.isfinite(step), step, 0.0)
            return lam_t, value_fn(x_t, *args), x_t, k + 1

        lam_t, f_t, x_t, _ = jax.lax.while_loop(try_cond, try_body, (lam, jnp.asarray(jnp.inf, dtype), x, 0))
        better = jnp.isfinite(f_t) & (f_t < f)
        x_new = jnp.where(better, x_t, x)
        f_new = jnp.where(better, f_t, f)
        tiny = better & (lam_t <= 1.0) & (f - f_t <= ftol * jnp.maximum(1.0, jnp.abs(f)))
        stuck = 3
        if indefinite:
            tiny = tiny & pd  # a negligible decrease near a saddle is no minimum either
            stuck = jnp.where(pd, 3, 4)
        how = jnp.where(converged, 1, jnp.where(tiny, 2, jnp.where(better, 0, stuck)))
        lam_new = jnp.where(better, jnp.maximum(lam_t / 3.0, 1e-12), lam_t)
        gnorm = jnp.max(jnp.abs(g), initial=0.0)
        return x_new, f_new, gnorm, lam_new, it + 1, how

    inf = jnp.asarray(jnp.inf, dtype)
    init = (x0, inf, inf, jnp.asarray(lam0, dtype), jnp.asarray(0), jnp.asarray(0))
    x, f, gnorm, lam, it, how = jax.lax.while_loop(cond, body, init)
    # gnorm is the gradient at the last point where the model was evaluated
    converged = (how == 1) | (how == 2) | ((how == 3) & (gnorm <= 1e3 * gtol * jnp.maximum(1.0, jnp.abs(f))))
    return NewtonResult(x, f, gnorm, it, converged)
