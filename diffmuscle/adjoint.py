"""The continuous plant's trial loss with a hand-written reverse pass.

``sum_k (phi_k - angle_k)^2 + (M_k - torque_k)^2`` of a free continuous-plant
trial, as `simulate.load_trial_loss` defines it, under a `jax.custom_vjp`
for velocity factors that give the reverse pass of their implicit solve
(`AbstractVelocityFactor.has_solve_vjp`). The forward pass is the plant's
own step; it keeps the state before every sample. The reverse pass runs
backwards over samples: it recomputes the sample's substeps from that state
(keeping their inputs and solved velocities, four values per substep),
runs back over them with the factor's `solve_implicit_vjp`, and carries
only the state's cotangent and a few scalar ones through the substep loop. The cotangents of f_angle's
hinges and of the implicit equation's coefficients are reduced once per
sample over its substeps, and mapped to the parameters and the load once per
trial (by `jax.vjp` of `_coefficients`), instead of being accumulated at
every substep as reverse mode of the plain scan does.

Reverse mode only: forward-mode differentiation (`jax.jvp`, `jax.jacfwd`) of
this loss is not defined.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from .load import SecondOrderLoad
from .model import muscle_torque, squared_error
from .params import MuscleParams
from .plant import ContinuousPlant, _SubstepConstants

__all__ = ["continuous_trial_loss"]


class _Coefficients(NamedTuple):
    """What a trial's substeps and samples depend on, per trial: the
    substeps' constants, ``q = exp(-h/tau)`` of the recovery, the velocity
    factor's h1, h2 and thr, the activation pole, the passive torque's
    offset and reciprocal compliance, and the rest angle."""

    consts: _SubstepConstants
    q: Array
    h1: Array
    h2: Array
    thr: Array
    a: Array
    M_p0: Array
    inv_C_p: Array
    phi0: Array


def _coefficients(plant: ContinuousPlant, params: MuscleParams, load: SecondOrderLoad) -> _Coefficients:
    consts = plant.constants(params, load)
    fv = params.f_velocity
    return _Coefficients(
        consts,
        jnp.exp(-consts.h / fv.tau_s),
        fv.h1,
        fv.h2_s_per_deg,
        fv.thr_deg_per_s,
        params.a,
        params.passive.M_p0_Nm,
        1.0 / params.passive.C_p_deg_per_Nm,
        plant.rest_angle_deg(params, load),
    )


def _forward(plant, params, load, u_prev, angle, torque):
    """The loss and the plant's state before every sample."""

    def body(carry, x):
        state, sse = carry
        u, phi_rec, M_rec = x
        new, out = plant.step(params, load, state, u)
        return (new, sse + squared_error(out, phi_rec, M_rec)), state

    init = (plant.init(params, load), jnp.zeros((), jnp.result_type(params.a, u_prev)))
    (_, sse), states = jax.lax.scan(body, init, (u_prev, angle, torque))
    return sse, states


def _period_inputs(plant, params, load, consts, A, phi, v, E):
    """The period's substeps from ``(phi, v, E)`` at activation A, as the
    plant runs them: the inputs of every substep (each of shape `(n_sub,)`)
    with the velocity each substep solved for, and the period's end
    ``(phi, v, E, fv)``."""

    def sub(carry, _):
        new = plant.substep(params, load, A, *carry[:3], consts)
        return new, (*carry[:3], new[1])

    end, inputs = jax.lax.scan(sub, (phi, v, E, jnp.ones_like(phi)), None, length=plant.n_sub)
    return inputs, end


