"""The incremental PID of eqs. (14), (15) (docs/model.md, "The PID (14), (15) and the combined controller").

``u_k = u_{k-1} + K*(e_k - (z1+z2)*e_{k-1} + z1*z2*e_{k-2})``: a discrete
PID whose two zeros cancel the two slowest poles of the model (activation
and load), clipped to [0, 1].
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jax import Array

from ..load import AnyLoad, DiscreteLoad, discretise
from ..params import MuscleParams

__all__ = ["PIDGains", "pid_zeros", "discrete_load_poles"]


class PIDGains(eqx.Module):
    """Gains of the PID (14): `K` (u per deg) and the zeros `z1`, `z2` (-).

    All three are array leaves (tunable by gradient, vmappable).
    """

    K: Array = eqx.field(converter=jnp.asarray)
    z1: Array = eqx.field(converter=jnp.asarray)
    z2: Array = eqx.field(converter=jnp.asarray)

    @property
    def c1(self) -> Array:
        """``z1 + z2``: the e_{k-1} coefficient."""
        return self.z1 + self.z2

    @property
    def c2(self) -> Array:
        """``z1*z2``: the e_{k-2} coefficient."""
        return self.z1 * self.z2


def discrete_load_poles(load: DiscreteLoad) -> tuple[Array, Array, Array, Array]:
    """Poles of the discrete load, the roots of ``z^2 - l1*z - l2``.

    **Returns:** ``(p1, p2, m1, m2)``: real parts and moduli. For a complex
    pair (underdamped load) both real parts are ``l1/2`` and both moduli
    ``sqrt(-l2)``.
    """
    half = load.l1 / 2.0
    disc = half * half + load.l2
    real = disc >= 0.0
    root = jnp.sqrt(jnp.where(real, disc, 0.0))
    p1, p2 = half + root, half - root
    mod_c = jnp.sqrt(jnp.where(real, 1.0, -load.l2))
    m1 = jnp.where(real, jnp.abs(p1), mod_c)
    m2 = jnp.where(real, jnp.abs(p2), mod_c)
    return p1, p2, m1, m2


@eqx.filter_jit  # one compiled program, not some 20 eager ones (CLI start-up: issue 13)
def pid_zeros(model_params: MuscleParams, model_load: AnyLoad) -> tuple[Array, Array]:
    """The PID's zeros: the two poles of largest modulus among
    ``{a, a, load poles of the discretised load}`` (docs/model.md, "The PID (14), (15) and the combined controller").

    For an underdamped load whose complex pair is the largest, both zeros
    are put at the pair's real part ``l1/2`` (real zeros keep the gains real;
    this matches the e_{k-1} coefficient ``z1+z2 = l1`` exactly). The paper's
    loads (zeta 1 or 2) have real poles.

    **Returns:** ``(z1, z2)`` with ``|z1| >= |z2|``, scalars.

    ```python
    z1, z2 = pid_zeros(params, SecondOrderLoad.from_natural(200.0, 2.0, 3.0, 85.0))
    ```
    """
    dl = discretise(model_load, model_params.T_sp_s)
    p1, p2, m1, m2 = discrete_load_poles(dl)
    a = jnp.asarray(model_params.a, dtype=jnp.result_type(model_params.a, p1))
    values = jnp.stack([a, a, p1 * jnp.ones_like(a), p2 * jnp.ones_like(a)])
    moduli = jnp.stack([jnp.abs(a), jnp.abs(a), m1 * jnp.ones_like(a), m2 * jnp.ones_like(a)])
    order = jnp.argsort(-moduli, stable=True)
    return values[order[0]], values[order[1]]
