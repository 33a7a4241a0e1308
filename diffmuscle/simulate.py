"""Simulation entry points: one `lax.scan` over samples under `eqx.filter_jit`.

Every function takes arrays of one trial; batch with ``eqx.filter_vmap``
(parameter sets, loads and inputs may all carry a batch axis). Only array
shapes, the plant's kind/`n_sub` and `unroll` are static: new values never
recompile.
"""

from __future__ import annotations

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from . import model
from ._dtypes import as_array
from .adjoint import continuous_trial_loss
from .errors import StabilityWarning
from .load import AnyLoad, DiscreteLoad
from .model import Sample
from .params import AbstractVelocityFactor, MuscleParams, activation_step
from .plant import AbstractPlant, ContinuousPlant, DiscretePlant

__all__ = [
    "simulate_imposed",
    "simulate_load",
    "simulate_load_substeps",
    "simulate_activation",
    "simulate_velocity_factor",
    "load_trial_loss",
    "previous_inputs",
    "discrete_loop_gain",
    "StabilityWarning",
]


def previous_inputs(u: Array) -> Array:
    """``u_{k-1}`` for k = 0..N-1 along the last axis, with ``u_{-1} = 0``."""
    return jnp.concatenate([jnp.zeros_like(u[..., :1]), u[..., :-1]], axis=-1)


@eqx.filter_jit
def _simulate_imposed(params, angle_deg, u, unroll):
    params = params.with_hinges()

    def body(state, x):
        return model.step_imposed(params, state, *x)

    state = model.init_imposed(params, angle_deg[0])
    _, out = jax.lax.scan(body, state, (previous_inputs(u), angle_deg), unroll=unroll)
    return out


def simulate_imposed(params: MuscleParams, angle_deg: Array, u: Array, *, unroll: int = 1) -> Sample:
    """Isometric / imposed protocol: the angle is given, the torque simulated.

    **Arguments:**
    - `params`: a [`MuscleParams`][].
    - `angle_deg`: imposed angle phi_k, shape `(N,)` (constant for isometric).
    - `u`: recruitment u_k, shape `(N,)` (use ``params.recruitment(pw)`` for
      pulse widths).

    **Returns:** a [`Sample`][] of arrays of shape `(N,)`. This is also the
    teacher-forced model of a load trial, given its recorded angles.

    ```python
    out = simulate_imposed(params, jnp.full(60, 90.0), jnp.full(60, 0.5))
    out.torque_Nm
    ```
    """
    return _simulate_imposed(params, jnp.asarray(angle_deg), jnp.asarray(u), unroll)


@jax.jit
def _simulate_activation(a, u):
    def body(carry, u_prev):
        A1, A2 = carry
        A = activation_step(a, A1, A2, u_prev)
        return (A, A1), A

    zero = jnp.zeros(u.shape[:-1], jnp.result_type(a, u))
    _, A = jax.lax.scan(body, (zero, zero), jnp.moveaxis(previous_inputs(u), -1, 0))
    return jnp.moveaxis(A, 0, -1)


def simulate_activation(a, u: Array) -> Array:
    """Recursion (2) from rest (``A_{-1} = A_{-2} = 0``, ``u_{-1} = 0``).

    **Arguments:** `a`: the activation pole (0 < a < 1, a scalar); `u`:
    recruitment u_k, shape `(..., N)` (time last; leading axes are trials).
    **Returns:** A_k, the shape of `u`.

    ```python
    A = simulate_activation(0.2, jnp.ones(20))   # rises to 1
    ```
    """
    return _simulate_activation(as_array(a), as_array(u))


@eqx.filter_jit
def _simulate_velocity_factor(f_velocity, v, dt):
    def body(state, v_k):
        fv, state = f_velocity(v_k, state, dt)
        return state, fv

    state = jnp.zeros(v.shape[:-1], jnp.result_type(v, dt)) + f_velocity.rest_state
    _, fv = jax.lax.scan(body, state, jnp.moveaxis(v, -1, 0))
    return jnp.moveaxis(fv, 0, -1)


