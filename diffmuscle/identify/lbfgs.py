"""Quasi-Newton fits (optax L-BFGS with a zoom line search) in compiled
chunks of steps: fits with thr fixed, the two-line factor and output error."""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import optax.tree_utils as otu

from .. import _exported
from .._dtypes import as_array, strong
from .objective import loss
from .parameterisation import from_raw

_ANNEAL_GTOL = 1e-7
_ANNEAL_MAX_ITER = 200


@functools.lru_cache(maxsize=8)
def _lbfgs(memory_size: int = 20) -> optax.GradientTransformationExtraArgs:
    # Cached: the run's program is chosen by memory_size (static), and one optimizer per size serves
    # the states `opt.init` makes outside it and the steps inside.
    return optax.lbfgs(memory_size=memory_size, linesearch=optax.scale_by_zoom_linesearch(max_linesearch_steps=40))


def _value_fn(free, *, fixed, data, temp, load_data):
    return loss(from_raw(eqx.combine(free, fixed)), data, temp, load_data)


_STATE_STRUCTURES: dict = {}  # (memory_size, free's tree) -> the optimizer state's tree


def _state_tree(leaves, args):
    """`_start_state`'s output from its leaves: optax's L-BFGS state for
    ``free`` (``args[0]``) and ``memory_size`` (``args[5]``)."""
    free, memory_size = args[0], args[5]
    key = (memory_size, jax.tree.structure(free))
    if key not in _STATE_STRUCTURES:  # traced abstractly, once: nothing is compiled
        _STATE_STRUCTURES[key] = jax.tree.structure(jax.eval_shape(_lbfgs(memory_size).init, free))
    return jax.tree.unflatten(_STATE_STRUCTURES[key], leaves)


@_exported.program(_state_tree, brief=True)
def _start_state(free, fixed, data, load_data, temp, memory_size: int):
    """The optimizer state where a phase starts at `free`, holding the loss
    and its gradient there, as the line search leaves them after every step.

    A brief program of its own, so that `_lbfgs_run`'s loop holds the loss
    once (in the line search) instead of twice: optax's
    ``value_and_grad_from_state`` puts a second copy in the loop for its
    first step. Measured 2026-12-24 (`fit --velocity two_line` of a
    synthesised experiment): the loop compiled in 3.1-3.8 s against
    4.2-4.6 s, this in 0.4 s. One program, not two: optax's init run
    eagerly had compiled some ten small ones per first fit."""
    value, grad = jax.value_and_grad(_value_fn)(free, fixed=fixed, data=data, temp=temp, load_data=load_data)
    return strong(otu.tree_set(_lbfgs(memory_size).init(free), value=value, grad=grad))


def _carry(leaves, args):
    """`_lbfgs_run`'s output from its leaves: the loop's carry, ``(free,
    opt_state)`` of the arguments' trees and five scalars."""
    free, opt_state = args[0], args[1]
    return jax.tree.unflatten(jax.tree.structure((free, opt_state, 0, 0, 0, 0, 0)), leaves)


@_exported.program(_carry)
def _lbfgs_run(free, opt_state, fixed, data, load_data, temp, max_steps, gtol, ftol, memory_size):
    """Up to `max_steps` L-BFGS steps in one compiled `while_loop`, with
    `_lbfgs` of `memory_size` (static).

    **Returns:** ``(free, opt_state, steps, loss, grad_norm, stalled,
    evaluations)``; evaluations counts the value-and-gradient evaluations
    (one per step plus the line search's trial points).
    """
    optimizer = _lbfgs(memory_size)
    kw = dict(fixed=fixed, data=data, temp=temp, load_data=load_data)

    def step(carry):
        free, state, k, f, g, stalled, n_eval = carry
        # the loss and gradient at `free`: `_start_state`'s, then the line search's at its accepted point
        value, grad = otu.tree_get(state, "value"), otu.tree_get(state, "grad")
        updates, state = optimizer.update(grad, state, free, value=value, grad=grad, value_fn=_value_fn, **kw)
        free = optax.apply_updates(free, updates)
        f_new = otu.tree_get(state, "value")
        g_new = otu.tree_norm(otu.tree_get(state, "grad"))
        stalled = jnp.abs(value - f_new) <= ftol * jnp.abs(f_new)
        n_eval = n_eval + 1 + otu.tree_get(state, "num_linesearch_steps").astype(n_eval.dtype)
        return free, state, k + 1, f_new, g_new, stalled, n_eval

    def cond(carry):
        _, _, k, f, g, stalled, _ = carry
        return (k < max_steps) & (g > gtol) & ~stalled & ~jnp.isnan(f)

    # (inf, inf) only opens the loop: the state holds the loss at `free`.
    inf = jnp.asarray(jnp.inf, jnp.float64)
    zero = jnp.zeros((), max_steps.dtype)
    init = (free, opt_state, zero, inf, inf, jnp.asarray(False), zero)
    return jax.lax.while_loop(cond, step, init)


def _run_phase(raw, spec, data, load_data, temp, *, max_iter, gtol, ftol, chunk, memory_size, progress, phase):
    free, fixed = eqx.partition(strong(raw), spec)
    temp = as_array(temp, jnp.float64)
    state = _start_state(free, fixed, data, load_data, temp, memory_size)
    total, last_good, f, g, stalled = 0, free, math.inf, math.inf, False
    gtol_a, ftol_a = as_array(gtol, jnp.float64), as_array(ftol, jnp.float64)
    while total < max_iter:
        steps = min(chunk, max_iter - total)
        free_new, state, k, f_j, g_j, st_j, n_j = _lbfgs_run(
            free, state, fixed, data, load_data, temp, as_array(steps, jnp.int64), gtol_a, ftol_a, memory_size
        )
        free_new, state = strong(free_new), strong(state)
        total += int(k)
        progress.evaluations += int(n_j)
        f, g, stalled = float(f_j), float(g_j), bool(st_j)
        finite = math.isfinite(f) and all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree.leaves(free_new))
        if not finite:
            return eqx.combine(last_good, fixed), total, f, g, "diverged"
        free = last_good = free_new
        progress(phase, total, f, g)
        if g <= gtol:
            return eqx.combine(free, fixed), total, f, g, "gtol"
        if stalled or int(k) < steps:
            return eqx.combine(free, fixed), total, f, g, "stalled"
    return eqx.combine(free, fixed), total, f, g, "max_iter"


def fit_start(raw0, spec, data, load_data, *, anneal, opts, progress):
    """One start: the anneal (two_line's smoothed max), then the exact model."""
    raw, iters = raw0, 0
    # the anneal phases only bring the fit near the optimum: a loose tolerance there
    loose = dict(opts, gtol=max(opts["gtol"], _ANNEAL_GTOL), max_iter=min(opts["max_iter"], _ANNEAL_MAX_ITER))
    for temp in anneal:
        raw, k, f, g, how = _run_phase(raw, spec, data, load_data, temp, progress=progress, phase=f"anneal T={temp:.3g}", **loose)
        iters += k
        if how == "diverged":
            return raw, iters, f, g, how
    raw, k, f, g, how = _run_phase(raw, spec, data, load_data, 0.0, progress=progress, phase="exact", **opts)
    return raw, iters + k, f, g, how
