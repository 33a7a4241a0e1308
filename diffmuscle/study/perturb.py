"""The plant of a trial: the model with the trial's errors applied, and the
controllers' model with its velocity kind (pure JAX, vmappable)."""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax.numpy as jnp

from ..params import TwoLine


def perturb_plant(params, errors: dict[str, Any], absolute: dict[str, bool]):
    """The plant's parameters: `params` (a `MuscleParams`, the model) with the
    model errors applied. `errors` maps an `ERROR_KEYS` name (not ``load_*``)
    to a scalar array; `absolute` (static) says which are absolute offsets.
    Works under vmap (one scalar per trial)."""

    def new(old, key):
        e = errors[key]
        return old + e if absolute.get(key, False) else old * (1.0 + e)

    p = params
    for key in errors:
        if key == "a":
            p = eqx.tree_at(lambda q: q.a, p, new(p.a, key))
        elif key in ("tau_s", "thr_deg_per_s", "h1", "h2_s_per_deg", "h3_s_per_deg"):
            p = eqx.tree_at(lambda q, key=key: getattr(q.f_velocity, key), p, new(getattr(p.f_velocity, key), key))
        elif key in ("M_p0_Nm", "C_p_deg_per_Nm"):
            p = eqx.tree_at(lambda q, key=key: getattr(q.passive, key), p, new(getattr(p.passive, key), key))
        elif key == "f_angle_scale":
            p = eqx.tree_at(lambda q: q.f_angle.torque_Nm, p, p.f_angle.torque_Nm * (1.0 + jnp.asarray(errors[key])))
        elif key == "recruitment_shift_us":
            p = eqx.tree_at(lambda q: q.recruitment.pulse_width_us, p, p.recruitment.pulse_width_us + jnp.asarray(errors[key]))
        else:
            raise KeyError(f"perturb_plant: unknown error {key!r}")
    return p


def perturb_load(C, zeta, f_n, phi_nom, errors: dict[str, Any], absolute: dict[str, bool]):
    """The plant's load (natural parameters) from the model's load and the
    ``load_*`` errors."""
    vals = {"C_deg_per_Nm": C, "zeta": zeta, "f_n_hz": f_n, "phi_nom_deg": phi_nom}
    for key, e in errors.items():
        lk = key[len("load_") :]
        vals[lk] = vals[lk] + e if absolute.get(key, False) else vals[lk] * (1.0 + e)
    return vals["C_deg_per_Nm"], vals["zeta"], vals["f_n_hz"], vals["phi_nom_deg"]


def model_params_for(model, velocity_kind: str):
    """The controllers' model: `model` with its velocity factor as `velocity_kind`
    (``two_line`` from a dynamic factor takes its h1, h2, h3)."""
    fv = model.f_velocity
    if velocity_kind == fv.kind:
        return model
    if velocity_kind == "two_line":
        return eqx.tree_at(lambda q: q.f_velocity, model, TwoLine(fv.h1, fv.h2_s_per_deg, fv.h3_s_per_deg))
    raise ValueError(f"cannot build a {velocity_kind} model from a {fv.kind} factor")
