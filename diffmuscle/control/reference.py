"""Reference trajectories for the closed loop (docs/model.md, "The score and the reference").

Pure functions of the rest angle, so a batch of references (one per plant)
is ``jax.vmap(paper_reference)(rest_angles)``. Lengths are static.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jax import Array

__all__ = ["paper_reference", "step_reference", "RAMP_DEG_PER_S", "RAMP_DEG", "HOLD_START_S", "HOLD_TOP_S"]

RAMP_DEG_PER_S = 10.0  # the paper's isokinetic ramps
RAMP_DEG = 25.0
HOLD_START_S = 1.0
HOLD_TOP_S = 4.0


@eqx.filter_jit  # one compiled program, not 7 eager ones (CLI start-up: issue 13)
def paper_reference(rest_angle_deg, T_sp_s=0.1, N: int = 150, ramp_deg=RAMP_DEG) -> Array:
    """docs/model.md's paper-like reference: from rest, hold 1 s, +10 deg/s for
    `ramp_deg` (25 deg), hold 4 s, -10 deg/s back to rest, hold to the end.

    **Arguments:**
    - `rest_angle_deg`: the plant's rest angle (deg), a scalar (may be traced).
    - `T_sp_s`: sample period (s).
    - `N`: number of samples (static).
    - `ramp_deg`: the ramps' excursion (deg), a scalar (may be traced; pass
      an array so that new values do not recompile).

    **Returns:** `r_k` at ``t_k = k*T_sp``, shape `(N,)`, in deg.

    ```python
    r = paper_reference(95.0)        # (150,), 95 .. 120 .. 95 deg
    ```
    """
    t = jnp.arange(N) * jnp.asarray(T_sp_s)
    E = jnp.asarray(ramp_deg)
    up = jnp.clip(RAMP_DEG_PER_S * (t - HOLD_START_S), 0.0, E)
    t_down = HOLD_START_S + E / RAMP_DEG_PER_S + HOLD_TOP_S
    down = jnp.clip(RAMP_DEG_PER_S * (t - t_down), 0.0, E)
    return jnp.asarray(rest_angle_deg) + up - down


def step_reference(rest_angle_deg, step_deg=5.0, k0: int = 10, N: int = 100) -> Array:
    """A step: ``rest`` for k < k0, ``rest + step_deg`` from k = k0; shape `(N,)`.

    The K-tuning test of docs/model.md uses the defaults (5 deg at k = 10, N = 100).
    """
    k = jnp.arange(N)
    return jnp.asarray(rest_angle_deg) + jnp.where(k >= k0, jnp.asarray(step_deg), 0.0)
