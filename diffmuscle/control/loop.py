"""The closed loop's scan: controller and plant in one `lax.scan` (docs/model.md,
"One sample, and the index conventions"), and the trial or score it returns.

Within sample k the plant first produces ``phi_k`` from its inputs up to
k-1, then the controller computes ``u_k`` from ``phi_k + noise_k``. The
controller outputs ``pw_k = R_model^{-1}(u_k)``; the plant receives
``u_plant_k = R_plant(pw_k)``. The plant starts at its own rest state.

Everything that does not depend on the plant (the feedforward, the error
reference, the delayed reference for the score) is computed before the scan;
the carry is the plant's state, the controller's three numbers and u_plant.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from ..params import MuscleParams
from ..plant import AbstractPlant
from .compensator import SATURATION_TOL
from .controllers import AbstractController
from .score import delayed, safe_sqrt

__all__ = ["ClosedLoopTrial", "ClosedLoopScore", "scan_closed_loop"]


class ClosedLoopTrial(NamedTuple):
    """One closed-loop trial; arrays of shape `(N,)` (batch axes in front under vmap).

    - `angle_deg`, `torque_Nm`: the plant's phi_k and M_k.
    - `u`: the controller's (clipped) u_k; `pulse_width_us`: ``R_model^{-1}(u_k)``;
      `u_plant`: ``R_plant(pw_k)``, what the plant's muscle receives.
    - `reference_deg`: r_k.
    - `rms_deg`: the paper's score (docs/model.md, "The score and the reference"), scalar.
    - `n_saturated_low`, `n_saturated_high`: samples whose unclipped command
      was below 0 / above 1 (beyond `SATURATION_TOL`), int scalars.
    """

    angle_deg: Array
    torque_Nm: Array
    u: Array
    pulse_width_us: Array
    u_plant: Array
    reference_deg: Array
    rms_deg: Array
    n_saturated_low: Array
    n_saturated_high: Array


class ClosedLoopScore(NamedTuple):
    """The scalars of a [`ClosedLoopTrial`][] only (nothing stacked over time)."""

    rms_deg: Array
    n_saturated_low: Array
    n_saturated_high: Array


def scan_closed_loop(
    controller: AbstractController,
    plant_params: MuscleParams,
    plant_load,
    reference_deg,
    noise_deg,
    plant: AbstractPlant,
    full: bool,
) -> ClosedLoopTrial | ClosedLoopScore:
    """The closed loop's scan for one trial, unjitted (callers jit and vmap it).

    **Arguments:** as [`closed_loop`][] (the load and noise of one trial,
    `noise_deg` shape `(N,)`, no checks); `full` (static) chooses a
    [`ClosedLoopTrial`][] (True) or a [`ClosedLoopScore`][].
    """
    plant_params = plant_params.with_hinges()
    prepared = plant.prepare(plant_params, plant_load)
    c, r_e = controller.schedule(reference_deg)
    r_score = delayed(reference_deg, 2)
    dtype = jnp.result_type(reference_deg, plant_params.a)
    pstate = plant.init(plant_params, prepared)
    zero = jnp.zeros((), dtype)
    rc_model = controller.model_recruitment
    rc_plant = plant_params.recruitment

    def body(carry, x):
        pstate, cstate, u_plant_prev, acc = carry
        c_k, r_e_k, n_k, rs_k, k = x
        pstate, sample = plant.step(plant_params, prepared, pstate, u_plant_prev)
        phi = sample.angle_deg
        cstate, u, raw = controller.step(cstate, c_k, r_e_k, phi + n_k)
        pw = rc_model.inverse(u)
        u_plant = rc_plant(pw)
        if full:
            out = (phi, sample.torque_Nm, u, pw, u_plant, raw)
        else:
            err = jnp.where(k >= 2, rs_k - phi, 0.0)
            sq, lo, hi = acc
            acc = (sq + err * err, lo + (raw < -SATURATION_TOL), hi + (raw > 1.0 + SATURATION_TOL))
            out = None
        return (pstate, cstate, u_plant, acc), out

    if plant.checkpoint_steps:  # reverse mode recomputes a sample rather than storing its substeps
        body = jax.checkpoint(body)
    n = reference_deg.shape[0]
    izero = jnp.zeros((), jnp.int32)
    acc0 = (zero, izero, izero)
    init = (pstate, controller.init(dtype), zero, acc0)
    xs = (c, r_e, noise_deg, r_score, jnp.arange(n))
    (_, _, _, acc), out = jax.lax.scan(body, init, xs)
    if full:
        phi, M, u, pw, u_plant, raw = out
        rms = safe_sqrt(jnp.mean((r_score[2:] - phi[2:]) ** 2))
        n_low = jnp.sum(raw < -SATURATION_TOL)
        n_high = jnp.sum(raw > 1.0 + SATURATION_TOL)
        return ClosedLoopTrial(phi, M, u, pw, u_plant, reference_deg, rms, n_low, n_high)
    sq, lo, hi = acc
    return ClosedLoopScore(safe_sqrt(sq / (n - 2)), lo, hi)
