"""The closed loop: controller and plant in one `lax.scan` (docs/model.md, "The closed loop").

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

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from ..io import InputError
from ..load import AnyLoad
from ..params import MuscleParams
from ..plant import AbstractPlant, ContinuousPlant
from ._checks import check_load, check_reference
from .compensator import SATURATION_TOL
from .controllers import AbstractController
from .score import delayed, safe_sqrt

__all__ = ["ClosedLoopTrial", "ClosedLoopScore", "closed_loop", "closed_loop_score", "batch_closed_loop"]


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


def _scan(
    controller: AbstractController,
    plant_params: MuscleParams,
    plant_load,
    reference_deg,
    noise_deg,
    plant: AbstractPlant,
    full: bool,
):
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


_scan_jit = eqx.filter_jit(_scan)


def _prepare_args(controller, plant_params, plant_load, reference_deg, noise_deg):
    if not isinstance(controller, AbstractController):
        raise TypeError(f"expected a controller (Compensator, PID, Combined), got {type(controller).__name__}")
    r = jnp.asarray(reference_deg)
    if r.ndim != 1:
        raise InputError(f"reference_deg must have shape (N,), got {r.shape} (batch with eqx.filter_vmap)")
    check_reference(plant_params, r)
    check_load(plant_load, "plant load")
    noise = jnp.zeros_like(r) if noise_deg is None else jnp.asarray(noise_deg, dtype=r.dtype)
    if noise.shape != r.shape:
        raise InputError(f"noise_deg must have the reference's shape {r.shape}, got {noise.shape}")
    return r, noise


def closed_loop(
    controller: AbstractController,
    plant_params: MuscleParams,
    plant_load: AnyLoad,
    reference_deg: Array,
    *,
    plant: AbstractPlant = ContinuousPlant(10),
    noise_deg: Array | None = None,
) -> ClosedLoopTrial:
    """Run one closed-loop trial.

    **Arguments:**
    - `controller`: a [`Compensator`][], [`PID`][] or [`Combined`][] (built
      from the model with [`build_controller`][]).
    - `plant_params`, `plant_load`: the plant (the same as the model, or
      perturbed); the load a `SecondOrderLoad` (any plant) or a `DiscreteLoad`
      (discrete plant only).
    - `reference_deg`: r_k, shape `(N,)`, N >= 3.
    - `plant`: `ContinuousPlant(n_sub)` (default, the physical plant) or
      `DiscretePlant()` (the paper's model).
    - `noise_deg`: shape `(N,)`, added to the angle the controller sees.

    **Returns:** a [`ClosedLoopTrial`][]. One `lax.scan` under
    `eqx.filter_jit`; vmap over controllers, plants, loads, references and
    noise with `eqx.filter_vmap`; new values never retrace.

    ```python
    ctrl = build_controller("pid", model, load, r)
    trial = closed_loop(ctrl, model, load, r)
    trial.rms_deg
    ```
    """
    r, noise = _prepare_args(controller, plant_params, plant_load, reference_deg, noise_deg)
    return _scan_jit(controller, plant_params, plant_load, r, noise, plant, True)


def closed_loop_score(
    controller: AbstractController,
    plant_params: MuscleParams,
    plant_load: AnyLoad,
    reference_deg: Array,
    *,
    plant: AbstractPlant = ContinuousPlant(10),
    noise_deg: Array | None = None,
) -> ClosedLoopScore:
    """As [`closed_loop`][] but returns only the score and saturation counts,
    accumulated in the scan's carry (no per-sample outputs): for large batches."""
    r, noise = _prepare_args(controller, plant_params, plant_load, reference_deg, noise_deg)
    return _scan_jit(controller, plant_params, plant_load, r, noise, plant, False)


@eqx.filter_jit
def _batch(controllers, plant_params, plant_loads, references, noise, plant, full):
    def one(c, p, ld, r, n):
        return _scan(c, p, ld, r, n, plant, full)

    return jax.vmap(one)(controllers, plant_params, plant_loads, references, noise)


def batch_closed_loop(
    controllers: AbstractController,
    plant_params: MuscleParams,
    plant_loads: AnyLoad,
    references_deg: Array,
    *,
    plant: AbstractPlant = ContinuousPlant(10),
    noise_deg: Array | None = None,
    score_only: bool = False,
) -> ClosedLoopTrial | ClosedLoopScore:
    """A batch of closed-loop trials in one jitted, vmapped scan.

    Every array leaf of every argument carries the batch axis in front (B):
    build batches with ``jax.tree.map(lambda *x: jnp.stack(x), *items)`` or
    a vmapped builder. `references_deg` and `noise_deg` have shape `(B, N)`.
    `score_only` returns a [`ClosedLoopScore`][] (no (B, N) outputs).
    """
    r = jnp.asarray(references_deg)
    if r.ndim != 2 or r.shape[1] < 3:
        raise InputError(f"references_deg must have shape (B, N) with N >= 3, got {r.shape}")
    noise = jnp.zeros_like(r) if noise_deg is None else jnp.asarray(noise_deg, dtype=r.dtype)
    if noise.shape != r.shape:
        raise InputError(f"noise_deg must have shape {r.shape}, got {noise.shape}")
    return _batch(controllers, plant_params, plant_loads, r, noise, plant, not score_only)