def simulate_velocity_factor(f_velocity: AbstractVelocityFactor, v_deg_per_s: Array, T_sp_s) -> Array:
    """A velocity factor run along velocities v_k (deg/s) from its rest state
    (``s_{-1} = +inf``), one sample every `T_sp_s` (s).

    **Arguments:** `v_deg_per_s`: shape `(..., N)` (time last; leading axes
    are trials).
    **Returns:** fv_k, the shape of `v_deg_per_s`.
    """
    return _simulate_velocity_factor(f_velocity, as_array(v_deg_per_s), as_array(T_sp_s))


@eqx.filter_jit
def _simulate_load(params, load, u, plant, unroll):
    params = params.with_hinges()
    prepared = plant.prepare(params, load)

    def body(state, u_prev):
        return plant.step(params, prepared, state, u_prev)

    state = plant.init(params, prepared)
    _, out = jax.lax.scan(body, state, previous_inputs(u), unroll=unroll)
    return out


def discrete_loop_gain(params: MuscleParams, load: DiscreteLoad, out: Sample) -> Array | None:
    """``l3*max(A*f_angle)*h3/T_sp`` along a simulated trial (docs/model.md,
    "Two plants, and why"): above 1 the explicit model's velocity damping overshoots
    within one sample. None if the velocity factor has no slope h3."""
    slope = params.f_velocity.damping_slope_s_per_deg
    if slope is None:
        return None
    drive = jnp.max(out.activation * params.f_angle(out.angle_deg))
    return load.l3 * drive * slope / params.T_sp_s


def simulate_load(
    params: MuscleParams, load: AnyLoad, u: Array, plant: AbstractPlant = DiscretePlant(), *, unroll: int = 1
) -> Sample:
    """Load protocol: the muscle drives the load from its rest state.

    **Arguments:**
    - `params`: a [`MuscleParams`][].
    - `load`: a `SecondOrderLoad` or a `DiscreteLoad`.
    - `u`: recruitment u_k, shape `(N,)`.
    - `plant`: `DiscretePlant()` (the paper's model, the default here) or
      `ContinuousPlant(n_sub)` (the physical plant; needs a `SecondOrderLoad`).
    - `unroll`: `lax.scan` unroll factor (static).

    **Returns:** a [`Sample`][] of arrays of shape `(N,)`.

    Warns (`StabilityWarning`) when called outside a transformation and the
    discrete model's loop gain exceeds 1, or when the continuous plant's
    factor rises with velocity (h2 < 0), which can make a light load run away.
    """
    u = jnp.asarray(u)
    out = _simulate_load(params, load, u, plant, unroll)
    if not isinstance(out.angle_deg, jax.core.Tracer):
        _warn_unstable(params, load, plant, out)
    return out


@eqx.filter_jit
def _simulate_load_substeps(params, load, u, plant):
    params = params.with_hinges()
    prepared = plant.prepare(params, load)

    def body(state, u_prev):
        state, sample, angles = plant.traced_step(params, prepared, state, u_prev, trace=True)
        return state, (sample, angles)

    _, (out, angles) = jax.lax.scan(body, plant.init(params, prepared), previous_inputs(u))
    return out, angles


def simulate_load_substeps(
    params: MuscleParams, load: AnyLoad, u: Array, plant: ContinuousPlant = ContinuousPlant()
) -> tuple[Sample, Array]:
    """`simulate_load` on the continuous plant, with the angle at every substep.

    **Arguments:** as [`simulate_load`][]; `plant` must be a `ContinuousPlant`.

    **Returns:** ``(samples, angles_deg)``: the [`Sample`][] of shape `(N,)`
    as `simulate_load` gives it, and the angle (deg) after every substep,
    shape `(N, n_sub)`. Row k covers the period that ends at sample k:
    ``angles_deg[k, j]`` is the angle at ``t = (k - 1 + (j + 1)/n_sub)*T_sp``,
    so ``angles_deg[k, -1]`` is sample k's angle (row 0 is the rest before
    the trial). This is the plant's own high-rate trajectory (a rig's
    angle sensor, before noise).

    ```python
    out, dense = simulate_load_substeps(params, load, u, ContinuousPlant(100))  # 1 kHz at T_sp 0.1 s
    ```
    """
    if not isinstance(plant, ContinuousPlant):
        raise ValueError(f"simulate_load_substeps needs a ContinuousPlant, got {type(plant).__name__}")
    return _simulate_load_substeps(params, load, jnp.asarray(u), plant)