def _backward(plant, params, load, states, u_prev, angle, torque, g):
    """Cotangents of `params`, `load` and the three series, given the loss's
    cotangent `g` and the states the forward pass kept."""
    coef, coef_vjp = jax.vjp(lambda p, ld: _coefficients(plant, p, ld), params, load)
    c = coef.consts
    fvel = params.f_velocity
    curve = c.f_angle

    def curve_and_slope(phi):
        return jax.jvp(curve, (phi,), (jnp.ones_like(phi),))

    zero = jnp.zeros_like(g)
    # per-sample accumulators of the scalar coefficients (the curve's are reduced per sample)
    scalars0 = dict(alpha=zero, inv_alpha=zero, h=zero, h1=zero, h2=zero, thr=zero, q=zero, a=zero, M_p0=zero, inv_C_p=zero)
    beta0 = (zero, zero, zero)  # beta_v, beta_phi, beta_0
    curve0 = jax.tree_util.tree_map(jnp.zeros_like, curve)

    def sample(carry, x):
        (ct_A, ct_A1, ct_phi, ct_v, ct_E), acc, ct_beta_coef, ct_curve = carry
        state, u, phi_rec, M_rec = x
        A1, A2 = state.A1, state.A2
        (phis, vs, Es, v_outs), (phi, _, _, fv) = _period_inputs(
            plant, params, load, c, A1, state.phi_deg, state.v_deg_per_s, state.fv_state
        )
        A = params.activation_step(A1, A2, u)
        M = muscle_torque(params, A, phi, fv)
        ct_phi_rec = -2.0 * g * (phi - phi_rec)
        ct_M = 2.0 * g * (M - M_rec)
        f_k, slope_k = curve_and_slope(phi)
        # M_k = A_k*f(phi_k)*fv_k + M_p0 - phi_k/C_p
        ct_A = ct_A + ct_M * f_k * fv
        ct_phi = ct_phi - ct_phi_rec + ct_M * (A * slope_k * fv - coef.inv_C_p)
        ct_fv = ct_M * A * f_k
        ct_f_k = ct_M * A * fv
        acc = dict(acc, M_p0=acc["M_p0"] + ct_M, inv_C_p=acc["inv_C_p"] - ct_M * phi)

        def substep(cc, y):
            ct_phi, ct_v, ct_E, ct_fv, ct_A1_sub, acc = cc
            phi_j, v_j, E_j, v_out = y
            beta = c.beta_v * v_j + c.beta_phi * phi_j + c.beta_0
            f_j, slope_j = curve_and_slope(phi_j)
            K = A1 * f_j
            # phi' = phi + h*v'
            (ct_al, ct_ia, ct_beta, ct_K, ct_E_in), (ct_h1, ct_h2, ct_thr, ct_q) = fvel.solve_implicit_vjp(
                coef.q, c.alpha, c.inv_alpha, beta, K, E_j, v_out, ct_v + c.h * ct_phi, ct_fv, ct_E
            )
            acc = dict(
                acc,
                alpha=acc["alpha"] + ct_al,
                inv_alpha=acc["inv_alpha"] + ct_ia,
                h=acc["h"] + ct_phi * v_out,
                h1=acc["h1"] + ct_h1,
                h2=acc["h2"] + ct_h2,
                thr=acc["thr"] + ct_thr,
                q=acc["q"] + ct_q,
            )
            new = (ct_phi + c.beta_phi * ct_beta + A1 * slope_j * ct_K, c.beta_v * ct_beta, ct_E_in, jnp.zeros_like(ct_fv))
            return (*new, ct_A1_sub + f_j * ct_K, acc), (ct_beta, A1 * ct_K)

        (ct_phi, ct_v, ct_E, _, ct_A1_sub, acc), (ct_betas, ct_fs) = jax.lax.scan(
            substep, (ct_phi, ct_v, ct_E, ct_fv, zero, acc), (phis, vs, Es, v_outs), reverse=True
        )
        ct_beta_coef = (
            ct_beta_coef[0] + jnp.sum(ct_betas * vs),
            ct_beta_coef[1] + jnp.sum(ct_betas * phis),
            ct_beta_coef[2] + jnp.sum(ct_betas),
        )
        # the curve at the substeps' angles and at phi_k, one reduction per sample
        (ct_curve_j,) = jax.vjp(lambda cv: cv(phis), curve)[1](ct_fs)
        (ct_curve_k,) = jax.vjp(lambda cv: cv(phi), curve)[1](ct_f_k)
        ct_curve = jax.tree_util.tree_map(lambda x, y, z: x + y + z, ct_curve, ct_curve_j, ct_curve_k)
        # A_k = 2a*A_{k-1} - a^2*A_{k-2} + (1-a)^2*u_{k-1}
        a = coef.a
        acc = dict(acc, a=acc["a"] + ct_A * (2.0 * A1 - 2.0 * a * A2 - 2.0 * (1.0 - a) * u))
        ct_u = (1.0 - a) ** 2 * ct_A
        ct_state = (ct_A1 + 2.0 * a * ct_A + ct_A1_sub, -a * a * ct_A, ct_phi, ct_v, ct_E)
        return (ct_state, acc, ct_beta_coef, ct_curve), (ct_u, ct_phi_rec, -ct_M)

    init = ((zero,) * 5, scalars0, beta0, curve0)
    (ct_state, acc, ct_bc, ct_curve), (ct_u, ct_angle, ct_torque) = jax.lax.scan(
        sample, init, (states, u_prev, angle, torque), reverse=True
    )
    ct_consts = _SubstepConstants(acc["h"], acc["alpha"], acc["inv_alpha"], *ct_bc, ct_curve)
    ct_coef = _Coefficients(
        ct_consts, acc["q"], acc["h1"], acc["h2"], acc["thr"], acc["a"], acc["M_p0"], acc["inv_C_p"], ct_state[2]
    )
    ct_params, ct_load = coef_vjp(ct_coef)
    return ct_params, ct_load, ct_u, ct_angle, ct_torque


def continuous_trial_loss(
    params: MuscleParams, load: SecondOrderLoad, u_prev: Array, angle_deg: Array, torque_Nm: Array, plant: ContinuousPlant
) -> Array:
    """The trial loss of `simulate.load_trial_loss` on the continuous plant,
    its reverse pass hand-written (module docstring).

    **Arguments:** `params` with f_angle as hinges (`MuscleParams.with_hinges`)
    and a velocity factor with ``has_solve_vjp``; the plant's prepared `load`;
    ``u_{k-1}``, the recorded angle (deg) and torque (N*m), shape `(N,)`;
    the `ContinuousPlant`. **Returns:** a scalar.
    """
    if not params.f_velocity.has_solve_vjp:
        raise ValueError(f"{type(params.f_velocity).__name__} gives no reverse pass of its implicit solve")
    return _trial_loss(plant, params, load, u_prev, angle_deg, torque_Nm)


def _trial_loss_primal(plant, params, load, u_prev, angle, torque):
    return _forward(plant, params, load, u_prev, angle, torque)[0]


def _trial_loss_fwd(plant, params, load, u_prev, angle, torque):
    sse, states = _forward(plant, params, load, u_prev, angle, torque)
    return sse, (params, load, states, u_prev, angle, torque)


def _trial_loss_bwd(plant, residuals, g):
    return _backward(plant, *residuals, g)


_trial_loss = jax.custom_vjp(_trial_loss_primal, nondiff_argnums=(0,))
_trial_loss.defvjp(_trial_loss_fwd, _trial_loss_bwd)
