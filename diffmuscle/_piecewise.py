"""Piecewise-linear curves written as a sum of hinges, and the hinge itself.

``jnp.interp`` is exact but slow inside a scan on CPU (a search per call);
a curve with a handful of knots is cheaper as
``y0 + sum_i c_i * relu(x - x_i)`` over all its knots, with ``c_0`` the first
slope, ``c_i`` the slope changes at the interior knots and ``c_{n-1}`` minus
the last slope (which makes the curve constant beyond both end knots, with
no clip). It is the same function; gradients reach every knot and value.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array


@jax.custom_jvp
def relu(x: Array) -> Array:
    """``max(x, 0)``, with the derivative of ``jnp.maximum(x, 0)``: 1 for
    x > 0, 0 for x < 0 and 1/2 at x = 0.

    The derivative is taken by selecting on the tangent, not by multiplying
    it with a derivative value: reverse mode then keeps two boolean masks
    per call instead of a float64 derivative, and does no division
    (``lax.max``'s tie-balanced derivative divides one select by another).
    """
    return jnp.maximum(x, 0.0)


@relu.defjvp
def _relu_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    return relu(x), jnp.where(x > 0.0, t, jnp.where(x < 0.0, jnp.zeros_like(t), 0.5 * t))


class HingeCurve(eqx.Module):
    """A piecewise-linear curve with its hinge coefficients precomputed, so
    that a loop evaluating it many times does no divisions and no indexing.
    Build it inside the traced function (``HingeCurve.from_knots(xp, fp)``)
    so gradients flow to the knots.

    **Fields:** `y0` (the value at and below the first knot), `knots` (all
    n knots) and `coefficients` (the n hinge coefficients), as tuples of
    arrays of the batch shape: one leaf per knot, so a scan evaluating the
    curve neither slices nor, in reverse mode, pads.
    """

    y0: Array
    knots: tuple[Array, ...]
    coefficients: tuple[Array, ...]

    @classmethod
    def from_knots(cls, xp: Array, fp: Array) -> HingeCurve:
        slopes = jnp.diff(fp, axis=-1) / jnp.diff(xp, axis=-1)
        c = jnp.concatenate([slopes[..., :1], jnp.diff(slopes, axis=-1), -slopes[..., -1:]], axis=-1)
        n = xp.shape[-1]
        return cls(fp[..., 0], tuple(xp[..., i] for i in range(n)), tuple(c[..., i] for i in range(n)))

    def __call__(self, x: Array) -> Array:
        y = self.y0
        # The knot count is static and small: a Python loop unrolls into a few
        # fused elementwise ops, cheaper than a gather inside a scan body.
        for knot, c in zip(self.knots, self.coefficients, strict=True):
            y = y + c * relu(x - knot)
        return y


def hinge_interp(x: Array, xp: Array, fp: Array) -> Array:
    """Linear interpolation through ``(xp, fp)``, constant beyond the end knots.

    **Arguments:**
    - `x`: points, any shape.
    - `xp`: knots, shape `(n,)`, strictly increasing, `n >= 2`.
    - `fp`: values at the knots, shape `(n,)`.

    **Returns:** an array of the shape of `x`, equal to `jnp.interp(x, xp, fp)`
    (to rounding: beyond the last knot the hinges cancel rather than clip).
    """
    return HingeCurve.from_knots(xp, fp)(x)
