"""External loads (eq. 7) and their discretisations (eq. 8).

Continuous: ``M = I*phi'' + B*phi' + (phi - phi_nom)/C`` with I in
N*m*s^2/deg, B in N*m*s/deg, C in deg/(N*m), angles in deg.

Discrete: ``phi_k = l1*phi_{k-1} + l2*phi_{k-2} + l3*M_{k-1} + (1-l1-l2)*phi_nom``.
"""

# No `from __future__ import annotations` here: equinox reads the
# `AbstractVar` annotations of `AbstractSecondOrderLoad` as objects, not strings.
from typing import Literal

import equinox as eqx
import jax.numpy as jnp
from equinox import AbstractVar
from jax import Array

from ._dtypes import as_array

__all__ = [
    "AbstractSecondOrderLoad",
    "SecondOrderLoad",
    "NaturalLoad",
    "DiscreteLoad",
    "AnyLoad",
    "discretise",
    "impulse_invariant",
]

Transform = Literal["impulse", "gain_matched"]
_TRANSFORMS = ("impulse", "gain_matched")


def _rest_angle_deg(phi_nom_deg, gain_deg_per_Nm, M_p0_Nm, C_p_deg_per_Nm) -> Array:
    """The angle (deg) where a load of static gain G (deg/(N*m)) balances the
    passive torque alone: ``(phi_nom + G*M_p0)/(1 + G/C_p)``."""
    G = gain_deg_per_Nm
    return (phi_nom_deg + G * M_p0_Nm) / (1.0 + G / C_p_deg_per_Nm)


class AbstractSecondOrderLoad(eqx.Module):
    """A mass-spring-damper load, eq. (7): what [`SecondOrderLoad`][] (given
    by I, B, C) and [`NaturalLoad`][] (given by C, zeta, f_n) share.

    **Fields** (of every concrete load): `I_Nm_s2_per_deg`,
    `B_Nm_s_per_deg`, `C_deg_per_Nm`, `phi_nom_deg`, `zeta`, `f_n_hz`, and
    `transform` (static): how the discrete model discretises it,
    ``"impulse"`` (the paper's impulse-invariant transform, whose static gain
    is not C) or ``"gain_matched"`` (l3 rescaled so the gain is C).
    """

    I_Nm_s2_per_deg: AbstractVar[Array]
    B_Nm_s_per_deg: AbstractVar[Array]
    C_deg_per_Nm: AbstractVar[Array]
    phi_nom_deg: AbstractVar[Array]
    zeta: AbstractVar[Array]
    f_n_hz: AbstractVar[Array]
    transform: AbstractVar[Transform]

    def __check_init__(self):
        if self.transform not in _TRANSFORMS:
            raise ValueError(f"load transform must be one of {_TRANSFORMS}, got {self.transform!r}")

    def rest_angle_deg(self, M_p0_Nm, C_p_deg_per_Nm) -> Array:
        """Static equilibrium with the passive torque only, gain C:
        ``(phi_nom + C*M_p0)/(1 + C/C_p)``."""
        return _rest_angle_deg(self.phi_nom_deg, self.C_deg_per_Nm, M_p0_Nm, C_p_deg_per_Nm)

    def poles(self) -> tuple[Array, Array]:
        """The two poles (1/s) of ``I*s^2 + B*s + 1/C`` as complex numbers."""
        alpha = self.B_Nm_s_per_deg / (2.0 * self.I_Nm_s2_per_deg)
        disc = alpha**2 - 1.0 / (self.I_Nm_s2_per_deg * self.C_deg_per_Nm)
        root = jnp.sqrt(disc.astype(jnp.result_type(disc, 1j)))
        return -alpha + root, -alpha - root


