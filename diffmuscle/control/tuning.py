"""The paper's K-tuning rule (docs/model.md, "The PID (14), (15) and the combined controller"): the PID's gain is the
one for which a 5 deg step, with controller and plant both the discrete
model and the trial's load, overshoots by a chosen fraction.

`tune` is one jitted function (a log-spaced grid, then bisection between the
first two grid points that bracket the target, `_crossing`), so a batch of
models and loads is tuned with `eqx.filter_vmap` in one call.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from ..errors import TuningWarning
from ..load import AnyLoad, discretise
from ..params import MuscleParams
from ..plant import DiscretePlant
from ._checks import check_load, is_concrete
from .controllers import PID
from .loop import scan_closed_loop
from .pid import PIDGains, pid_zeros
from .reference import step_reference
from .score import RUNAWAY_RMS_DEG

__all__ = ["TuneResult", "step_overshoot", "step_response", "tune", "tune_K", "TuningWarning"]

STEP_DEG = 5.0
STEP_K0 = 10
STEP_N = 100


class TuneResult(NamedTuple):
    """`K` (u per deg), the `overshoot` it gives, and `reached` (bool): whether
    the grid bracketed the target and the overshoot at K lies within
    `JUMP_TOL` of it (where it jumps across the target, it may not).
    `diverged`: the step test ran away at the K returned (the grid's
    smallest K already did), so no K was tuned."""

    K: Array
    overshoot: Array
    reached: Array

    @property
    def diverged(self) -> Array:
        """Whether the step test at `K` ran away (its peak not finite, or more
        than a full turn, `RUNAWAY_RMS_DEG`, beyond its target: the rule
        `score.ran_away` applies to an rms): the loop was not tuned, and `K`
        is only the grid's smallest."""
        return _ran_away(self.overshoot)


def step_response(
    model_params: MuscleParams, model_load: AnyLoad, K, zeros=None, *, step_deg=STEP_DEG, k0: int = STEP_K0, N: int = STEP_N
):
    """The K-tuning step test's angle, shape `(N,)`, and its rest angle (deg).

    PID alone with gains ``(K, zeros)`` (default [`pid_zeros`][]); controller
    and plant are the model, the load discretised by its transform, discrete plant.
    """
    dl = discretise(model_load, model_params.T_sp_s)
    z1, z2 = pid_zeros(model_params, dl) if zeros is None else zeros
    rest = dl.rest_angle_deg(model_params.passive.M_p0_Nm, model_params.passive.C_p_deg_per_Nm)
    r = step_reference(rest, step_deg, k0, N)
    ctrl = PID(PIDGains(K, z1, z2), model_params.recruitment)
    out = scan_closed_loop(ctrl, model_params, dl, r, jnp.zeros_like(r), DiscretePlant(), True)
    return out.angle_deg, rest


def step_overshoot(
    model_params: MuscleParams, model_load: AnyLoad, K, zeros=None, *, step_deg=STEP_DEG, k0: int = STEP_K0, N: int = STEP_N
) -> Array:
    """Overshoot of the step test: ``(max_{k>=k0} phi_k - (rest + step))/step`` (fraction)."""
    phi, rest = step_response(model_params, model_load, K, zeros, step_deg=step_deg, k0=k0, N=N)
    return (jnp.max(phi[k0:]) - (rest + step_deg)) / step_deg


def _held(overshoot):
    """Whether a step test's overshoot (a fraction of `STEP_DEG`; an array or
    a host float) stays within a full turn of its target; NaN compares False."""
    return abs(overshoot) * STEP_DEG <= RUNAWAY_RMS_DEG


def _ran_away(overshoot):
    """`TuneResult.diverged` of a step test's overshoot (an array)."""
    return ~_held(overshoot)


# How far (a fraction of the step) the overshoot at the tuned K may lie from the target for the
# target to count as reached, where the overshoot jumps across it.
JUMP_TOL = 0.05
# The bisection ends within ~1e-9 of a continuous crossing; more than this above the target just
# past it, and the overshoot jumped across the target (or the loop ran away) between two gains a
# bisection step apart (the dynamic factor's branches make it discontinuous in K).
_CONTINUOUS_TOL = 1e-6


