"""Arrays for jitted functions: strong dtypes for pytrees (`strong`), host
values put on the device without a compilation (`as_array`), and rows of
a stacked pytree in one program (`take_rows`)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["strong", "as_array", "take_rows"]

_HOST_SCALARS = (bool, int, float, np.bool_, np.integer, np.floating)
_HOST_KINDS = "biuf"  # booleans, integers and reals: complex values keep jnp's own casts


def as_array(x, dtype=None):
    """``jnp.asarray(x, dtype)``, the same dtype and weak type, where a NumPy
    array or a Python or NumPy scalar is put on the device
    (`jax.device_put`) instead of staged: outside a trace, jax 0.10's
    `jnp.asarray` of a host value runs ``lax.stage`` as a compiled program,
    one per shape and dtype (measured 2026-12-24: 25 of a first `reproduce
    --quick`'s compilations, 10 of a warm `fit`'s programs). Anything else
    (a JAX array, a tracer, a list, a complex value) goes to `jnp.asarray`."""
    host = isinstance(x, _HOST_SCALARS) or (
        isinstance(x, np.ndarray) and not isinstance(x, np.ma.MaskedArray) and x.dtype.kind in _HOST_KINDS
    )
    if host:
        return jax.device_put(x if dtype is None else np.asarray(x, dtype=dtype))
    return jnp.asarray(x, dtype)


def strong(tree):
    """`tree` with every array leaf of a fixed (not weak) dtype, the same
    values: a weak-typed leaf (``jnp.asarray(0.0)``) is another signature for
    `filter_jit` than the strong leaf an update turns it into, i.e. a second
    compilation."""
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.result_type(x)) if eqx.is_array(x) else x, tree)


@jax.jit  # one program: indexed eagerly, every leaf's gather compiled some eight small ones
def take_rows(tree, index):
    """Rows `index` (integers) of every leaf of `tree`, ``leaf[index]``."""
    return jax.tree.map(lambda x: x[index], tree)
