"""The closed loop's public entry points: one trial, its score, a batch;
checked arguments, one jitted scan ([`scan_closed_loop`][])."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from ..errors import InputError
from ..load import AnyLoad
from ..params import MuscleParams
from ..plant import AbstractPlant, ContinuousPlant
from ._checks import check_load, check_reference
from .controllers import AbstractController
from .loop import ClosedLoopScore, ClosedLoopTrial, scan_closed_loop

__all__ = ["ClosedLoopTrial", "ClosedLoopScore", "closed_loop", "closed_loop_score", "batch_closed_loop"]


_scan_jit = eqx.filter_jit(scan_closed_loop)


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
    score_only: bool = False,
) -> ClosedLoopTrial | ClosedLoopScore:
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
    - `score_only`: return only the score and saturation counts, a
      [`ClosedLoopScore`][], accumulated in the scan's carry (nothing
      stacked over time).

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
    return _scan_jit(controller, plant_params, plant_load, r, noise, plant, not score_only)


def closed_loop_score(controller, plant_params, plant_load, reference_deg, **kwargs) -> ClosedLoopScore:
    """[`closed_loop`][] with ``score_only=True``: for large batches."""
    return closed_loop(controller, plant_params, plant_load, reference_deg, score_only=True, **kwargs)


@eqx.filter_jit
def _batch(controllers, plant_params, plant_loads, references, noise, plant, full):
    def one(c, p, ld, r, n):
        return scan_closed_loop(c, p, ld, r, n, plant, full)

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
