"""The three controllers as eqx Modules (MODEL.md, "Conventions").

A controller is built ONCE per model (see `control.build_controller`) and holds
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

import equinox as eqx
import jax.numpy as jnp
from jax import Array

from ..errors import InputError
from ..params import Recruitment
from .pid import PIDGains
from .score import delayed

__all__ = ["AbstractController", "AbstractFeedback", "Compensator", "PID", "Combined"]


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


class AbstractFeedback(AbstractController):
    """The feedback law both PID controllers share (module docstring):
    carry ``(w_{k-1}, e_{k-1}, e_{k-2})``, zero at the start. Concrete
    subclasses have a field `gains` ([`PIDGains`][]) and their `schedule`
    (the field is not declared here: a field of the base would come first
    in the subclasses' constructors)."""

    def init(self, dtype):
        z = jnp.zeros((), dtype)
        return (z, z, z)

    def step(self, carry, c_k, r_e_k, phi_k):
        w1, e1, e2 = carry
        g = self.gains
        e = r_e_k - phi_k
        raw = c_k + w1 + g.K * (e - g.c1 * e1 + g.c2 * e2)
        u = jnp.clip(raw, 0.0, 1.0)
        return (u - c_k, e, e1), u, raw


class PID(AbstractFeedback):
    """The PID (14) alone: ``e_k = r_k - phi_k``, ``u_{-1} = e_{-1} = e_{-2} = 0``.

    **Fields:** `gains` ([`PIDGains`][]), `model_recruitment`.
    """

    gains: PIDGains
    model_recruitment: Recruitment

    def schedule(self, reference_deg):
        return jnp.zeros_like(reference_deg), reference_deg


class Combined(AbstractFeedback):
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
