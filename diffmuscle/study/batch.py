"""The batched numerics of a study: the controllers of a group, built once
per distinct model, and the vmapped score-only closed loop of one chunk.

Pure JAX on pytrees; the two entry points are jitted once (`_get_build`,
`_get_run_chunk`) and take every value that changes between calls (the
factor columns, the gains K, the overshoot targets) as arrays, so a new
chunk or a new config of the same shapes never recompiles.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..control import build_controller_with_tuning
from ..control.closed_loop import closed_loop_score
from ..control.reference import paper_reference, step_reference
from ..io import params_from_dict
from ..load import SecondOrderLoad
from ..variants import convert_velocity, perturb_load, perturb_plant
from .config import ERROR_KEYS, LOAD_KEYS, ReferenceSpec, StudyConfig
from .table import Group


def make_reference(spec: ReferenceSpec, rest_angle_deg, T_sp_s):
    """The reference of `spec` from a rest angle, shape `(spec.N,)` (traceable)."""
    if spec.kind == "paper":
        return paper_reference(rest_angle_deg, T_sp_s, spec.N)
    if spec.kind == "step":
        return step_reference(rest_angle_deg, spec.step_deg, spec.k0, spec.N)
    vals = jnp.asarray(np.asarray(spec.values), dtype=jnp.result_type(rest_angle_deg))
    return vals if spec.absolute else rest_angle_deg + vals


def _run_chunk_impl(ctrl_all, refs_all, truth, idx, X, names, seed_draw, plant, absolute, has_noise):
    """The closed loop of one chunk (jitted by `_run_chunk`): gather each
    row's controller and reference, perturb the plant, vmap the score-only
    closed loop. `X` (B, len(names)) holds the float factor columns, in one
    array so a chunk is one host-to-device transfer; `seed_draw` (B, 2)
    uint32 gives each row's noise key ``fold_in(key(seed), draw)``."""

    ctrl = jax.tree.map(lambda x: x[idx], ctrl_all)
    refs = refs_all[idx]
    plant_errs = [k for k in names if k in ERROR_KEYS and not k.startswith("load_")]
    load_errs = [k for k in names if k.startswith("load_")]

    def one(c, r, x, sd):
        col = dict(zip(names, x, strict=False))
        p = perturb_plant(truth, {k: col[k] for k in plant_errs}, absolute)
        C, z, fn, phi = perturb_load(
            col["C_deg_per_Nm"], col["zeta"], col["f_n_hz"], col["phi_nom_deg"], {k: col[k] for k in load_errs}, absolute
        )
        load = SecondOrderLoad.from_natural(C, z, fn, phi)
        if has_noise:
            key = jax.random.fold_in(jax.random.key(sd[0]), sd[1])
            noise = col["noise_deg"] * jax.random.normal(key, r.shape, r.dtype)
        else:
            noise = jnp.zeros_like(r)
        out = closed_loop_score(c, p, load, r, plant=plant, noise_deg=noise)
        return out.rms_deg, out.n_saturated_low, out.n_saturated_high

    return eqx.filter_vmap(one)(ctrl, refs, X, seed_draw)


def _get_run_chunk():
    """The jitted `_run_chunk_impl` (made on first use: tests count its traces)."""
    global _RUN_CHUNK
    if _RUN_CHUNK is None:
        _RUN_CHUNK = eqx.filter_jit(_run_chunk_impl)
    return _RUN_CHUNK


_RUN_CHUNK = None


def _build_impl(truth, C, zeta, fn, phi, kind, velocity_kind, transform, ref_spec, plant, K, overshoot):
    """Controllers, references and whether K's tuning bracketed its target
    (None where K is not tuned) for a batch of model loads (vmapped)."""

    model = convert_velocity(truth, velocity_kind)

    def one(C, z, f, p):
        load = SecondOrderLoad.from_natural(C, z, f, p, transform)
        rest = plant.rest_angle_deg(model, plant.prepare(model, load))
        ref = make_reference(ref_spec, rest, model.T_sp_s)
        built = build_controller_with_tuning(kind, model, load, ref, K=K, overshoot=overshoot)
        return built.controller, ref, built.K_bracketed

    return eqx.filter_vmap(one)(C, zeta, fn, phi)


