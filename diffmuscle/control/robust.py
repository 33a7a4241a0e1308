"""Robust tuning (beyond the paper): gradient descent through the
differentiable closed loop on the PID gains.

The paper's rule sets, per load, the zeros at the model's two slowest poles
and K from a 5 deg step on the model itself. A wrong model (a continuous
plant, parameter errors) makes that rule optimistic. Here three shared
numbers correct the rule for every load:
``K = K_paper*exp(log_K_scale)``, ``z_i = sigmoid(logit(z_i,paper) + dz_i)``
(zeros stay in (0, 1)), chosen with optax to minimise the mean rms over a
batch of plants (loads and parameter errors) and checked on held-out ones.
A correction learned on one distribution applies to any new load.
"""

from __future__ import annotations

import sys
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import optax
from jax import Array

from .._dtypes import strong
from ..errors import InputError
from ..load import SecondOrderLoad
from ..params import MuscleParams
from ..plant import AbstractPlant, ContinuousPlant
from ..variants import lognormal_errors, perturb_plant
from .build import build_controller
from .loop import scan_closed_loop
from .reference import paper_reference

__all__ = [
    "GainCorrection",
    "Problems",
    "RobustResult",
    "sample_problems",
    "paper_controllers",
    "apply_correction",
    "mean_rms",
    "robust_tune",
]


class GainCorrection(eqx.Module):
    """Three shared corrections of the paper's PID rule (see module docstring)."""

    log_K_scale: Array = eqx.field(converter=jnp.asarray, default=0.0)
    dz1: Array = eqx.field(converter=jnp.asarray, default=0.0)
    dz2: Array = eqx.field(converter=jnp.asarray, default=0.0)


class Problems(NamedTuple):
    """A batch of B closed-loop problems (every leaf has the batch axis in front):
    the loads the models know, the plants' parameters and loads, the references (B, N)."""

    model_loads: SecondOrderLoad
    plant_params: MuscleParams
    plant_loads: SecondOrderLoad
    references_deg: Array


class RobustResult(NamedTuple):
    correction: GainCorrection
    loss_history: Array  # mean rms (deg) before each step, (steps,)


# the parameters the robust tuning's plants get wrong, and the bounds that keep them valid
PLANT_ERRORS = ("a", "f_angle_scale", "h1", "M_p0_Nm", "C_p_deg_per_Nm")
PLANT_BOUNDS = {"a": (0.01, 0.9), "h1": (0.05, 0.95)}


def sample_problems(
    key,
    model_params: MuscleParams,
    n: int,
    *,
    rel_error=0.1,
    C_range=(100.0, 400.0),
    f_n_range=(1.0, 4.0),
    phi_nom_range=(100.0, 110.0),
    N: int = 150,
) -> Problems:
    """Draw `n` problems: Table I-A-like loads (C log-uniform in `C_range`,
    zeta 1 or 2, f_n log-uniform in `f_n_range`, phi_nom uniform), known to the
    model; plants = the model with `rel_error` log-normal errors on
    ``PLANT_ERRORS`` (a and h1 clipped to ``PLANT_BOUNDS``);
    the paper-like reference from each plant's rest angle (continuous plant's)."""
    kC, kz, kf, kp, ke = jax.random.split(key, 5)
    logu = lambda k, lo, hi: jnp.exp(jax.random.uniform(k, (n,), minval=jnp.log(lo), maxval=jnp.log(hi)))  # noqa: E731
    C = logu(kC, *C_range)
    zeta = jnp.where(jax.random.bernoulli(kz, 0.5, (n,)), 2.0, 1.0)
    f_n = logu(kf, *f_n_range)
    phi_nom = jax.random.uniform(kp, (n,), minval=phi_nom_range[0], maxval=phi_nom_range[1])
    loads = jax.vmap(SecondOrderLoad.from_natural)(C, zeta, f_n, phi_nom)
    plants = jax.vmap(lambda k: perturb_plant(model_params, lognormal_errors(k, rel_error, PLANT_ERRORS), bounds=PLANT_BOUNDS))(
        jax.random.split(ke, n)
    )
    rest = jax.vmap(lambda p, ld: ld.rest_angle_deg(p.passive.M_p0_Nm, p.passive.C_p_deg_per_Nm))(plants, loads)
    refs = jax.vmap(lambda r: paper_reference(r, model_params.T_sp_s, N))(rest)
    return Problems(loads, plants, loads, refs)


