"""Building a controller from a model by the paper's design rules
(compensator inversion, PID zeros at the slowest poles, K by the step test)."""

from __future__ import annotations

from typing import Literal, NamedTuple

from jax import Array

from ..errors import InputError
from ..load import AnyLoad
from ..params import MuscleParams
from .compensator import compensate
from .controllers import PID, AbstractController, Combined, Compensator
from .pid import PIDGains, pid_zeros
from .tuning import TuneResult, tune

__all__ = ["build_controller", "build_controller_with_tuning", "BuiltController", "ControllerKind", "KINDS"]

ControllerKind = Literal["compensator", "pid", "combined"]
KINDS = ("compensator", "pid", "combined")


class BuiltController(NamedTuple):
    """A controller and what its K tuning found: `K_bracketed` (bool array)
    says whether the step test's grid bracketed the overshoot target
    ([`TuneResult`][]'s ``reached``); `tuning`, the whole [`TuneResult`][]
    (its ``diverged``: the step test ran away at every K, nothing was tuned).
    Both None where K was not tuned (given, or a compensator)."""

    controller: AbstractController
    K_bracketed: Array | None
    tuning: TuneResult | None = None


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
    - `K`: the PID gain (u per deg); None: [`tune`][] on the model's 5 deg
      step test, for `overshoot` (default 0.20 for `pid`; `combined` uses the
      PID-alone gain for 0.10, docs/model.md, "The PID (14), (15) and the combined controller").
      On concrete values a tuning whose grid does not bracket the target
      warns (`TuningWarning`); traced (under `vmap`), use
      [`build_controller_with_tuning`][] to see it.
    - `preview`: the compensator's preview (0, the paper's; or 2), `compensator` only.
    - `zeros`: ``(z1, z2)`` to use instead of [`pid_zeros`][].

    **Returns:** a [`Compensator`][], [`PID`][] or [`Combined`][].

    ```python
    ctrl = build_controller("combined", model, load, paper_reference(rest))
    out = closed_loop(ctrl, plant_params, load, paper_reference(rest))
    ```
    """
    return build_controller_with_tuning(
        kind, model_params, model_load, reference_deg, K=K, overshoot=overshoot, preview=preview, zeros=zeros
    ).controller


def build_controller_with_tuning(
    kind: ControllerKind,
    model_params: MuscleParams,
    model_load: AnyLoad,
    reference_deg: Array,
    *,
    K=None,
    overshoot=None,
    preview: int = 0,
    zeros=None,
) -> BuiltController:
    """[`build_controller`][], with whether its K tuning bracketed its target
    (a [`BuiltController`][]): what a batch of controllers built under
    `vmap` (a study) reports per row, where no warning can be raised."""
    if kind not in KINDS:
        raise InputError(f"controller kind must be one of {', '.join(KINDS)}, got {kind!r}")
    rc = model_params.recruitment
    if kind == "compensator":
        if K is not None:
            raise InputError("K applies to the pid and combined controllers, not the compensator")
        return BuiltController(Compensator(compensate(model_params, model_load, reference_deg, preview).u_raw, rc), None)
    if preview != 0:
        raise InputError(f"the {kind} controller uses the compensator with preview 0 (docs/model.md); got preview={preview}")
    z1, z2 = pid_zeros(model_params, model_load) if zeros is None else zeros
    tuned = None
    if K is None:
        target = overshoot if overshoot is not None else (0.20 if kind == "pid" else 0.10)
        tuned = tune(model_params, model_load, target, zeros=(z1, z2))
        K = tuned.K
    bracketed = None if tuned is None else tuned.reached
    gains = PIDGains(K, z1, z2)
    if kind == "pid":
        return BuiltController(PID(gains, rc), bracketed, tuned)
    comp = compensate(model_params, model_load, reference_deg, 0).u_raw
    return BuiltController(Combined(comp, gains, rc), bracketed, tuned)
