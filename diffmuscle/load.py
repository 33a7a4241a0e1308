"""External loads (eq. 7) and their discretisations (eq. 8).

Continuous: ``M = I*phi'' + B*phi' + (phi - phi_nom)/C`` with I in
N*m*s^2/deg, B in N*m*s/deg, C in deg/(N*m), angles in deg.

Discrete: ``phi_k = l1*phi_{k-1} + l2*phi_{k-2} + l3*M_{k-1} + (1-l1-l2)*phi_nom``.
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax.numpy as jnp
from jax import Array

__all__ = ["SecondOrderLoad", "DiscreteLoad", "AnyLoad", "discretise", "impulse_invariant"]

Transform = Literal["impulse", "gain_matched"]
_TRANSFORMS = ("impulse", "gain_matched")


class SecondOrderLoad(eqx.Module):
    """A mass-spring-damper load, eq. (7).

    **Fields:**
    - `I_Nm_s2_per_deg`, `B_Nm_s_per_deg`, `C_deg_per_Nm`, `phi_nom_deg`.
    - `transform` (static): how the discrete model discretises it,
      ``"impulse"`` (the paper's impulse-invariant transform, whose static
      gain is not C) or ``"gain_matched"`` (l3 rescaled so the gain is C).

    Build from natural parameters with [`SecondOrderLoad.from_natural`][].
    """

    I_Nm_s2_per_deg: Array = eqx.field(converter=jnp.asarray)
    B_Nm_s_per_deg: Array = eqx.field(converter=jnp.asarray)
    C_deg_per_Nm: Array = eqx.field(converter=jnp.asarray)
    phi_nom_deg: Array = eqx.field(converter=jnp.asarray)
    transform: Transform = eqx.field(default="impulse", static=True)

    def __check_init__(self):
        if self.transform not in _TRANSFORMS:
            raise ValueError(f"load transform must be one of {_TRANSFORMS}, got {self.transform!r}")

    @classmethod
    def from_natural(cls, C_deg_per_Nm, zeta, f_n_hz, phi_nom_deg, transform: Transform = "impulse"):
        """From compliance, damping ratio and natural frequency:
        ``w = 2*pi*f_n``, ``I = 1/(C*w^2)``, ``B = 2*zeta/(C*w)``.

        ```python
        load = SecondOrderLoad.from_natural(200.0, 1.0, 1.0, 85.0)
        ```
        """
        C = jnp.asarray(C_deg_per_Nm)
        w = 2.0 * jnp.pi * jnp.asarray(f_n_hz)
        return cls(1.0 / (C * w * w), 2.0 * jnp.asarray(zeta) / (C * w), C, phi_nom_deg, transform)

    @property
    def zeta(self) -> Array:
        return self.B_Nm_s_per_deg / 2.0 * jnp.sqrt(self.C_deg_per_Nm / self.I_Nm_s2_per_deg)

    @property
    def f_n_hz(self) -> Array:
        return 1.0 / (2.0 * jnp.pi * jnp.sqrt(self.I_Nm_s2_per_deg * self.C_deg_per_Nm))

    def rest_angle_deg(self, M_p0_Nm, C_p_deg_per_Nm) -> Array:
        """Static equilibrium with the passive torque only, gain C:
        ``(phi_nom + C*M_p0)/(1 + C/C_p)``."""
        C = self.C_deg_per_Nm
        return (self.phi_nom_deg + C * M_p0_Nm) / (1.0 + C / C_p_deg_per_Nm)

    def poles(self) -> tuple[Array, Array]:
        """The two poles (1/s) of ``I*s^2 + B*s + 1/C`` as complex numbers."""
        alpha = self.B_Nm_s_per_deg / (2.0 * self.I_Nm_s2_per_deg)
        disc = alpha**2 - 1.0 / (self.I_Nm_s2_per_deg * self.C_deg_per_Nm)
        root = jnp.sqrt(disc.astype(jnp.result_type(disc, 1j)))
        return -alpha + root, -alpha - root


class DiscreteLoad(eqx.Module):
    """The discrete load of eq. (8), given directly.

    **Fields:** `l1`, `l2` (-), `l3` (deg/(N*m)), `phi_nom_deg`.
    """

    l1: Array = eqx.field(converter=jnp.asarray)
    l2: Array = eqx.field(converter=jnp.asarray)
    l3: Array = eqx.field(converter=jnp.asarray)
    phi_nom_deg: Array = eqx.field(converter=jnp.asarray)

    @property
    def static_gain_deg_per_Nm(self) -> Array:
        """``G = l3/(1 - l1 - l2)``: deg per N*m at steady state."""
        return self.l3 / (1.0 - self.l1 - self.l2)

    def rest_angle_deg(self, M_p0_Nm, C_p_deg_per_Nm) -> Array:
        """Static equilibrium with no activation:
        ``(phi_nom + G*M_p0)/(1 + G/C_p)``."""
        G = self.static_gain_deg_per_Nm
        return (self.phi_nom_deg + G * M_p0_Nm) / (1.0 + G / C_p_deg_per_Nm)

    def step(self, phi1: Array, phi2: Array, M1: Array) -> Array:
        """Eq. (8): the angle from the two previous angles and the last torque."""
        return self.l1 * phi1 + self.l2 * phi2 + self.l3 * M1 + (1.0 - self.l1 - self.l2) * self.phi_nom_deg


AnyLoad = SecondOrderLoad | DiscreteLoad

# Series switch-over for the cosh/sinhc below: |q| < 1e-4 keeps the truncated
# series error below q^3/720 ~ 1e-15.
_SERIES_Q = 1e-4


def _cosh_sqrt(q: Array) -> Array:
    """cosh(sqrt(q)) for q >= 0 and cos(sqrt(-q)) for q < 0, smooth through 0."""
    small = jnp.abs(q) < _SERIES_Q
    qs = jnp.where(small, 1.0, q)  # double-where: no nan gradient from sqrt(0)
    r = jnp.sqrt(jnp.abs(qs))
    big = jnp.where(qs > 0, jnp.cosh(r), jnp.cos(r))
    return jnp.where(small, 1.0 + q / 2.0 + q * q / 24.0, big)


def _sinhc_sqrt(q: Array) -> Array:
    """sinh(sqrt(q))/sqrt(q) for q >= 0 and sin(sqrt(-q))/sqrt(-q) for q < 0."""
    small = jnp.abs(q) < _SERIES_Q
    qs = jnp.where(small, 1.0, q)
    r = jnp.sqrt(jnp.abs(qs))
    big = jnp.where(qs > 0, jnp.sinh(r), jnp.sin(r)) / r
    return jnp.where(small, 1.0 + q / 6.0 + q * q / 120.0, big)


def impulse_invariant(load: SecondOrderLoad, T_sp_s) -> tuple[Array, Array, Array]:
    """The paper's impulse-invariant (l1, l2, l3) of a second-order load.

    With the poles ``p = -alpha +- sqrt(d)``, ``alpha = B/(2I)``,
    ``d = alpha^2 - 1/(I*C)`` and ``q = d*T^2``:
    ``l1 = 2*exp(-alpha*T)*cosh(sqrt(q))``, ``l2 = -exp(-2*alpha*T)``,
    ``l3 = T*g(T) = T^2*exp(-alpha*T)*sinh(sqrt(q))/sqrt(q)/I``, with cosh
    and sinh turning into cos and sin for an underdamped load (q < 0) and the
    critically damped limit (``l3 = T^2*exp(-alpha*T)/I``) reached smoothly.
    One real formula for every zeta, differentiable through zeta = 1.
    """
    I, B, C = load.I_Nm_s2_per_deg, load.B_Nm_s_per_deg, load.C_deg_per_Nm
    T = jnp.asarray(T_sp_s)
    alpha = B / (2.0 * I)
    q = (alpha * alpha - 1.0 / (I * C)) * T * T
    decay = jnp.exp(-alpha * T)
    l1 = 2.0 * decay * _cosh_sqrt(q)
    l2 = -decay * decay
    l3 = T * T * decay * _sinhc_sqrt(q) / I
    return l1, l2, l3


def discretise(load: AnyLoad, T_sp_s) -> DiscreteLoad:
    """The discrete load (8) the paper's model uses for `load`.

    A `DiscreteLoad` is returned as it is; a `SecondOrderLoad` is transformed
    as its `transform` says: impulse-invariant, or impulse-invariant with l3
    scaled so that the static gain ``l3/(1-l1-l2)`` equals C.
    """
    if isinstance(load, DiscreteLoad):
        return load
    l1, l2, l3 = impulse_invariant(load, T_sp_s)
    if load.transform == "gain_matched":
        l3 = load.C_deg_per_Nm * (1.0 - l1 - l2)
    return DiscreteLoad(l1, l2, l3, load.phi_nom_deg)