@eqx.filter_jit
def paper_controllers(kind: str, model_params: MuscleParams, model_loads: SecondOrderLoad, references_deg: Array):
    """The paper's controllers for a batch of loads and references (vmapped
    [`build_controller`][]: zeros at the slowest poles, K by the step rule)."""
    if kind not in ("pid", "combined"):
        raise InputError(f"robust tuning applies to pid or combined controllers, got {kind!r}")
    return jax.vmap(lambda ld, r: build_controller(kind, model_params, ld, r))(model_loads, references_deg)


def _logit(z):
    z = jnp.clip(z, 1e-6, 1 - 1e-6)
    return jnp.log(z) - jnp.log1p(-z)


def apply_correction(correction: GainCorrection, controller):
    """The controller (or batch) with corrected gains."""
    g = controller.gains
    new = type(g)(
        jax.lax.stop_gradient(g.K) * jnp.exp(correction.log_K_scale),
        jax.nn.sigmoid(_logit(jax.lax.stop_gradient(g.z1)) + correction.dz1),
        jax.nn.sigmoid(_logit(jax.lax.stop_gradient(g.z2)) + correction.dz2),
    )
    return eqx.tree_at(lambda c: c.gains, controller, new)


def _mean_rms(correction, controllers, problems: Problems, plant):
    ctrls = apply_correction(correction, controllers)

    def one(c, p, ld, r):
        return scan_closed_loop(c, p, ld, r, jnp.zeros_like(r), plant, False).rms_deg

    return jnp.mean(jax.vmap(one)(ctrls, problems.plant_params, problems.plant_loads, problems.references_deg))


@eqx.filter_jit
def mean_rms(correction: GainCorrection, controllers, problems: Problems, plant: AbstractPlant = ContinuousPlant(10)) -> Array:
    """Mean rms (deg) of the corrected controllers over the problems."""
    return _mean_rms(correction, controllers, problems, plant)


# One optimiser for every call: its learning rate is a hyperparameter in the
# optimiser's state (an array), so a new rate does not recompile `_step`.
_OPTIM = optax.inject_hyperparams(optax.adam)(learning_rate=0.05)


@eqx.filter_jit
def _step(correction, opt_state, controllers, problems, plant):
    loss, grad = eqx.filter_value_and_grad(_mean_rms)(correction, controllers, problems, plant)
    updates, opt_state = _OPTIM.update(grad, opt_state, correction)
    return eqx.apply_updates(correction, updates), opt_state, loss


def robust_tune(
    kind: str,
    model_params: MuscleParams,
    problems: Problems,
    *,
    plant: AbstractPlant = ContinuousPlant(10),
    steps: int = 100,
    learning_rate: float = 0.05,
    init: GainCorrection | None = None,
    progress: bool = False,
) -> tuple[RobustResult, object]:
    """Fit a [`GainCorrection`][] by Adam through the closed loop.

    **Arguments:** `kind` (``"pid"`` or ``"combined"``), the model, a batch of
    [`Problems`][] (training set), the plant, the number of Adam `steps` and
    its `learning_rate`; `progress` prints the loss to stderr every 10 steps.

    **Returns:** ``(RobustResult, controllers)``: the correction with the loss
    history, and the paper's controllers of the training set.

    ```python
    train = sample_problems(jax.random.key(0), model, 64)
    result, _ = robust_tune("pid", model, train, steps=60)
    test = sample_problems(jax.random.key(1), model, 128)
    ctrls = paper_controllers("pid", model, test.model_loads, test.references_deg)
    mean_rms(GainCorrection(), ctrls, test), mean_rms(result.correction, ctrls, test)
    ```
    """
    controllers = paper_controllers(kind, model_params, problems.model_loads, problems.references_deg)
    dtype = jnp.result_type(problems.references_deg)
    correction = jax.tree.map(lambda x: jnp.asarray(x, dtype), GainCorrection() if init is None else init)
    opt_state = _OPTIM.init(eqx.filter(correction, eqx.is_inexact_array))
    opt_state.hyperparams["learning_rate"] = jnp.asarray(learning_rate, dtype)
    opt_state = strong(opt_state)
    history = []
    for i in range(steps):
        correction, opt_state, loss = _step(correction, opt_state, controllers, problems, plant)
        history.append(loss)
        if progress and (i % 10 == 0 or i == steps - 1):
            print(f"robust {kind}: step {i}: mean rms {float(loss):.4f} deg", file=sys.stderr)
    return RobustResult(correction, jnp.stack(history)), controllers
