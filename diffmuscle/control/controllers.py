"""The three controllers as eqx Modules (docs/model.md, "The PID (14), (15) and the combined controller").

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

__all__ = ["AbstractController", "AbstractFeedback", "Compensator", "PID", "Combined", "Scheduled", "scheduled"]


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


def _feedback_init(dtype):
    """The feedback law's carry at the start: ``w_{-1} = e_{-1} = e_{-2} = 0``."""
    z = jnp.zeros((), dtype)
    return (z, z, z)


def _feedback_step(gains: PIDGains, carry, c_k, r_e_k, phi_k):
    """The feedback law's sample: ``(carry, u_k, raw_k)`` (module docstring)."""
    w1, e1, e2 = carry
    e = r_e_k - phi_k
    raw = c_k + w1 + gains.K * (e - gains.c1 * e1 + gains.c2 * e2)
    u = jnp.clip(raw, 0.0, 1.0)
    return (u - c_k, e, e1), u, raw


class AbstractFeedback(AbstractController):
    """The feedback law both PID controllers share (module docstring):
    carry ``(w_{k-1}, e_{k-1}, e_{k-2})``, zero at the start. Concrete
    subclasses have a field `gains` ([`PIDGains`][]) and their `schedule`
    (the field is not declared here: a field of the base would come first
    in the subclasses' constructors)."""

    def init(self, dtype):
        return _feedback_init(dtype)

    def step(self, carry, c_k, r_e_k, phi_k):
        return _feedback_step(self.gains, carry, c_k, r_e_k, phi_k)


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


class Scheduled(AbstractController):
    """Any of the three controllers in one common form, so that a batch may
    mix them in one compiled closed loop: the sequences of its `schedule`
    stored, and the feedback law switched by a flag (off: the compensator's
    ``u_k = clip(c_k, 0, 1)``). It gives the same numbers as the controller
    it was made from ([`scheduled`][]).

    **Fields:** `c` (feedforward, `(N,)`), `r_e` (error reference, `(N,)`),
    `gains` ([`PIDGains`][]), `feedback` (bool scalar), `model_recruitment`.
    """

    c: Array = eqx.field(converter=jnp.asarray)
    r_e: Array = eqx.field(converter=jnp.asarray)
    gains: PIDGains
    feedback: Array = eqx.field(converter=jnp.asarray)
    model_recruitment: Recruitment

    def schedule(self, reference_deg):
        _check_length(self.c, reference_deg)
        return self.c, self.r_e

    def init(self, dtype):
        return _feedback_init(dtype)

    def step(self, carry, c_k, r_e_k, phi_k):
        carry, u, raw = _feedback_step(self.gains, carry, c_k, r_e_k, phi_k)
        # a selection, not a product with the flag: a diverged angle (NaN) leaves the compensator's u alone
        return carry, jnp.where(self.feedback, u, jnp.clip(c_k, 0.0, 1.0)), jnp.where(self.feedback, raw, c_k)


def scheduled(controller: AbstractController, reference_deg: Array) -> Scheduled:
    """`controller` (a [`Compensator`][], [`PID`][] or [`Combined`][]) for the
    reference `reference_deg` (`(N,)`) as a [`Scheduled`][] controller.

    ```python
    mixed = jax.tree.map(lambda *x: jnp.stack(x), scheduled(comp, r), scheduled(pid, r))
    batch_closed_loop(mixed, plants, loads, jnp.stack([r, r]))
    ```
    """
    c, r_e = controller.schedule(reference_deg)
    if isinstance(controller, AbstractFeedback):
        return Scheduled(c, r_e, controller.gains, jnp.asarray(True), controller.model_recruitment)
    zero = jnp.zeros((), c.dtype)
    return Scheduled(c, r_e, PIDGains(zero, zero, zero), jnp.asarray(False), controller.model_recruitment)