class SecondOrderLoad(AbstractSecondOrderLoad):
    """A mass-spring-damper load, eq. (7), given by its inertia, damping and
    compliance.

    **Fields:** `I_Nm_s2_per_deg`, `B_Nm_s_per_deg`, `C_deg_per_Nm`,
    `phi_nom_deg`, `transform` (static; see [`AbstractSecondOrderLoad`][]).
    `zeta` and `f_n_hz` are derived from them.

    Build from natural parameters with [`SecondOrderLoad.from_natural`][].
    """

    I_Nm_s2_per_deg: Array = eqx.field(converter=jnp.asarray)
    B_Nm_s_per_deg: Array = eqx.field(converter=jnp.asarray)
    C_deg_per_Nm: Array = eqx.field(converter=jnp.asarray)
    phi_nom_deg: Array = eqx.field(converter=jnp.asarray)
    transform: Transform = eqx.field(default="impulse", static=True)

    @classmethod
    def from_natural(cls, C_deg_per_Nm, zeta, f_n_hz, phi_nom_deg, transform: Transform = "impulse"):
        """From compliance, damping ratio and natural frequency (the
        conversion of [`NaturalLoad`][]).

        ```python
        load = SecondOrderLoad.from_natural(200.0, 1.0, 1.0, 85.0)
        ```
        """
        natural = NaturalLoad(C_deg_per_Nm, zeta, f_n_hz, phi_nom_deg, transform)
        return cls(natural.I_Nm_s2_per_deg, natural.B_Nm_s_per_deg, natural.C_deg_per_Nm, natural.phi_nom_deg, transform)

    @property
    def zeta(self) -> Array:
        return self.B_Nm_s_per_deg / 2.0 * jnp.sqrt(self.C_deg_per_Nm / self.I_Nm_s2_per_deg)

    @property
    def f_n_hz(self) -> Array:
        return 1.0 / (2.0 * jnp.pi * jnp.sqrt(self.I_Nm_s2_per_deg * self.C_deg_per_Nm))


class NaturalLoad(AbstractSecondOrderLoad):
    """A mass-spring-damper load, eq. (7), given by its compliance, damping
    ratio and natural frequency (the experiment file's usual form): ``w =
    2*pi*f_n``, ``I = 1/(C*w^2)``, ``B = 2*zeta/(C*w)``.

    **Fields:** `C_deg_per_Nm`, `zeta` (-), `f_n_hz`, `phi_nom_deg`,
    `transform` (static; see [`AbstractSecondOrderLoad`][]), and
    `I_Nm_s2_per_deg`, `B_Nm_s_per_deg` computed from them when it is built
    (so a simulation sees the same numbers as with
    [`SecondOrderLoad.from_natural`][]; build a new one to change a value).

    ```python
    load = NaturalLoad(200.0, 1.0, 1.0, 85.0)
    ```
    """

    C_deg_per_Nm: Array
    zeta: Array
    f_n_hz: Array
    phi_nom_deg: Array
    I_Nm_s2_per_deg: Array
    B_Nm_s_per_deg: Array
    transform: Transform = eqx.field(static=True)

    def __init__(self, C_deg_per_Nm, zeta, f_n_hz, phi_nom_deg, transform: Transform = "impulse"):
        C = as_array(C_deg_per_Nm)
        w = 2.0 * jnp.pi * as_array(f_n_hz)
        self.C_deg_per_Nm = C
        self.zeta = as_array(zeta)
        self.f_n_hz = as_array(f_n_hz)
        self.phi_nom_deg = as_array(phi_nom_deg)
        self.I_Nm_s2_per_deg = 1.0 / (C * w * w)
        self.B_Nm_s_per_deg = 2.0 * self.zeta / (C * w)
        self.transform = transform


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
        return _rest_angle_deg(self.phi_nom_deg, self.static_gain_deg_per_Nm, M_p0_Nm, C_p_deg_per_Nm)

    def step(self, phi1: Array, phi2: Array, M1: Array) -> Array:
        """Eq. (8): the angle from the two previous angles and the last torque."""
        return self.l1 * phi1 + self.l2 * phi2 + self.l3 * M1 + (1.0 - self.l1 - self.l2) * self.phi_nom_deg


AnyLoad = AbstractSecondOrderLoad | DiscreteLoad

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


def impulse_invariant(load: AbstractSecondOrderLoad, T_sp_s) -> tuple[Array, Array, Array]:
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

    A `DiscreteLoad` is returned as it is; a second-order load is transformed
    as its `transform` says: impulse-invariant, or impulse-invariant with l3
    scaled so that the static gain ``l3/(1-l1-l2)`` equals C.
    """
    if isinstance(load, DiscreteLoad):
        return load
    l1, l2, l3 = impulse_invariant(load, T_sp_s)
    if load.transform == "gain_matched":
        l3 = load.C_deg_per_Nm * (1.0 - l1 - l2)
    return DiscreteLoad(l1, l2, l3, load.phi_nom_deg)
