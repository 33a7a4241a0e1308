"""The fit's coordinates: which parameters can be free, the unconstrained
values the optimisers move, and the natural-unit vector of the error bars."""

from __future__ import annotations

from collections.abc import Iterable

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from ..params import Dynamic, FAngle, MuscleParams, Passive, Recruitment, TwoLine

FREE_NAMES = (
    "a",
    "tau_s",
    "h1",
    "h2_s_per_deg",
    "h3_s_per_deg",
    "thr_deg_per_s",
    "M_p0_Nm",
    "C_p_deg_per_Nm",
    "f_angle",
    "recruitment",
)
APPLIES = {
    "dynamic": {"a", "tau_s", "h1", "h2_s_per_deg", "thr_deg_per_s", "M_p0_Nm", "C_p_deg_per_Nm", "f_angle", "recruitment"},
    "two_line": {"a", "h1", "h2_s_per_deg", "h3_s_per_deg", "M_p0_Nm", "C_p_deg_per_Nm", "f_angle", "recruitment"},
}


# Scales that bring the free reals to order one for L-BFGS's first steps.
_SCALE_H = 0.01  # s/deg
_SCALE_MP0 = 0.1  # N*m
_SCALE_THR = 10.0  # deg/s


def _logit(x):
    return jnp.log(x) - jnp.log1p(-x)


def _inv_softplus(x):
    x = jnp.asarray(x)
    return jnp.where(x > 30.0, x, jnp.log(jnp.expm1(jnp.maximum(x, 1e-12))))


def to_raw(p: MuscleParams) -> MuscleParams:
    """The unconstrained pytree of a parameter set (same structure)."""
    fv = p.f_velocity
    if isinstance(fv, Dynamic):
        raw_fv = Dynamic(
            _logit(fv.h1),
            fv.h2_s_per_deg / _SCALE_H,
            jnp.log(fv.tau_s),
            _inv_softplus(fv.thr_deg_per_s / _SCALE_THR),
            fv.h3_s_per_deg,
        )
    else:
        raw_fv = TwoLine(_logit(fv.h1), fv.h2_s_per_deg / _SCALE_H, fv.h3_s_per_deg / _SCALE_H)
    u = p.recruitment.u
    raw_u = jnp.concatenate([jnp.zeros(1, u.dtype), jnp.log(jnp.diff(u))])
    tq = p.f_angle.torque_Nm
    floor = 1e-6 * jnp.maximum(jnp.max(tq), 1e-3)  # a zero knot becomes a tiny positive one
    return MuscleParams(
        p.T_sp_s,
        _logit(p.a),
        Recruitment(p.recruitment.pulse_width_us, raw_u),
        FAngle(p.f_angle.angle_deg, jnp.log(jnp.maximum(tq, floor))),
        raw_fv,
        Passive(p.passive.M_p0_Nm / _SCALE_MP0, jnp.log(p.passive.C_p_deg_per_Nm)),
    )


def from_raw(r: MuscleParams) -> MuscleParams:
    """The constrained parameter set of an unconstrained pytree."""
    fv = r.f_velocity
    if isinstance(fv, Dynamic):
        nat_fv = Dynamic(
            jax.nn.sigmoid(fv.h1),
            fv.h2_s_per_deg * _SCALE_H,
            jnp.exp(fv.tau_s),
            _SCALE_THR * jax.nn.softplus(fv.thr_deg_per_s),
            fv.h3_s_per_deg,
        )
    else:
        nat_fv = TwoLine(jax.nn.sigmoid(fv.h1), fv.h2_s_per_deg * _SCALE_H, fv.h3_s_per_deg * _SCALE_H)
    z = r.recruitment.u[1:]
    inner = jnp.cumsum(jax.nn.softmax(z))[:-1]
    one = jnp.ones(1, z.dtype)
    u = jnp.concatenate([0.0 * one, inner, one])
    return MuscleParams(
        r.T_sp_s,
        jax.nn.sigmoid(r.a),
        Recruitment(r.recruitment.pulse_width_us, u),
        FAngle(r.f_angle.angle_deg, jnp.exp(r.f_angle.torque_Nm)),
        nat_fv,
        Passive(r.passive.M_p0_Nm * _SCALE_MP0, jnp.exp(r.passive.C_p_deg_per_Nm)),
    )


# Called outside any trace (a fit's start and end), each is one compiled
# program instead of some 20 eager operations (CLI start-up: issue 13).
to_raw_jit = eqx.filter_jit(to_raw)
from_raw_jit = eqx.filter_jit(from_raw)


