"""The open-loop nonlinear compensator, eqs. (9)-(13) (docs/model.md, "The compensator (9)-(13)").

It inverts the discrete model along the reference: the torque the load needs
to follow r, minus the passive torque, divided by ``f_angle(r)*fv(vr)``, gives
the activation; inverting the activation filter (2) gives u. With ``preview =
2`` the model's angle equals r_k; with ``preview = 0`` (the paper's trials) the
reference is delayed by two samples first and the model's angle is r_{k-2}.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..errors import InputError
from ..load import AnyLoad, DiscreteLoad, discretise
from ..params import MuscleParams
from ._checks import check_load, check_reference, is_concrete
from .score import delayed

__all__ = ["CompensatorOutput", "compensate", "compensator_activation", "SATURATION_TOL"]

# u is "saturated" when the unclipped value is outside [0, 1] by more than this:
# at rest the inversion returns u = 0 up to rounding (~1e-16), which is not saturation.
SATURATION_TOL = 1e-9


class CompensatorOutput(NamedTuple):
    """What [`compensate`][] returns (arrays of one reference; batch with vmap).

    - `u`: ``clip(u_k, 0, 1)``, shape `(N,)`.
    - `pulse_width_us`: ``R_c^{-1}(u_k)`` with the model's recruitment, shape `(N,)`.
    - `n_saturated_low`, `n_saturated_high`: samples whose unclipped u_k was
      below 0 / above 1 (by more than `SATURATION_TOL`), int scalars.
    - `ok`: bool scalar, ``f_angle(r)*fv(vr) > 0`` at every sample used.
    - `u_raw`: the unclipped u_k, shape `(N,)` (nan where not `ok`).
    """

    u: Array
    pulse_width_us: Array
    n_saturated_low: Array
    n_saturated_high: Array
    ok: Array
    u_raw: Array


def compensator_activation(params: MuscleParams, load: DiscreteLoad, reference_deg: Array) -> tuple[Array, Array]:
    """The activation ``A_i`` that makes the discrete model follow r (preview 2).

    **Returns:** ``(A, gain)``, shape `(N+2,)` each, for i = -1 .. N
    (``A[j] = A_{j-1}``), with ``gain = f_angle(r_i)*fv(vr_i)`` (N*m); A is nan
    where the gain is not positive.
    """
    r = reference_deg
    T = params.T_sp_s
    # r_{-2} .. r_{N+1}: held at r_0 before and r_{N-1} after.
    ext = jnp.concatenate([jnp.repeat(r[:1], 2), r, jnp.repeat(r[-1:], 2)])
    prev, cur, nxt = ext[:-2], ext[1:-1], ext[2:]
    # prev/cur/nxt: r_{i-1}, r_i, r_{i+1} for i = -1 .. N  (N+2 values)
    vr = (cur - prev) / T

    def fv_step(s, v):
        fv, s = params.f_velocity(v, s, T)
        return s, fv

    s0 = jnp.zeros((), vr.dtype) + params.f_velocity.rest_state
    _, fv = jax.lax.scan(fv_step, s0, vr)
    l1, l2, l3 = load.l1, load.l2, load.l3
    Mr = (nxt - l1 * cur - l2 * prev - (1.0 - l1 - l2) * load.phi_nom_deg) / l3
    Mp = params.passive(cur)
    gain = params.f_angle(cur) * fv
    pos = gain > 0.0
    # double-where: no division by a non-positive gain, no nan in gradients
    A = jnp.where(pos, (Mr - Mp) / jnp.where(pos, gain, 1.0), jnp.nan)
    return A, gain


@eqx.filter_jit
def _compensate(params: MuscleParams, load: DiscreteLoad, reference_deg: Array, preview: int) -> CompensatorOutput:
    r = reference_deg if preview == 2 else delayed(reference_deg, 2)
    A, gain = compensator_activation(params, load, r)
    a = params.a
    u_raw = (A[2:] - 2.0 * a * A[1:-1] + a * a * A[:-2]) / (1.0 - a) ** 2
    u = jnp.clip(u_raw, 0.0, 1.0)
    pw = params.recruitment.inverse(u)
    n_low = jnp.sum(u_raw < -SATURATION_TOL)
    n_high = jnp.sum(u_raw > 1.0 + SATURATION_TOL)
    return CompensatorOutput(u, pw, n_low, n_high, jnp.all(gain > 0.0), u_raw)


def compensate(
    model_params: MuscleParams, model_load: AnyLoad, reference_deg: Array, preview: int = 0, *, check: bool = True
) -> CompensatorOutput:
    """The compensator's input sequence for a reference.

    **Arguments:**
    - `model_params`: the model's [`MuscleParams`][] (`two_line` or `dynamic`).
    - `model_load`: a `SecondOrderLoad` (discretised by its own transform) or
      a `DiscreteLoad`.
    - `reference_deg`: r_k, shape `(N,)`, N >= 3, held at r_0 before and at
      r_{N-1} after.
    - `preview`: 2 (r known two samples ahead: the model's angle is r_k) or 0
      (the paper's: the model's angle is r_{k-2}). Static.
    - `check`: on concrete values, raise `InputError` where
      ``f_angle*fv`` is not positive along the reference, and check the load.
      Under jit/vmap use the `ok` flag instead.

    **Returns:** a [`CompensatorOutput`][]. Warns (`ReferenceRangeWarning`)
    when the reference leaves f_angle's knot range.

    ```python
    out = compensate(params, SecondOrderLoad.from_natural(200.0, 2.0, 3.0, 85.0), r)
    out.u, out.pulse_width_us, out.n_saturated_high
    ```
    """
    if preview not in (0, 2):
        raise InputError(f"preview must be 0 or 2, got {preview!r}")
    r = jnp.asarray(reference_deg)
    if r.ndim != 1:
        raise InputError(f"reference_deg must have shape (N,), got {r.shape} (batch with eqx.filter_vmap)")
    check_reference(model_params, r)
    if check:
        check_load(model_load, "model load")
    out = _compensate(model_params, discretise(model_load, model_params.T_sp_s), r, preview)
    if check and is_concrete(out.ok) and not bool(out.ok):
        A, gain = compensator_activation(
            model_params, discretise(model_load, model_params.T_sp_s), r if preview == 2 else delayed(r, 2)
        )
        i = int(np.argmax(np.asarray(gain) <= 0.0)) - 1
        raise InputError(
            f"compensator: f_angle*fv = {float(gain[i + 1]):.4g} N*m is not positive at reference sample {i} "
            f"(preview {preview}); the model cannot produce torque there"
        )
    return out
