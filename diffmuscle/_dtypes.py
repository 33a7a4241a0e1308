"""Strong dtypes for pytrees passed to jitted functions."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

__all__ = ["strong"]


def strong(tree):
    """`tree` with every array leaf of a fixed (not weak) dtype, the same
    values: a weak-typed leaf (``jnp.asarray(0.0)``) is another signature for
    `filter_jit` than the strong leaf an update turns it into, i.e. a second
    compilation."""
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.result_type(x)) if eqx.is_array(x) else x, tree)