LEAF = {
    "a": lambda p: p.a,
    "tau_s": lambda p: p.f_velocity.tau_s,
    "h1": lambda p: p.f_velocity.h1,
    "h2_s_per_deg": lambda p: p.f_velocity.h2_s_per_deg,
    "h3_s_per_deg": lambda p: p.f_velocity.h3_s_per_deg,
    "thr_deg_per_s": lambda p: p.f_velocity.thr_deg_per_s,
    "M_p0_Nm": lambda p: p.passive.M_p0_Nm,
    "C_p_deg_per_Nm": lambda p: p.passive.C_p_deg_per_Nm,
    "f_angle": lambda p: p.f_angle.torque_Nm,
    "recruitment": lambda p: p.recruitment.u,
}


def filter_spec(params: MuscleParams, free: frozenset) -> MuscleParams:
    spec = jax.tree.map(lambda _: False, params)
    for name in free:
        spec = eqx.tree_at(LEAF[name], spec, True)
    return spec


def convert_velocity(params: MuscleParams, velocity: str) -> MuscleParams:
    """A parameter set with its velocity factor turned into `velocity`
    (``"dynamic"`` or ``"two_line"``), for a start of another kind: a
    two-line start gives ``thr`` at the lines' meeting point and ``tau = 1 s``;
    a dynamic start without h3 gives ``h3 = 0.03 s/deg``."""
    fv = params.f_velocity
    if velocity == fv.kind:
        return params
    if velocity == "two_line" and isinstance(fv, Dynamic):
        h3 = fv.h3_s_per_deg if fv.h3_s_per_deg is not None else 0.03
        new = TwoLine(fv.h1, fv.h2_s_per_deg, jnp.maximum(h3, fv.h2_s_per_deg + 1e-3))
    elif velocity == "dynamic" and isinstance(fv, TwoLine):
        thr = (1.0 - fv.h1) / (fv.h3_s_per_deg - fv.h2_s_per_deg)
        new = Dynamic(fv.h1, fv.h2_s_per_deg, 1.0, thr, fv.h3_s_per_deg)
    else:
        raise ValueError(f"cannot convert a {fv.kind} velocity factor to {velocity!r}")
    return eqx.tree_at(lambda p: p.f_velocity, params, new)


def as_float64(params: MuscleParams) -> MuscleParams:
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), params)


def strong_dtypes(tree):
    """Every array leaf with a fixed (not weak) dtype: a weak-typed leaf is a
    different signature for `filter_jit`, i.e. a recompilation."""
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.result_type(x)) if eqx.is_array(x) else x, tree)


def natural_layout(params: MuscleParams, free: Iterable[str]) -> list[tuple[str, int]]:
    out = []
    for name in FREE_NAMES:
        if name not in free or name == "thr_deg_per_s":
            continue
        if name == "f_angle":
            out.append((name, int(params.f_angle.torque_Nm.shape[0])))
        elif name == "recruitment":
            n = int(params.recruitment.u.shape[0]) - 2
            if n > 0:
                out.append((name, n))
        else:
            out.append((name, 1))
    return out


def natural_vector(params, layout):
    parts = []
    for name, _n in layout:
        x = LEAF[name](params)
        parts.append(x[1:-1] if name == "recruitment" else jnp.reshape(x, (-1,)))
    return jnp.concatenate(parts) if parts else jnp.zeros(0)


def set_natural(params, layout, theta):
    i = 0
    for name, n in layout:
        seg = theta[i : i + n]
        i += n
        if name == "recruitment":
            u = params.recruitment.u
            seg = jnp.concatenate([u[:1], seg, u[-1:]])
        elif name != "f_angle":
            seg = seg[0]
        params = eqx.tree_at(LEAF[name], params, seg)
    return params


def natural_labels(layout):
    out = []
    for name, n in layout:
        if name == "f_angle":
            out += [f"f_angle.torque_Nm[{i}]" for i in range(n)]
        elif name == "recruitment":
            out += [f"recruitment.u[{i + 1}]" for i in range(n)]
        else:
            out.append(name)
    return out


def flatten(tree) -> Array:
    leaves = jax.tree.leaves(tree)
    return jnp.concatenate([jnp.ravel(x) for x in leaves]) if leaves else jnp.zeros(0)


def unflatten(x: Array, template):
    leaves, treedef = jax.tree.flatten(template)
    out, i = [], 0
    for leaf in leaves:
        out.append(jnp.reshape(x[i : i + leaf.size], leaf.shape))
        i += leaf.size
    return jax.tree.unflatten(treedef, out)


def se_dict(layout, sd) -> dict:
    """Standard errors `sd` (natural units, in `layout` order) keyed by MODEL.md field names."""
    se, i = {}, 0
    for name, n in layout:
        seg = sd[i : i + n]
        i += n
        if name == "f_angle":
            se["f_angle.torque_Nm"] = [float(x) for x in seg]
        elif name == "recruitment":
            se["recruitment.u"] = [0.0] + [float(x) for x in seg] + [0.0]
        else:
            se[name] = float(seg[0])
    return se