def _crossing(os_at, log_K_min, log_K_max, target, n_grid: int, n_bisect: int) -> tuple[Array, Array, Array]:
    """The smallest log K where ``os_at(log K) >= target`` (NaN counts as
    above: a runaway), by a log-spaced grid of `n_grid` points over
    ``[log_K_min, log_K_max]``, then `n_bisect` bisection steps between the
    first two that bracket it.

    Where the overshoot jumps across the target there (it lies more than
    `_CONTINUOUS_TOL` above it just past the crossing, or the loop runs
    away), the side of the jump whose overshoot is nearer the target is
    returned, never a runaway: on random truths the upper side of a jump
    from 0.17 to 0.27 was returned before. ``reached``: the grid bracketed
    the target and the overshoot returned is within `JUMP_TOL` of it.
    **Returns:** ``(log K, overshoot, reached)``."""
    grid = jnp.linspace(log_K_min, log_K_max, n_grid)
    os_grid = jax.vmap(os_at)(grid)
    # nan: the loop ran away, which counts as too much overshoot
    hit = (os_grid >= target) | jnp.isnan(os_grid)
    reached = jnp.any(hit)
    idx = jnp.argmax(hit)
    lo = grid[jnp.maximum(idx - 1, 0)]
    hi = grid[idx]

    def bisect(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        os_mid = os_at(mid)
        over = (os_mid >= target) | jnp.isnan(os_mid)
        return jnp.where(over, lo, mid), jnp.where(over, mid, hi)

    lo, hi = jax.lax.fori_loop(0, n_bisect, bisect, (lo, hi))
    os_lo, os_hi = os_at(lo), os_at(hi)  # os_lo < target by the bisection's invariant
    jump = ~(os_hi - target <= _CONTINUOUS_TOL)  # NaN: ran away
    take_lo = jump & (_ran_away(os_hi) | (target - os_lo < os_hi - target))
    interior = reached & (idx > 0)
    logK = jnp.where(interior, jnp.where(take_lo, lo, hi), jnp.where(reached, grid[0], grid[-1]))
    # at the grid's ends the overshoot is the grid's own
    os = jnp.where(interior, jnp.where(take_lo, os_lo, os_hi), jnp.where(reached, os_grid[0], os_grid[-1]))
    return logK, os, interior & (jnp.abs(os - target) <= JUMP_TOL)


@eqx.filter_jit
def _tune(model_params, model_load, target, zeros, K_min, K_max, n_grid: int, n_bisect: int):
    def os_at(logK):
        return step_overshoot(model_params, model_load, jnp.exp(logK), zeros)

    logK, os, reached = _crossing(os_at, jnp.log(K_min), jnp.log(K_max), target, n_grid, n_bisect)
    return TuneResult(jnp.exp(logK), os, reached)


def tune(
    model_params: MuscleParams,
    model_load: AnyLoad,
    overshoot=0.20,
    *,
    zeros=None,
    K_min=1e-4,
    K_max=1e2,
    n_grid: int = 25,
    n_bisect: int = 30,
) -> TuneResult:
    """Find the PID gain K whose 5 deg step test overshoots by `overshoot`.

    **Arguments:**
    - `model_params`, `model_load`: the model (controller and plant).
    - `overshoot`: target fraction (0.20: the paper's 15-25 %; the combined
      controller uses 0.10).
    - `zeros`: ``(z1, z2)``; default [`pid_zeros`][].
    - `K_min`, `K_max`, `n_grid`: the log-spaced search grid (u per deg);
      `n_bisect`: bisection steps in log K after the first bracketing pair.

    **Returns:** a [`TuneResult`][]: the smallest K on the grid's first
    crossing, the overshoot there (within ~(K_max/K_min)^(1/n_grid/2^n_bisect)
    of the target) and whether the target was bracketed. Where the overshoot
    jumps across the target at that crossing, the side of the jump nearer
    the target, never a runaway, and reached only if within `JUMP_TOL` of
    it (`_crossing`). Warns
    (`TuningWarning`) on concrete values when it was not, saying so where
    the step test diverged already at `K_min` (`TuneResult.diverged`), and
    whether it diverges with no feedback (K = 0) too: then the model is
    unstable on the load by itself (e.g. a passive spring 1/C_p far stiffer
    than the load's 1/C, which the explicit discrete model (8) at T_sp
    cannot hold), and no K can help.
    """
    if is_concrete(model_load):
        check_load(model_load, "model load")
    dl = discretise(model_load, model_params.T_sp_s)
    z = pid_zeros(model_params, dl) if zeros is None else tuple(jnp.asarray(x) for x in zeros)
    out = _tune(model_params, dl, jnp.asarray(overshoot), z, jnp.asarray(K_min), jnp.asarray(K_max), n_grid, n_bisect)
    if is_concrete(out) and not bool(out.reached):
        open_loop, jump = None, None
        if bool(out.diverged):  # diverged at K_min: does the model run away uncontrolled too?
            open_loop = bool(_ran_away(step_overshoot(model_params, dl, jnp.zeros_like(out.K), z)))
        elif float(K_min) * (1.0 + 1e-6) < float(out.K) < float(K_max) * (1.0 - 1e-6):
            # inside the range yet not reached: the overshoot jumped across the target at K
            jump = tuple(float(step_overshoot(model_params, dl, out.K * f, z)) for f in (1.0 - 1e-6, 1.0 + 1e-6))
        message = _unbracketed(
            float(out.overshoot), float(overshoot), float(K_min), float(K_max), float(out.K), open_loop, bool(out.diverged), jump
        )
        warnings.warn(message, TuningWarning, stacklevel=2)
    return out


def _unbracketed(
    os: float,
    target: float,
    K_min: float,
    K_max: float,
    K: float,
    open_loop: bool | None = None,
    diverged: bool = False,
    jump: tuple[float, float] | None = None,
) -> str:
    """What `tune`'s warning says where no K within `JUMP_TOL` of the target
    was found (overshoots as fractions of the step); `diverged`: the step
    test ran away at `K` (`TuneResult.diverged`), `open_loop`: with K = 0
    too; `jump`: where the overshoot jumped across the target at `K`
    (`_crossing`), the overshoots just below and just above it (NaN: ran
    away)."""
    test = f"the {STEP_DEG:g} deg step test"
    if jump is not None:
        below, above = jump
        return (
            f"K tuning: {test}'s overshoot jumps across the target {target:.3g} at K = {K:.4g}, from {below:.3g} to "
            + (f"{above:.3g}" if _held(above) else "a runaway")
            + f", so no K gives it; K = {K:.4g}, the side nearer the target (overshoot {os:.3g})"
        )
    # unbracketed: either the grid's first K already reaches the target (or runs away), or its last does not
    if diverged:  # a runaway is no overshoot to report: nothing was tuned
        why = (
            "it diverges with no feedback (K = 0) too: the discrete model is unstable on this load by itself (a "
            "passive or muscle stiffness far above the load's 1/C, or torques in other units than the load's C?)"
            if open_loop
            else "it does not with no feedback (K = 0): the loop gain K*f_angle*C is too large already (a muscle this "
            "strong on this load needs a smaller K): lower K_min"
        )
        return (
            f"K tuning: {test} diverges (its peak not finite or beyond a full turn) already at the smallest K, "
            f"{K_min:g}: K was not tuned; {why}"
        )
    if os >= target:
        return f"K tuning: {test} overshoots by {os:.3g} (target {target:.3g}) already at the smallest K, {K_min:g}; K = {K:.4g}"
    if os < 0.0:
        return (
            f"K tuning: {test} never reaches its target for any K up to {K_max:g} (the peak stays {-os:.0%} of the step short): "
            f"the muscle may not move this load that far, or K_max is too small; K = {K:.4g}"
        )
    return (
        f"K tuning: {test} overshoots by at most {os:.3g}, below the target {target:.3g}, "
        f"for every K up to {K_max:g}; K = {K:.4g}"
    )


def tune_K(model_params: MuscleParams, model_load: AnyLoad, overshoot=0.20, **kwargs) -> Array:
    """The gain K of [`tune`][] (u per deg).

    ```python
    K = tune_K(params, SecondOrderLoad.from_natural(200.0, 2.0, 3.0, 85.0))
    ```
    """
    return tune(model_params, model_load, overshoot, **kwargs).K
