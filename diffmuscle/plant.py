"""Plants: what produces the angle in a load trial.

- [`DiscretePlant`][]: the paper's explicit model (eq. 8 closed on eq. 1-6).
  Often unstable against a light load (docs/model.md, "Two plants, and why").
- [`ContinuousPlant`][]: the load ODE (7) coupled with the muscle, integrated
  with `n_sub` implicit-Euler substeps per stimulus period, each solved
  exactly on the pieces of the (piecewise-linear) velocity factor.

A plant has three pure functions, all usable under jit, vmap and grad:
``prepare(params, load)`` (once per trial: discretise, check),
``init(params, prepared)`` (the rest state) and
``step(params, prepared, state, u_prev) -> (state, Sample)`` (one sample).
"""

from __future__ import annotations

import abc
from typing import ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from . import model
from ._piecewise import HingeCurve
from .load import AbstractSecondOrderLoad, AnyLoad, DiscreteLoad, discretise
from .model import Sample, muscle_torque
from .params import MuscleParams

__all__ = ["AbstractPlant", "DiscretePlant", "ContinuousPlant", "ContinuousState", "substep_residual"]


class AbstractPlant(eqx.Module):
    """Interface of a plant; see the module docstring.

    `checkpoint_steps`: whether a scan over samples should rematerialise
    each step entirely in reverse mode (`jax.checkpoint`) instead of storing
    its intermediates. True for the continuous plant, whose substeps would
    all be stored; False for the discrete model, which instead keeps the
    carry and the values named in `model.SAVED_IN_REVERSE` per sample
    (README, "Measured performance", has the measurements).
    """

    kind: ClassVar[str]
    checkpoint_steps: ClassVar[bool] = False

    @abc.abstractmethod
    def prepare(self, params: MuscleParams, load: AnyLoad):
        raise NotImplementedError

    @abc.abstractmethod
    def init(self, params: MuscleParams, prepared):
        raise NotImplementedError

    @abc.abstractmethod
    def step(self, params: MuscleParams, prepared, state, u_prev: Array):
        raise NotImplementedError

    @abc.abstractmethod
    def rest_angle_deg(self, params: MuscleParams, prepared) -> Array:
        raise NotImplementedError


class DiscretePlant(AbstractPlant):
    """The paper's discrete model as a plant. A second-order load is
    discretised by its own `transform`; a `DiscreteLoad` is used as given."""

    kind: ClassVar[str] = "discrete"

    def prepare(self, params, load):
        return discretise(load, params.T_sp_s)

    def init(self, params, prepared: DiscreteLoad):
        return model.init_load(params, prepared)

    def step(self, params, prepared: DiscreteLoad, state, u_prev):
        return model.step_load(params, prepared, state, u_prev)

    def rest_angle_deg(self, params, prepared: DiscreteLoad):
        return prepared.rest_angle_deg(params.passive.M_p0_Nm, params.passive.C_p_deg_per_Nm)


class ContinuousState(NamedTuple):
    """State of the continuous plant at t_{k-1}: activations ``A_{k-1}``,
    ``A_{k-2}``, the load's ``phi`` and ``v``, and the velocity factor's state."""

    A1: Array
    A2: Array
    phi_deg: Array
    v_deg_per_s: Array
    fv_state: Array


def _implicit_coefficients(params: MuscleParams, load: AbstractSecondOrderLoad, phi_n, v_n, h):
    # I*(v - v_n)/h + B*v + (phi_n + h*v - phi_nom)/C
    #   = K*fv(v) + M_p0 - (phi_n + h*v)/C_p     rearranged as  alpha*v + beta = K*fv(v)
    I, B, C = load.I_Nm_s2_per_deg, load.B_Nm_s_per_deg, load.C_deg_per_Nm
    C_p = params.passive.C_p_deg_per_Nm
    alpha = I / h + B + h / C + h / C_p
    beta = -I * v_n / h + (phi_n - load.phi_nom_deg) / C - params.passive.M_p0_Nm + phi_n / C_p
    return alpha, beta


def substep_residual(params: MuscleParams, load: AbstractSecondOrderLoad, A, phi_n, v_n, s_n, h, v):
    """Residual (N*m) of the implicit substep equation at a velocity ``v``."""
    alpha, beta = _implicit_coefficients(params, load, phi_n, v_n, h)
    fv, _ = params.f_velocity(v, s_n, h)
    return alpha * v + beta - A * params.f_angle(phi_n) * fv


class _SubstepConstants(NamedTuple):
    h: Array
    alpha: Array
    inv_alpha: Array
    beta_v: Array
    beta_phi: Array
    beta_0: Array
    f_angle: HingeCurve


