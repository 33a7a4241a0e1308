"""The fit's objective: the model's torque along recorded angles (teacher
forcing), the output-error residuals of load trials, the normalised
residuals and their mean square."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from ..params import Dynamic, MuscleParams, TwoLine
from ..plant import ContinuousPlant
from ..simulate import previous_inputs
from .data import FitData, LoadData

# Smooth-max temperature of the two-line factor per deg/s of surrogate temperature.
_TWO_LINE_FV_PER_DEG_S = 0.01


def _smax(x: Array, y: Array, temp: Array) -> Array:
    """``max(x, y)``, or the smooth ``max + temp*log1p(exp(-|x-y|/temp))``."""
    smooth = temp > 0
    safe = jnp.where(smooth, temp, 1.0)
    m = jnp.maximum(x, y)
    return jnp.where(smooth, m + safe * jnp.log1p(jnp.exp(-jnp.abs(x - y) / safe)), m)


def stimulus_u(params: MuscleParams, stim: Array, stim_is_pw: Array) -> Array:
    return jnp.where(stim_is_pw[:, None], params.recruitment(stim), stim)


def teacher_torque(params: MuscleParams, angle_deg: Array, u: Array, temp=0.0) -> tuple[Array, Array]:
    """Torque (N*m) of the imposed model along recorded angles, batched.

    **Arguments:** `angle_deg`, `u` of shape `(B, N)`; `temp` (deg/s) the
    two_line factor's smoothing temperature (0: the exact model, equal to
    `simulate_imposed`; the dynamic factor is always exact).

    **Returns:** ``(torque_Nm, velocity_deg_per_s)``, both `(B, N)`.
    """
    temp = jnp.asarray(temp)
    T = params.T_sp_s
    a = params.a
    zero = jnp.zeros_like(angle_deg[:, :1])
    v = jnp.concatenate([zero, jnp.diff(angle_deg, axis=1)], axis=1) / T
    fvel = params.f_velocity
    u_prev = previous_inputs(u)

    if isinstance(fvel, Dynamic):
        # the model's own factor (params.Dynamic), state E = exp(-s/tau); no surrogate:
        # thr is searched over gaps and, with angle noise, through `likelihood`

        def body(carry, x):
            A1, A2, E = carry
            up, vk = x
            A = params.activation_step(A1, A2, up)
            fv, E = fvel(vk, E, T)
            return (A, A1, E), (A, fv)

        zero = jnp.zeros(angle_deg.shape[0], angle_deg.dtype)
        _, (A, fv) = jax.lax.scan(body, (zero, zero, zero), (u_prev.T, v.T))  # A = 0 and s = +inf (E = 0) at rest
        A, fv = A.T, fv.T
    elif isinstance(fvel, TwoLine):

        def body(carry, up):
            A = 2.0 * a * carry[0] - a * a * carry[1] + (1.0 - a) ** 2 * up
            return jnp.stack([A, carry[0]]), A

        init = jnp.zeros((2, angle_deg.shape[0]), angle_deg.dtype)
        _, A = jax.lax.scan(body, init, u_prev.T)
        A = A.T
        t_fv = temp * _TWO_LINE_FV_PER_DEG_S
        line = jnp.maximum(_smax(1.0 - fvel.h3_s_per_deg * v, fvel.h1 - fvel.h2_s_per_deg * v, t_fv), 0.0)
        fv = jnp.where(v <= 0.0, 1.0, line)
    else:
        raise ValueError(f"the gradient fit supports the dynamic and two_line velocity factors, not {type(fvel).__name__}")
    torque = A * params.f_angle(angle_deg) * fv + params.passive(angle_deg)
    return torque, v


def _output_error_residuals(params: MuscleParams, data: LoadData) -> Array:
    plant = ContinuousPlant(data.n_sub)
    u = stimulus_u(params, data.stim, data.stim_is_pw)
    params = params.with_hinges()

    def one(load, u_trial):
        state = plant.init(params, load)

        def body(st, up):
            return plant.step(params, load, st, up)

        _, out = jax.lax.scan(body, state, previous_inputs(u_trial))
        return out.torque_Nm, out.angle_deg

    torque, angle = jax.vmap(one)(data.loads, u)
    rt = data.mask * (torque - data.torque_Nm) / data.torque_scale_Nm
    ra = data.mask * (angle - data.angle_deg) / data.angle_scale_deg
    return jnp.concatenate([rt, ra], axis=1)


def residuals(params: MuscleParams, data: FitData, temp=0.0, load_data: LoadData | None = None) -> Array:
    """Normalised residuals ``mask*(M_model - M_recorded)/M_scale``, shape `(B, N)`
    (teacher forcing; with `load_data`, output-error residuals of the load
    trials, torque and angle, are appended as `(L, 2N')` flattened after)."""
    u = stimulus_u(params, data.stim, data.stim_is_pw)
    torque, _ = teacher_torque(params, data.angle_deg, u, temp)
    r = data.mask * (torque - data.torque_Nm) / data.torque_scale_Nm
    if load_data is None:
        return r
    return jnp.concatenate([r.ravel(), _output_error_residuals(params, load_data).ravel()])


def n_valid_residuals(data: FitData, load_data) -> Array:
    n = data.n_valid
    if load_data is not None:
        n = n + 2.0 * jnp.sum(load_data.mask)
    return n


def loss(params: MuscleParams, data: FitData, temp=0.0, load_data: LoadData | None = None) -> Array:
    """Mean squared normalised residual (dimensionless)."""
    r = residuals(params, data, temp, load_data)
    return jnp.sum(r**2) / n_valid_residuals(data, load_data)
