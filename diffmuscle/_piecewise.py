"""Piecewise-linear curves written as a sum of hinges.

``jnp.interp`` is exact but slow inside a scan on CPU (a search per call);
a curve with a handful of knots is cheaper as
``y0 + s0*(x - x0) + sum_i (s_i - s_{i-1}) * relu(x - x_i)`` on the clipped
argument. Both are the same function; gradients reach every knot value.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jax import Array


class HingeCurve(eqx.Module):
    """A piecewise-linear curve with its hinge coefficients precomputed, so
    that a loop evaluating it many times does no divisions. Build it inside
    the traced function (``HingeCurve.from_knots(xp, fp)``) so gradients flow
    to the knots.

    **Fields:** `x_lo`, `x_hi` (end knots), `y0`, `s0` (value and slope at
    `x_lo`), `knots` (interior knots, `(n-2,)`), `dslopes` (slope changes
    there, `(n-2,)`).
    """

    x_lo: Array
    x_hi: Array
    y0: Array
    s0: Array
    knots: Array
    dslopes: Array

    @classmethod
    def from_knots(cls, xp: Array, fp: Array) -> HingeCurve:
        slopes = jnp.diff(fp, axis=-1) / jnp.diff(xp, axis=-1)
        return cls(xp[..., 0], xp[..., -1], fp[..., 0], slopes[..., 0], xp[..., 1:-1], jnp.diff(slopes, axis=-1))

    def __call__(self, x: Array) -> Array:
        xc = jnp.clip(x, self.x_lo, self.x_hi)
        y = self.y0 + self.s0 * (xc - self.x_lo)
        # The knot count is static and small: a Python loop unrolls into a few
        # fused elementwise ops, cheaper than a gather inside a scan body.
        for i in range(self.knots.shape[-1]):
            y = y + self.dslopes[..., i] * jnp.maximum(xc - self.knots[..., i], 0.0)
        return y


def hinge_interp(x: Array, xp: Array, fp: Array) -> Array:
    """Linear interpolation through ``(xp, fp)``, constant beyond the end knots.

    **Arguments:**
    - `x`: points, any shape.
    - `xp`: knots, shape `(n,)`, strictly increasing, `n >= 2`.
    - `fp`: values at the knots, shape `(n,)`.

    **Returns:** an array of the shape of `x`, equal to `jnp.interp(x, xp, fp)`.
    """
    return HingeCurve.from_knots(xp, fp)(x)