class ContinuousPlant(AbstractPlant):
    """The physical plant: load ODE (7) and muscle, implicit Euler in the
    velocity with `n_sub` substeps per stimulus period (default 10: the
    paper's 100 Hz load at T_sp = 0.1 s). Needs a second-order load.

    Within period k the activation is A_k; the sample at t_k reports phi_k and
    ``M_k = A_k*f_angle(phi_k)*fv_k + M_p0 - phi_k/C_p`` with fv_k from the
    last substep's solve (1 at rest).
    """

    kind: ClassVar[str] = "continuous"
    checkpoint_steps: ClassVar[bool] = True
    n_sub: int = eqx.field(default=10, static=True)

    def __check_init__(self):
        if not isinstance(self.n_sub, int) or self.n_sub < 1:
            raise ValueError(f"n_sub must be a positive integer, got {self.n_sub!r}")

    def prepare(self, params, load):
        if not isinstance(load, AbstractSecondOrderLoad):
            raise ValueError(
                "the continuous plant needs a load given as (I, B, C, phi_nom) or (C, zeta, f_n, phi_nom); "
                "a direct (l1, l2, l3) load cannot drive it"
            )
        return load

    def rest_angle_deg(self, params, prepared: AbstractSecondOrderLoad):
        return prepared.rest_angle_deg(params.passive.M_p0_Nm, params.passive.C_p_deg_per_Nm)

    def init(self, params, prepared: AbstractSecondOrderLoad):
        phi = self.rest_angle_deg(params, prepared)
        phi = jnp.asarray(phi, jnp.result_type(phi, params.a))
        zero = jnp.zeros_like(phi)
        return ContinuousState(zero, zero, phi, zero, zero + params.f_velocity.rest_state)

    def constants(self, params: MuscleParams, load: AbstractSecondOrderLoad) -> _SubstepConstants:
        """What the substeps of a trial share: the implicit equation's
        ``alpha`` and the coefficients of ``beta``, and f_angle's hinges."""
        I, B, C = load.I_Nm_s2_per_deg, load.B_Nm_s_per_deg, load.C_deg_per_Nm
        C_p = params.passive.C_p_deg_per_Nm
        h = params.T_sp_s / self.n_sub
        alpha = I / h + B + h / C + h / C_p
        return _SubstepConstants(
            h,
            alpha,
            1.0 / alpha,
            -I / h,
            1.0 / C + 1.0 / C_p,
            -load.phi_nom_deg / C - params.passive.M_p0_Nm,
            params.with_hinges().f_angle,
        )

    def substep(self, params, load: AbstractSecondOrderLoad, A, phi, v, s, consts: _SubstepConstants | None = None):
        """One implicit-Euler substep of length ``h = T_sp/n_sub`` at
        activation A from ``(phi, v, s)``.

        **Returns:** ``(phi, v, s, fv)`` after the substep.
        """
        c = self.constants(params, load) if consts is None else consts
        # beta = -I*v_n/h + (phi_n - phi_nom)/C - M_p0 + phi_n/C_p
        beta = c.beta_v * v + c.beta_phi * phi + c.beta_0
        K = A * c.f_angle(phi)
        v_new, fv, s_new = params.f_velocity.solve_implicit(c.alpha, c.inv_alpha, beta, K, s, c.h)
        return phi + c.h * v_new, v_new, s_new, fv

    def substeps(self, params, load: AbstractSecondOrderLoad, A, phi, v, s, trace: bool = False):
        """Integrate one stimulus period at activation A from ``(phi, v, s)``.

        **Returns:** ``(phi, v, s, fv, angles)``: the state and factor at the
        period's end; with `trace` (static) ``angles`` is the angle (deg)
        after every substep, shape `(n_sub,)`, else None.
        """
        consts = self.constants(params, load)

        def sub(carry, _):
            new = self.substep(params, load, A, *carry[:3], consts)
            return new, (new[0] if trace else None)

        init = (phi, v, s, jnp.ones_like(phi))
        (phi, v, s, fv), angles = jax.lax.scan(sub, init, None, length=self.n_sub)
        return phi, v, s, fv, angles

    def step(self, params, prepared: AbstractSecondOrderLoad, state: ContinuousState, u_prev):
        state, sample, _ = self.traced_step(params, prepared, state, u_prev, trace=False)
        return state, sample

    def traced_step(self, params, prepared: AbstractSecondOrderLoad, state: ContinuousState, u_prev, trace: bool = True):
        """`step`, and with `trace` (static) the angle after every substep of
        the period that ends at this sample, shape `(n_sub,)` (else None).

        **Returns:** ``(state, Sample, angles)``.
        """
        # Period k-1 runs at A_{k-1} and ends at t_k with phi_k.
        phi, v, s, fv, angles = self.substeps(params, prepared, state.A1, state.phi_deg, state.v_deg_per_s, state.fv_state, trace)
        A = params.activation_step(state.A1, state.A2, u_prev)
        M = muscle_torque(params, A, phi, fv)
        return ContinuousState(A, state.A1, phi, v, s), Sample(phi, M, A, v, fv), angles
