"""Whether values are concrete (not tracers): checks on values run only then."""

from __future__ import annotations

import jax

__all__ = ["is_concrete"]


def is_concrete(*xs) -> bool:
    """True if no leaf of `xs` is a JAX tracer (so its value can be read)."""
    return not any(isinstance(leaf, jax.core.Tracer) for x in xs for leaf in jax.tree_util.tree_leaves(x))
