"""Model variants: a plant that differs from the model by named parameter
errors, and a velocity factor converted to another kind.

Every function here is pure and traceable (it works under `jit`, `vmap` and
`grad`), except [`plant_problems`][], which checks concrete values.

Plant errors are named by the parameter they move (``ERROR_NAMES``); a
relative error `e` turns `x` into ``x*(1 + e)``, an absolute one into
``x + e``, in the parameter's own unit. Two names are not parameters:
``f_angle_scale`` scales the whole angle-torque curve (always relative) and
``recruitment_shift_us`` shifts the recruitment curve along the pulse width
(always absolute, us). ``f_an_hz`` moves the activation pole through its
bandwidth, ``a = exp(-2*pi*f_an*T_sp)``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from ._concrete import is_concrete
from .errors import InputError
from .params import Dynamic, MuscleParams, PiecewiseVelocity, TwoLine

__all__ = [
    "VELOCITY_ERROR_NAMES",
    "ERROR_NAMES",
    "LOAD_ERROR_NAMES",
    "TWO_LINE_TO_DYNAMIC_TAU_S",
    "parameter_value",
    "perturb_plant",
    "perturb_load",
    "lognormal_errors",
    "plant_problems",
    "convert_velocity",
]

VELOCITY_ERROR_NAMES = ("h1", "h2_s_per_deg", "h3_s_per_deg", "tau_s", "thr_deg_per_s")
ERROR_NAMES = ("a", "f_an_hz", *VELOCITY_ERROR_NAMES, "M_p0_Nm", "C_p_deg_per_Nm", "f_angle_scale", "recruitment_shift_us")
LOAD_ERROR_NAMES = ("load_C_deg_per_Nm", "load_zeta", "load_f_n_hz", "load_phi_nom_deg")
# two_line -> dynamic: the recovery time constant the two-line factor lacks (Table I: tau 0.9-1.1 s)
TWO_LINE_TO_DYNAMIC_TAU_S = 1.0

_PASSIVE_NAMES = ("M_p0_Nm", "C_p_deg_per_Nm")


def _where(params: MuscleParams, name: str):
    """The leaf a scalar error name moves, as a `tree_at` selector."""
    if name in ("a", "f_an_hz"):
        return lambda p: p.a
    if name in VELOCITY_ERROR_NAMES:
        return lambda p: getattr(p.f_velocity, name)
    if name in _PASSIVE_NAMES:
        return lambda p: getattr(p.passive, name)
    if name == "f_angle_scale":
        return lambda p: p.f_angle.torque_Nm
    if name == "recruitment_shift_us":
        return lambda p: p.recruitment.pulse_width_us
    raise KeyError(f"unknown plant error {name!r}; expected one of {', '.join(ERROR_NAMES)}")


def parameter_value(params: MuscleParams, name: str) -> Array | None:
    """The value of the parameter an error name moves (``f_an_hz``: the
    activation bandwidth in Hz), or None where the velocity factor has no
    such parameter (``tau_s`` of a two-line factor, an absent h3).

    ```python
    parameter_value(params, "C_p_deg_per_Nm")   # params.passive.C_p_deg_per_Nm
    ```
    """
    if name == "f_an_hz":
        return params.f_an_hz
    if name in VELOCITY_ERROR_NAMES:
        return getattr(params.f_velocity, name, None)
    return _where(params, name)(params)


def perturb_plant(
    params: MuscleParams,
    errors: Mapping[str, Array],
    absolute: Mapping[str, bool] | None = None,
    *,
    bounds: Mapping[str, tuple[float, float]] | None = None,
    passive_pivot_deg: float | None = None,
) -> MuscleParams:
    """The plant: `params` with the named errors applied, in the order given.

    **Arguments:**
    - `errors`: error name (``ERROR_NAMES``) -> scalar (any shape broadcast
      against the parameter's; under `vmap` one scalar per trial).
    - `absolute`: name -> True for an absolute error, False (default) for a
      relative one (static). ``f_angle_scale`` is always relative and
      ``recruitment_shift_us`` always absolute.
    - `bounds`: name -> ``(lo, hi)``: the perturbed value is clipped there.
    - `passive_pivot_deg`: None moves M_p0 and C_p independently. An angle
      (deg) moves M_p0 with C_p's error so that the passive torque
      ``M_p0 - phi/C_p`` at that angle changes by M_p0's own error only.

    **Returns:** the perturbed `MuscleParams`. A name the velocity factor
    lacks raises `ValueError`; an unknown name `KeyError`.

    ```python
    perturb_plant(model, {"a": 0.1, "C_p_deg_per_Nm": 800.0}, {"C_p_deg_per_Nm": True})
    ```
    """
    absolute = {} if absolute is None else absolute
    bounds = {} if bounds is None else bounds
    p = params
    C_p_before = params.passive.C_p_deg_per_Nm
    for name, e in errors.items():
        where = _where(p, name)
        old = parameter_value(p, name)
        if old is None:
            raise ValueError(f"the plant's {p.f_velocity.kind} velocity factor has no {name}")
        if name == "f_angle_scale":
            new = old * (1.0 + e)
        elif name == "recruitment_shift_us" or absolute.get(name, False):
            new = old + e
        else:
            new = old * (1.0 + e)
        if name in bounds:
            new = jnp.clip(new, *bounds[name])
        if name == "f_an_hz":
            new = jnp.exp(-2.0 * jnp.pi * new * p.T_sp_s)
        p = eqx.tree_at(where, p, jnp.asarray(new, jnp.result_type(new)))
    if passive_pivot_deg is not None and "C_p_deg_per_Nm" in errors:
        # turn the passive line about the pivot: C_p's error leaves M_p0 - pivot/C_p as it was
        C_p = p.passive.C_p_deg_per_Nm
        shift = passive_pivot_deg * (1.0 / jnp.where(C_p > 0, C_p, C_p_before) - 1.0 / C_p_before)
        p = eqx.tree_at(lambda q: q.passive.M_p0_Nm, p, p.passive.M_p0_Nm + shift)
    return p


def perturb_load(C, zeta, f_n, phi_nom, errors: Mapping[str, Array], absolute: Mapping[str, bool] | None = None):
    """The plant's load in natural parameters (C deg/(N*m), zeta, f_n Hz,
    phi_nom deg) from the model's load and ``load_*`` errors
    (``LOAD_ERROR_NAMES``), relative unless `absolute` says so.

    **Returns:** ``(C, zeta, f_n, phi_nom)``.

    ```python
    perturb_load(200.0, 1.0, 2.0, 100.0, {"load_C_deg_per_Nm": 0.1})   # C = 220
    ```
    """
    absolute = {} if absolute is None else absolute
    vals = {"C_deg_per_Nm": C, "zeta": zeta, "f_n_hz": f_n, "phi_nom_deg": phi_nom}
    for name, e in errors.items():
        if name not in LOAD_ERROR_NAMES:
            raise KeyError(f"unknown load error {name!r}; expected one of {', '.join(LOAD_ERROR_NAMES)}")
        key = name[len("load_") :]
        vals[key] = vals[key] + e if absolute.get(name, False) else vals[key] * (1.0 + e)
    return vals["C_deg_per_Nm"], vals["zeta"], vals["f_n_hz"], vals["phi_nom_deg"]


def lognormal_errors(key: Array, sigma, names: Sequence[str]) -> dict[str, Array]:
    """Relative errors ``exp(sigma*z) - 1`` with independent standard normal
    z, one per name (the key split into ``len(names)``, in order), for
    [`perturb_plant`][]: the perturbed value is ``x*exp(sigma*z)``.

    ```python
    perturb_plant(model, lognormal_errors(jax.random.key(0), 0.1, ["a", "C_p_deg_per_Nm"]))
    ```
    """
    keys = jax.random.split(key, len(names))
    return {name: jnp.exp(sigma * jax.random.normal(k)) - 1.0 for name, k in zip(names, keys, strict=True)}


def plant_problems(params: MuscleParams) -> list[str]:
    """What makes a (perturbed) plant invalid, as ``"a = 1.02"``-like strings
    (empty if valid): a outside (0, 1), C_p <= 0, h1 outside (0, 1),
    tau <= 0, a two-line factor with h3 <= h2. Concrete values only."""
    bad = []
    a = float(params.a)
    if not 0.0 < a < 1.0:
        bad.append(f"a = {a:.4g}")
    C_p = float(params.passive.C_p_deg_per_Nm)
    if not C_p > 0:
        bad.append(f"C_p = {C_p:.4g}")
    fv = params.f_velocity
    h1 = getattr(fv, "h1", None)
    if h1 is not None and not 0.0 < float(h1) < 1.0:
        bad.append(f"h1 = {float(h1):.4g}")
    tau = getattr(fv, "tau_s", None)
    if tau is not None and not float(tau) > 0:
        bad.append(f"tau = {float(tau):.4g}")
    if isinstance(fv, TwoLine) and not float(fv.h3_s_per_deg) > float(fv.h2_s_per_deg):
        bad.append(f"h3 = {float(fv.h3_s_per_deg):.4g} <= h2 = {float(fv.h2_s_per_deg):.4g}")
    return bad


def convert_velocity(
    params: MuscleParams,
    kind: str | None,
    *,
    tau_s=TWO_LINE_TO_DYNAMIC_TAU_S,
    missing_h3_s_per_deg=None,
    min_line_gap_s_per_deg=None,
    knots_deg_per_s=None,
) -> MuscleParams:
    """`params` with its velocity factor turned into `kind` (``"two_line"``,
    ``"dynamic"`` or ``"piecewise"``; None or the same kind returns `params`).

    - dynamic -> two_line keeps h1, h2, h3. A factor without h3 takes
      `missing_h3_s_per_deg` (s/deg; None: an `InputError`).
      `min_line_gap_s_per_deg` (s/deg) raises h3 to at least
      ``h2 + gap`` so the lines meet at v > 0 (for a fit's start); without
      it, concrete values with h3 <= h2 are an `InputError`.
    - two_line -> dynamic keeps h1, h2, h3, sets `tau_s` (s) and
      ``thr = (1-h1)/(h3-h2)`` (deg/s), where the two lines meet.

    - any -> piecewise takes the factor's values at `knots_deg_per_s`
      (deg/s, increasing, > 0) from rest: the dynamic factor's recovered
      curve, 1 up to thr and ``h1 - h2*v`` above (None: an `InputError`).

    Other conversions (from a piecewise factor) are an `InputError`.

    ```python
    two = convert_velocity(dynamic_model, "two_line")
    back = convert_velocity(two, "dynamic")   # thr at the lines' meeting point
    ```
    """
    fv = params.f_velocity
    if kind is None or kind == fv.kind:
        return params
    if kind == "piecewise":
        if knots_deg_per_s is None:
            raise InputError("f_velocity: a piecewise velocity factor needs its knots (knots_deg_per_s)")
        knots = jnp.asarray(knots_deg_per_s, jnp.result_type(float))
        values, _ = fv(knots, fv.rest_state, params.T_sp_s)
        new = PiecewiseVelocity(knots, values)
    elif kind == "two_line" and isinstance(fv, Dynamic):
        h3 = fv.h3_s_per_deg if fv.h3_s_per_deg is not None else missing_h3_s_per_deg
        if h3 is None:
            raise InputError("f_velocity: dynamic -> two_line needs h3_s_per_deg, which this parameter set does not give")
        if min_line_gap_s_per_deg is not None:
            h3 = jnp.maximum(h3, fv.h2_s_per_deg + min_line_gap_s_per_deg)
        elif is_concrete(h3, fv.h2_s_per_deg) and not float(h3) > float(fv.h2_s_per_deg):
            raise InputError("f_velocity: two_line needs h3_s_per_deg > h2_s_per_deg")
        new = TwoLine(fv.h1, fv.h2_s_per_deg, h3)
    elif kind == "dynamic" and isinstance(fv, TwoLine):
        thr = (1.0 - fv.h1) / (fv.h3_s_per_deg - fv.h2_s_per_deg)
        new = Dynamic(fv.h1, fv.h2_s_per_deg, tau_s, thr, fv.h3_s_per_deg)
    else:
        raise InputError(f"f_velocity: cannot convert a {fv.kind} velocity factor to {kind}")
    return eqx.tree_at(lambda p: p.f_velocity, params, new)
