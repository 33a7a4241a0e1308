"""The paper's explicit discrete model: one sample of docs/model.md "One sample, and the
index conventions", for the imposed (and isometric) protocol and for the load protocol.

State before sample k: ``(A_{k-1}, A_{k-2}, phi_{k-1}, s_{k-1})``, with s held
as the velocity factor's state (``exp(-s/tau)`` for `dynamic`); the step
takes ``u_{k-1}`` and ``phi_k`` and returns the state before sample k+1 with
the sample's outputs. The response at k therefore depends on u_0 .. u_{k-1}
only.

In the load protocol, ``phi_k = l1*phi_{k-1} + l2*phi_{k-2} + l3*M_{k-1} +
(1-l1-l2)*phi_nom`` depends on sample k-1 only, so it is computed at the end
of sample k-1 and carried ([`LoadState`][]): the same numbers, bit for bit,
as computing it at the start of sample k, with one fewer carried value (no
``M_{k-1}``, no ``phi_{k-2}``), which makes the forward pass and its
gradient cheaper (README, "Measured performance").
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array
from jax.ad_checkpoint import checkpoint_name

from .load import DiscreteLoad
from .params import MuscleParams

__all__ = [
    "Sample",
    "DiscreteState",
    "LoadState",
    "SAVED_IN_REVERSE",
    "velocity_deg_per_s",
    "muscle_torque",
    "squared_error",
    "init_imposed",
    "step_imposed",
    "init_load",
    "step_load",
]


class Sample(NamedTuple):
    """What one sample reports. Leaves are arrays of any batch shape; a
    simulation returns them stacked over time (leading axis N).

    - `angle_deg`: phi_k.
    - `torque_Nm`: total torque M_k = active + passive.
    - `activation`: A_k.
    - `velocity_deg_per_s`: v_k (the difference quotient (4) for the discrete
      model; the last substep's velocity for the continuous plant).
    - `fv`: the velocity factor fv_k.
    """

    angle_deg: Array
    torque_Nm: Array
    activation: Array
    velocity_deg_per_s: Array
    fv: Array


class DiscreteState(NamedTuple):
    """State of the discrete muscle model before sample k (see module docstring)."""

    A1: Array
    A2: Array
    phi1_deg: Array
    fv_state1: Array


class LoadState(NamedTuple):
    """State of the load protocol before sample k: the muscle's state and the
    angle ``phi_k`` the discrete load (8) has already computed for sample k."""

    muscle: DiscreteState
    phi_deg: Array


# The values a reverse pass over a scan of steps keeps per sample (with
# `SAVED_IN_REVERSE` as a `jax.checkpoint` policy); the rest of the step is
# recomputed from them and the carry. Named here, where they are computed.
SAVED_IN_REVERSE = ("f_angle", "fv", "torque")


def velocity_deg_per_s(angle_deg, prev_angle_deg, T_sp_s):
    """Eq. (4): the difference quotient ``(phi_k - phi_{k-1})/T_sp`` in deg/s,
    for JAX or NumPy arrays of any shapes that broadcast.

    The one velocity conversion of the package: the model's step, the fit's
    recorded velocities and thr's candidate gaps all use it, so they agree
    to the last bit (a sample sliding at ``v = thr`` has a quotient within
    a few ulp of thr, and which side of thr it lands on decides its branch).
    It multiplies by ``1/T_sp`` (one rounding of the reciprocal, then of the
    product), as the compiled step always has."""
    return (angle_deg - prev_angle_deg) * (1.0 / T_sp_s)


def muscle_torque(params: MuscleParams, activation: Array, angle_deg: Array, fv: Array) -> Array:
    """Eqs. (1), (5), (6): ``A*f_angle(phi)*fv + M_p0 - phi/C_p`` in N*m."""
    f_angle = checkpoint_name(params.f_angle(angle_deg), "f_angle")
    return checkpoint_name(activation * f_angle * checkpoint_name(fv, "fv") + params.passive(angle_deg), "torque")


def squared_error(sample: Sample, angle_deg: Array, torque_Nm: Array) -> Array:
    """A load trial's loss at one sample: the squared error of the angle
    (deg^2) plus that of the torque ((N*m)^2) against the recorded ones."""
    return (sample.angle_deg - angle_deg) ** 2 + (sample.torque_Nm - torque_Nm) ** 2


def _rest_state(params: MuscleParams, phi_deg: Array) -> DiscreteState:
    phi = jnp.asarray(phi_deg, dtype=jnp.result_type(phi_deg, params.a))
    zero = jnp.zeros_like(phi)
    return DiscreteState(zero, zero, phi, zero + params.f_velocity.rest_state)


def init_imposed(params: MuscleParams, angle0_deg: Array) -> DiscreteState:
    """At rest with ``phi_{-1} = phi_0`` (so v_0 = 0)."""
    return _rest_state(params, angle0_deg)


def init_load(params: MuscleParams, load: DiscreteLoad) -> LoadState:
    """At rest at the static equilibrium of the discrete load, gain l3/(1-l1-l2):
    ``phi_{-1} = phi_{-2}`` there, ``M_{-1}`` the passive torque, and ``phi_0``
    from the load (8) as every later sample's angle."""
    muscle = _rest_state(params, load.rest_angle_deg(params.passive.M_p0_Nm, params.passive.C_p_deg_per_Nm))
    phi_rest = muscle.phi1_deg
    return LoadState(muscle, load.step(phi_rest, phi_rest, params.passive(phi_rest)))


def step_imposed(params: MuscleParams, state: DiscreteState, u_prev: Array, angle_deg: Array) -> tuple[DiscreteState, Sample]:
    """Steps 2-6 for sample k with the angle ``phi_k`` given; ``u_prev = u_{k-1}``."""
    A = params.activation_step(state.A1, state.A2, u_prev)
    v = velocity_deg_per_s(angle_deg, state.phi1_deg, params.T_sp_s)  # a loop-invariant reciprocal, as in Passive
    fv, s = params.f_velocity(v, state.fv_state1, params.T_sp_s)
    M = muscle_torque(params, A, angle_deg, fv)
    new = DiscreteState(A, state.A1, angle_deg, s)
    return new, Sample(angle_deg, M, A, v, fv)


def step_load(params: MuscleParams, load: DiscreteLoad, state: LoadState, u_prev: Array) -> tuple[LoadState, Sample]:
    """Steps 1-6 for sample k: the angle phi_k (carried) into steps 2-6, then
    the load's angle for sample k+1 from phi_k, phi_{k-1} and M_k (8)."""
    phi = state.phi_deg
    muscle, out = step_imposed(params, state.muscle, u_prev, phi)
    return LoadState(muscle, load.step(phi, state.muscle.phi1_deg, out.torque_Nm)), out
