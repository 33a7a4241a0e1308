"""Piecewise-linear curves written as a sum of hinges.

``jnp.interp`` is exact but slow inside a scan on CPU (a search per call);
a curve with a handful of knots is cheaper as
``y0 + s0*(x - x0) + sum_i (s_i - s_{i-1}) * relu(x - x_i)`` on the clipped
argument. Both are the same function; gradients reach every knot value.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array


def hinge_interp(x: Array, xp: Array, fp: Array) -> Array:
    """Linear interpolation through ``(xp, fp)``, constant beyond the end knots.

    **Arguments:**
    - `x`: points, any shape.
    - `xp`: knots, shape `(n,)`, strictly increasing, `n >= 2`.
    - `fp`: values at the knots, shape `(n,)`.

    **Returns:** an array of the shape of `x`, equal to `jnp.interp(x, xp, fp)`.
    """
    xc = jnp.clip(x, xp[0], xp[-1])
    slopes = jnp.diff(fp) / jnp.diff(xp)
    y = fp[0] + slopes[0] * (xc - xp[0])
    # The knot count is static and small, so a Python loop unrolls into a few
    # fused elementwise ops: cheaper than a gather inside a scan body.
    for i in range(1, xp.shape[0] - 1):
        y = y + (slopes[i] - slopes[i - 1]) * jnp.maximum(xc - xp[i], 0.0)
    return y
