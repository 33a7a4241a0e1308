"""The fit's objective: the model's torque along recorded angles (teacher
forcing), the output-error residuals of load trials, the normalised
residuals and their mean square."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from ..params import AbstractVelocityFactor, MuscleParams
from ..plant import ContinuousPlant
from ..simulate import previous_inputs, simulate_imposed
from .data import FitData, LoadData


class _Tempered(eqx.Module):
    """A velocity factor evaluated through its own surrogate `smooth` at a
    temperature (deg/s): what the model's step calls as ``f_velocity``."""

    factor: AbstractVelocityFactor
    temp_deg_per_s: Array

    @property
    def rest_state(self):
        return self.factor.rest_state

    def __call__(self, v, state_prev, dt):
        return self.factor.smooth(v, state_prev, dt, self.temp_deg_per_s)


def stimulus_u(params: MuscleParams, stim: Array, stim_is_pw: Array) -> Array:
    """Recruitment u of each trial's stimulation, `(B, N)`: the recruitment
    curve of pulse widths where `stim_is_pw` `(B,)`, else `stim` itself."""
    return jnp.where(stim_is_pw[:, None], params.recruitment(stim), stim)


def teacher_torque(params: MuscleParams, angle_deg: Array, u: Array, temp=0.0) -> tuple[Array, Array]:
    """Torque (N*m) of the imposed model along recorded angles, batched over
    trials: the model's own step (`simulate.simulate_imposed`), with the
    velocity factor through its surrogate `smooth` at temperature `temp`.

    **Arguments:** `angle_deg`, `u` of shape `(B, N)`; `temp` (deg/s) the
    surrogate's temperature (0: the exact model; only the two_line factor
    has a surrogate that differs from it).

    **Returns:** ``(torque_Nm, velocity_deg_per_s)``, both `(B, N)`.
    """
    tempered = eqx.tree_at(lambda p: p.f_velocity, params, _Tempered(params.f_velocity, jnp.asarray(temp)))
    out = jax.vmap(lambda angle, u_trial: simulate_imposed(tempered, angle, u_trial))(angle_deg, u)
    return out.torque_Nm, out.velocity_deg_per_s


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
