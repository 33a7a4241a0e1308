"""The paper's score (docs/model.md, "The score and the reference")."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax import Array

__all__ = ["rms_deg", "delayed", "safe_sqrt", "RUNAWAY_RMS_DEG", "ran_away"]

# A tracking error whose rms exceeds a full turn: the closed loop ran away (no joint turns that far), and its
# number (up to 1e19 deg, finite, from a plant whose h2 < 0 let a light load run off: an audit, 2026-12-24) is
# no score: a study marks such a trial diverged, as it does a NaN, and `control` refuses it.
RUNAWAY_RMS_DEG = 360.0


def delayed(reference_deg: Array, delay: int = 2) -> Array:
    """``r_{k-delay}`` along the last axis, with ``r_j = r_0`` for j < 0."""
    r = jnp.asarray(reference_deg)
    if delay == 0:
        return r
    head = jnp.repeat(r[..., :1], delay, axis=-1)
    return jnp.concatenate([head, r[..., :-delay]], axis=-1)


def rms_deg(reference_deg: Array, angle_deg: Array) -> Array:
    """The paper's rms error ``sqrt(mean_{k>=2} (r_{k-2} - phi_k)^2)`` in deg.

    **Arguments:** `reference_deg`, `angle_deg`: shape `(..., N)`, N >= 3;
    leading axes are a batch (so it works as is, or under vmap).

    **Returns:** shape `(...)`.

    ```python
    rms_deg(r, out.angle_deg)
    ```
    """
    r = jnp.asarray(reference_deg)
    phi = jnp.asarray(angle_deg)
    if r.shape[-1] < 3 or phi.shape[-1] != r.shape[-1]:
        raise ValueError(f"rms_deg needs reference and angle of equal length >= 3, got {r.shape} and {phi.shape}")
    err = r[..., :-2] - phi[..., 2:]
    return safe_sqrt(jnp.mean(err * err, axis=-1))


def safe_sqrt(x: Array) -> Array:
    """sqrt with a zero (not nan) gradient at 0 (double-where), for rms losses."""
    pos = x > 0.0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def ran_away(rms) -> bool | Array:
    """Whether an rms error (deg; NumPy or JAX, any shape) is no score: not
    finite, or beyond `RUNAWAY_RMS_DEG`."""
    within = rms <= RUNAWAY_RMS_DEG  # NaN compares False: it ran away too
    return jnp.logical_not(within) if isinstance(within, Array) else np.logical_not(within)