def _warn_unstable(params, load, plant, out):
    h2 = getattr(params.f_velocity, "h2_s_per_deg", None)
    if isinstance(plant, DiscretePlant):
        gain = discrete_loop_gain(params, plant.prepare(params, load), out)
        if gain is not None and jnp.ndim(gain) == 0 and float(gain) > 1.0:
            warnings.warn(
                f"discrete model in load mode: loop gain l3*max(A*f_angle)*h3/T_sp = {float(gain):.3g} > 1; "
                "the explicit step is likely in a limit cycle. Use ContinuousPlant() for free simulation.",
                StabilityWarning,
                stacklevel=3,
            )
    elif isinstance(plant, ContinuousPlant) and h2 is not None and jnp.ndim(h2) == 0 and float(h2) < 0:
        warnings.warn(
            f"h2 = {float(h2):.3g} s/deg < 0: the muscle adds negative damping and a light load can run away",
            StabilityWarning,
            stacklevel=3,
        )


@eqx.filter_jit
def _load_trial_loss(params, load, u, angle_deg, torque_Nm, plant, unroll):
    params = params.with_hinges()
    prepared = plant.prepare(params, load)
    if isinstance(plant, ContinuousPlant) and params.f_velocity.has_solve_vjp:
        return continuous_trial_loss(params, prepared, previous_inputs(u), angle_deg, torque_Nm, plant)

    def body(carry, x):
        state, sse = carry
        u_prev, phi_rec, M_rec = x
        state, out = plant.step(params, prepared, state, u_prev)
        return (state, sse + model.squared_error(out, phi_rec, M_rec)), None

    if plant.checkpoint_steps:
        body = jax.checkpoint(body)
    else:
        # Reverse mode keeps the carry and model.SAVED_IN_REVERSE per sample
        # (8 values, not the ~36 JAX stores otherwise) and recomputes the rest
        # of the step. For large batches those stored values, not the
        # arithmetic, set the gradient's cost: they leave the cache.
        policy = jax.checkpoint_policies.save_only_these_names(*model.SAVED_IN_REVERSE)
        body = jax.checkpoint(body, policy=policy, prevent_cse=False)

    init = (plant.init(params, prepared), jnp.zeros((), jnp.result_type(params.a, u)))
    (_, sse), _ = jax.lax.scan(body, init, (previous_inputs(u), angle_deg, torque_Nm), unroll=unroll)
    return sse


def load_trial_loss(
    params: MuscleParams,
    load: AnyLoad,
    u: Array,
    angle_deg: Array,
    torque_Nm: Array,
    plant: AbstractPlant = DiscretePlant(),
    *,
    unroll: int = 1,
) -> Array:
    """Sum over samples of ``(phi_k - angle_k)^2 + (M_k - torque_k)^2`` for a
    freely simulated load trial (deg^2 and (N*m)^2 summed as they are: weight
    the targets to taste). The sum is accumulated in the scan's carry, so no
    trajectory is stored: the cheap path for batches and gradients.

    **Arguments:** as [`simulate_load`][], plus the recorded `angle_deg` and
    `torque_Nm`, shape `(N,)`. **Returns:** a scalar.

    On the continuous plant with a velocity factor that gives the reverse
    pass of its solve (`Dynamic`), the loss's reverse pass is hand-written
    (`diffmuscle.adjoint`): the same gradient, cheaper; forward-mode
    differentiation is then not defined and `unroll` is not used.
    """
    return _load_trial_loss(params, load, jnp.asarray(u), jnp.asarray(angle_deg), jnp.asarray(torque_Nm), plant, unroll)
