"""The three controllers as eqx Modules (docs/model.md, "The PID (14), (15) and the combined controller").

A controller is built ONCE per model (see [`build_controller`][]) and holds
only arrays, so a batch of controllers is a pytree with a batch axis that
`eqx.filter_vmap` maps over. Each has

- `schedule(reference_deg) -> (c, r_e)`: per-sample sequences computed
  before the loop: the feedforward ``c_k`` (clipped compensator output, or 0)
  and the reference the error is taken against (``r_k`` or ``r_{k-2}``);
- `init(dtype) -> carry` and `step(carry, c_k, r_e_k, phi_k) -> (carry, u_k,
  raw_k)`: one sample inside the closed loop's scan; ``raw_k`` is the
  unclipped command (for the saturation counts).

All three are one law, ``u_k = clip(c_k + w_{k-1} + K*(e_k - (z1+z2)*e_{k-1}
+ z1*z2*e_{k-2}), 0, 1)``, ``w_k = u_k - c_k``: PID alone has c = 0 (so w = u),
the compensator alone has no feedback.
"""

from __future__ import annotations

import abc
from typing import Literal

import equinox as eqx
import jax.numpy as jnp
from jax import Array

from ..io import InputError
from ..load import AnyLoad
from ..params import MuscleParams, Recruitment
from .compensator import compensate
from .pid import PIDGains, pid_zeros
from .score import delayed

__all__ = ["AbstractController", "Compensator", "PID", "Combined", "build_controller", "ControllerKind"]

ControllerKind = Literal["compensator", "pid", "combined"]
KINDS = ("compensator", "pid", "combined")


class AbstractController(eqx.Module):
    """Interface of a controller; see the module docstring. Every concrete
    controller has a field `model_recruitment` (the model's curve, for
    ``pw_k = R_model^{-1}(u_k)``)."""

    @abc.abstractmethod
    def schedule(self, reference_deg: Array) -> tuple[Array, Array]:
        raise NotImplementedError

    @abc.abstractmethod
    def init(self, dtype) -> tuple[Array, ...]:
        raise NotImplementedError

    @abc.abstractmethod
    def step(self, carry, c_k: Array, r_e_k: Array, phi_k: Array):
        raise NotImplementedError


def _check_length(u_ff: Array, reference_deg: Array) -> None:
    if u_ff.shape[-1] != reference_deg.shape[-1]:
        raise InputError(
            f"the compensator was built for a reference of {u_ff.shape[-1]} samples, "
            f"the closed loop got {reference_deg.shape[-1]}"
        )


class Compensator(AbstractController):
    """The open-loop compensator: ``u_k = clip(u_ff_k, 0, 1)``.

    **Fields:** `u_ff`, the compensator's u (clipped or not; saturation is
    counted on it), shape `(N,)`; `model_recruitment`, the model's curve.
    """

    u_ff: Array = eqx.field(converter=jnp.asarray)
    model_recruitment: Recruitment

    def schedule(self, reference_deg):
        _check_length(self.u_ff, reference_deg)
        return self.u_ff, reference_deg

    def init(self, dtype):
        return ()

    def step(self, carry, c_k, r_e_k, phi_k):
        return carry, jnp.clip(c_k, 0.0, 1.0), c_k


def _feedback(gains: PIDGains, c_k, carry, r_e_k, phi_k):
    w1, e1, e2 = carry
    e = r_e_k - phi_k
    raw = c_k + w1 + gains.K * (e - gains.c1 * e1 + gains.c2 * e2)
    u = jnp.clip(raw, 0.0, 1.0)
    return (u - c_k, e, e1), u, raw


class PID(AbstractController):
    """The PID (14) alone: ``e_k = r_k - phi_k``, ``u_{-1} = e_{-1} = e_{-2} = 0``.

    **Fields:** `gains` ([`PIDGains`][]), `model_recruitment`.
    """

    gains: PIDGains
    model_recruitment: Recruitment

    def schedule(self, reference_deg):
        return jnp.zeros_like(reference_deg), reference_deg

    def init(self, dtype):
        z = jnp.zeros((), dtype)
        return (z, z, z)

    def step(self, carry, c_k, r_e_k, phi_k):
        return _feedback(self.gains, c_k, carry, r_e_k, phi_k)


class Combined(AbstractController):
    """Compensator (preview 0) plus PID on the delayed reference (Fig. 5):
    ``u_k = clip(c_k + w_{k-1} + K*(...), 0, 1)``, ``w_k = u_k - c_k``,
    ``e_k = r_{k-2} - phi_k``.

    **Fields:** `u_ff` (compensator u, preview 0, shape `(N,)`), `gains`,
    `model_recruitment`.
    """

    u_ff: Array = eqx.field(converter=jnp.asarray)
    gains: PIDGains
    model_recruitment: Recruitment

    def schedule(self, reference_deg):
        _check_length(self.u_ff, reference_deg)
        return jnp.clip(self.u_ff, 0.0, 1.0), delayed(reference_deg, 2)

    def init(self, dtype):
        z = jnp.zeros((), dtype)
        return (z, z, z)

    def step(self, carry, c_k, r_e_k, phi_k):
        return _feedback(self.gains, c_k, carry, r_e_k, phi_k)


def build_controller(
    kind: ControllerKind,
    model_params: MuscleParams,
    model_load: AnyLoad,
    reference_deg: Array,
    *,
    K=None,
    overshoot=None,
    preview: int = 0,
    zeros=None,
) -> AbstractController:
    """Build a controller from a model (the paper's design rules).

    **Arguments:**
    - `kind`: ``"compensator"``, ``"pid"`` or ``"combined"``.
    - `model_params`, `model_load`: the model the controller is designed on
      (the load as a `SecondOrderLoad` or `DiscreteLoad`).
    - `reference_deg`: shape `(N,)`; the compensator inverts the model along it.
    - `K`: the PID gain (u per deg); None: [`tune_K`][] on the model's 5 deg
      step test, for `overshoot` (default 0.20 for `pid`; `combined` uses the
      PID-alone gain for 0.10, docs/model.md).
    - `preview`: the compensator's preview (0, the paper's; or 2), `compensator` only.
    - `zeros`: ``(z1, z2)`` to use instead of [`pid_zeros`][].

    **Returns:** a [`Compensator`][], [`PID`][] or [`Combined`][].

    ```python
    ctrl = build_controller("combined", model, load, paper_reference(rest))
    out = closed_loop(ctrl, plant_params, load, paper_reference(rest))
    ```
    """
    from .tuning import tune_K

    if kind not in KINDS:
        raise InputError(f"controller kind must be one of {', '.join(KINDS)}, got {kind!r}")
    rc = model_params.recruitment
    if kind == "compensator":
        if K is not None:
            raise InputError("K applies to the pid and combined controllers, not the compensator")
        return Compensator(compensate(model_params, model_load, reference_deg, preview).u_raw, rc)
    if preview != 0:
        raise InputError(f"the {kind} controller uses the compensator with preview 0 (docs/model.md); got preview={preview}")
    z1, z2 = pid_zeros(model_params, model_load) if zeros is None else zeros
    if K is None:
        target = overshoot if overshoot is not None else (0.20 if kind == "pid" else 0.10)
        K = tune_K(model_params, model_load, target, zeros=(z1, z2))
    gains = PIDGains(K, z1, z2)
    if kind == "pid":
        return PID(gains, rc)
    return Combined(compensate(model_params, model_load, reference_deg, 0).u_raw, gains, rc)