_BUILD = None


def _get_build():
    """The jitted `_build_impl` (made on first use: tests count its traces)."""
    global _BUILD
    if _BUILD is None:
        _BUILD = eqx.filter_jit(_build_impl)
    return _BUILD


def build_controllers(truth, group: Group, cols: dict[str, np.ndarray], plant, dtype, pad_to: int | None = None):
    """Build the group's controllers once per distinct model (model velocity
    kind, model transform, load) of the rows of `cols` and map each row to
    its controller. `pad_to`: build batches of this many models (the last
    repeated), so that chunks of one group, whatever their count of
    distinct models, compile one build.

    **Returns:** ``(controllers, references (n_models, N), K_bracketed
    (n_models,) bool or None where K is not tuned, index (rows,))``.
    """

    build = _get_build()
    # one integer code per distinct model: mixed radix over each key column's codes
    # (constant columns, the common case, skip their sort)
    # K and the overshoot target as arrays: a Python float would be static under filter_jit
    # (one compilation per value); None (the paper's rule) is structure and stays static
    K, overshoot = (None if x is None else jnp.asarray(x, dtype) for x in (group.controller.K, group.controller.overshoot))
    codes = np.zeros(len(cols["model_velocity"]), dtype=np.int64)
    for col in [cols["model_velocity"], cols["model_transform"]] + [cols[k] for k in LOAD_KEYS]:
        if col.size and np.all(col == col[0]):
            continue
        values, inv = np.unique(col, return_inverse=True)
        codes = codes * len(values) + inv.reshape(-1)
    uniq, inverse = np.unique(codes, return_inverse=True)
    inverse = inverse.reshape(-1)
    ctrls, refs, bracketed, order = [], [], [], []
    for mv in np.unique(cols["model_velocity"]):
        for mt in np.unique(cols["model_transform"]):
            sel = np.nonzero((cols["model_velocity"] == mv) & (cols["model_transform"] == mt))[0]
            if sel.size == 0:
                continue
            models, first_in_sel = np.unique(inverse[sel], return_index=True)
            first = sel[first_in_sel]
            m = first.size
            if pad_to is not None and m < pad_to:
                first = np.concatenate([first, np.full(pad_to - m, first[-1])])
            args = [jnp.asarray(cols[k][first], dtype) for k in LOAD_KEYS]
            c, r, ok = build(truth, *args, group.controller.kind, str(mv), str(mt), group.reference, plant, K, overshoot)
            ctrls.append(jax.tree.map(lambda x, m=m: x[:m], c) if first.size > m else c)
            refs.append(r[:m])
            bracketed.append(None if ok is None else ok[:m])
            order.append(models)
    order = np.concatenate(order)
    ctrl_all = jax.tree.map(lambda *xs: jnp.concatenate(xs), *ctrls) if len(ctrls) > 1 else ctrls[0]
    refs_all = jnp.concatenate(refs) if len(refs) > 1 else refs[0]
    # K given, or a compensator: no tuning (the same for every batch of a group)
    ok_all = None if bracketed[0] is None else jnp.concatenate(bracketed)
    pos = np.empty(uniq.shape[0], dtype=np.int64)
    pos[order] = np.arange(order.size)
    return ctrl_all, refs_all, ok_all, pos[inverse]


def truth_params(config: StudyConfig, dtype):
    """The model's `MuscleParams` with every array leaf in `dtype`."""

    truth = params_from_dict(config.model_dict, config.model_name)
    return jax.tree.map(lambda x: jnp.asarray(x, dtype), truth)


def controller_gain(ctrl) -> Any:
    """The gains K of a batch of controllers, None for compensators (no gain)."""
    gains = getattr(ctrl, "gains", None)
    return None if gains is None else gains.K
