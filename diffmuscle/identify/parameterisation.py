"""The fit's coordinates: which parameters can be free, the unconstrained
values the optimisers move, and the natural-unit vector of the error bars."""

from __future__ import annotations

from collections.abc import Iterable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .. import variants
from ..params import Dynamic, FAngle, MuscleParams, Passive, PiecewiseVelocity, Recruitment, TwoLine

FACTORS = {cls.kind: cls for cls in (Dynamic, TwoLine, PiecewiseVelocity)}
"""The velocity factors a fit can fit, by kind."""
_COMMON = ("a", "M_p0_Nm", "C_p_deg_per_Nm", "f_angle", "recruitment")
FREE_NAMES = tuple(dict.fromkeys(_COMMON[:1] + tuple(n for cls in FACTORS.values() for n in cls.fit_fields) + _COMMON[1:]))
"""Every name `fit(free=...)` accepts; ``"f_velocity"`` is the knot values of a piecewise factor."""
APPLIES = {kind: set(_COMMON) | set(cls.fit_fields) for kind, cls in FACTORS.items()}
"""The free names that apply to each velocity kind (the fit's default: all of them)."""

_SCALE_MP0 = 0.1  # N*m: brings M_p0 to order one for the optimisers' first steps
_VECTORS = ("f_angle", "f_velocity")  # free names that stand for a whole knot vector


def _logit(x):
    return jnp.log(x) - jnp.log1p(-x)


_INTERVAL_MARGIN = 1e-3  # a start outside (0, 1) is moved this far inside


def feasible_start(p: MuscleParams, source: str = "the start") -> tuple[MuscleParams, list[str]]:
    """`p` with the parameters the fit keeps in (0, 1) -- a, and h1 of the
    dynamic and two-line factors -- moved inside that interval where they
    lie outside it (to within `_INTERVAL_MARGIN` of its end), so that
    [`to_raw`][] maps them to finite coordinates.

    The classical procedure's regression can give h1 > 1 (seen on imposed
    trials alone); a start there left every coordinate of the fit NaN.

    **Returns:** ``(params, notes)``, a note for each moved value, naming
    `source`."""
    lo, hi = _INTERVAL_MARGIN, 1.0 - _INTERVAL_MARGIN
    notes: list[str] = []

    def inside(value, name):
        v = float(value)
        if 0.0 < v < 1.0 or not np.isfinite(v):
            return value
        moved = min(max(v, lo), hi)
        notes.append(f"{source}'s {name} = {v:.6g} lies outside (0, 1); the fit starts from {name} = {moved:g}")
        return jnp.asarray(moved, jnp.result_type(value))

    p = eqx.tree_at(lambda q: q.a, p, inside(p.a, "a"))
    if isinstance(p.f_velocity, (Dynamic, TwoLine)):
        p = eqx.tree_at(lambda q: q.f_velocity.h1, p, inside(p.f_velocity.h1, "h1"))
    return p, notes


def to_raw(p: MuscleParams) -> MuscleParams:
    """The unconstrained pytree of a parameter set (same structure): a in
    (0, 1) by logit, the recruitment knots as log increments (monotone from 0
    to 1), f_angle > 0 and C_p > 0 by log, M_p0 scaled; the velocity factor
    by its own `unconstrain`."""
    u = p.recruitment.u
    raw_u = jnp.concatenate([jnp.zeros(1, u.dtype), jnp.log(jnp.diff(u))])
    tq = p.f_angle.torque_Nm
    floor = 1e-6 * jnp.maximum(jnp.max(tq), 1e-3)  # a zero knot becomes a tiny positive one
    return MuscleParams(
        p.T_sp_s,
        _logit(p.a),
        Recruitment(p.recruitment.pulse_width_us, raw_u),
        FAngle(p.f_angle.angle_deg, jnp.log(jnp.maximum(tq, floor))),
        p.f_velocity.unconstrain(),
        Passive(p.passive.M_p0_Nm / _SCALE_MP0, jnp.log(p.passive.C_p_deg_per_Nm)),
    )


def from_raw(r: MuscleParams) -> MuscleParams:
    """The constrained parameter set of an unconstrained pytree (inverse of [`to_raw`][])."""
    z = r.recruitment.u[1:]
    inner = jnp.cumsum(jax.nn.softmax(z))[:-1]
    one = jnp.ones(1, z.dtype)
    u = jnp.concatenate([0.0 * one, inner, one])
    return MuscleParams(
        r.T_sp_s,
        jax.nn.sigmoid(r.a),
        Recruitment(r.recruitment.pulse_width_us, u),
        FAngle(r.f_angle.angle_deg, jnp.exp(r.f_angle.torque_Nm)),
        r.f_velocity.constrain(),
        Passive(r.passive.M_p0_Nm * _SCALE_MP0, jnp.exp(r.passive.C_p_deg_per_Nm)),
    )


# Called outside any trace (a fit's start and end), each is one compiled
# program instead of some 20 eager operations.
to_raw_jit = eqx.filter_jit(to_raw)
from_raw_jit = eqx.filter_jit(from_raw)


_COMMON_LEAF = {
    "a": lambda p: p.a,
    "M_p0_Nm": lambda p: p.passive.M_p0_Nm,
    "C_p_deg_per_Nm": lambda p: p.passive.C_p_deg_per_Nm,
    "f_angle": lambda p: p.f_angle.torque_Nm,
    "recruitment": lambda p: p.recruitment.u,
}


def leaf(name: str):
    """The accessor ``params -> array`` of a free name (`FREE_NAMES`); a
    velocity-factor name reads the field its factor maps it to (`fit_fields`)."""
    if name in _COMMON_LEAF:
        return _COMMON_LEAF[name]
    return lambda p: getattr(p.f_velocity, p.f_velocity.fit_fields[name])


def filter_spec(params: MuscleParams, free: frozenset) -> MuscleParams:
    """The bool pytree (equinox filter spec) that marks the `free` leaves."""
    spec = jax.tree.map(lambda _: False, params)
    for name in free:
        spec = eqx.tree_at(leaf(name), spec, True)
    return spec


def convert_velocity(params: MuscleParams, velocity: str, velocity_knots_deg_per_s=None) -> MuscleParams:
    """The fit's start of kind `velocity` from a parameter set of any kind:
    `variants.convert_velocity` with the fit's choices, h3 = 0.03 s/deg for
    a dynamic start without one and the two lines at least 1e-3 s/deg
    apart (so they meet at v > 0); a piecewise start takes the factor's
    values at `velocity_knots_deg_per_s` (deg/s)."""
    return variants.convert_velocity(
        params, velocity, missing_h3_s_per_deg=0.03, min_line_gap_s_per_deg=1e-3, knots_deg_per_s=velocity_knots_deg_per_s
    )


def velocity_knots_from_data(velocities_deg_per_s, n_knots: int = 5) -> np.ndarray:
    """Knots (deg/s) for a piecewise velocity factor fitted to recorded
    velocities: `n_knots` evenly spaced up to the 95th percentile of the
    positive ones (where the data still say something), the first at a
    `n_knots`-th of it. Shape `(n_knots,)`."""
    v = np.asarray(velocities_deg_per_s, float)
    v = v[np.isfinite(v) & (v > 0)]
    top = float(np.quantile(v, 0.95)) if v.size else 1.0
    top = top if top > 0 else 1.0
    return np.linspace(top / n_knots, top, n_knots)


def as_float64(params: MuscleParams) -> MuscleParams:
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), params)


_FIELD_NAME = {"f_angle": "f_angle.torque_Nm", "f_velocity": "f_velocity.factor"}  # docs/model.md's names of the knot vectors


def natural_layout(params: MuscleParams, free: Iterable[str]) -> list[tuple[str, int]]:
    """``(name, size)`` of each free parameter in natural units, in
    `FREE_NAMES` order: a knot vector counts all its knots, the recruitment
    curve its interior ones (its end values are 0 and 1); thr is left out
    (it is searched, not differentiated, in the least-squares fit)."""
    out = []
    for name in FREE_NAMES:
        if name not in free or name == "thr_deg_per_s":
            continue
        if name in _VECTORS:
            out.append((name, int(leaf(name)(params).shape[0])))
        elif name == "recruitment":
            n = int(params.recruitment.u.shape[0]) - 2
            if n > 0:
                out.append((name, n))
        else:
            out.append((name, 1))
    return out


def natural_vector(params, layout):
    """The free parameters of `layout` as one vector (natural units)."""
    parts = []
    for name, _n in layout:
        x = leaf(name)(params)
        parts.append(x[1:-1] if name == "recruitment" else jnp.reshape(x, (-1,)))
    return jnp.concatenate(parts) if parts else jnp.zeros(0)


def set_natural(params, layout, theta):
    """`params` with the free parameters of `layout` set from the vector `theta`."""
    i = 0
    for name, n in layout:
        seg = theta[i : i + n]
        i += n
        if name == "recruitment":
            u = params.recruitment.u
            seg = jnp.concatenate([u[:1], seg, u[-1:]])
        elif name not in _VECTORS:
            seg = seg[0]
        params = eqx.tree_at(leaf(name), params, seg)
    return params


def natural_labels(layout):
    """One label per entry of the natural vector, e.g. ``"f_angle.torque_Nm[2]"``."""
    out = []
    for name, n in layout:
        if name in _VECTORS:
            out += [f"{_FIELD_NAME[name]}[{i}]" for i in range(n)]
        elif name == "recruitment":
            out += [f"recruitment.u[{i + 1}]" for i in range(n)]
        else:
            out.append(name)
    return out


@jax.jit  # one program per tree, not an eager ravel per leaf and a concatenation
def flatten(tree) -> Array:
    """Every leaf of `tree` raveled into one vector (inverse: [`unflatten`][])."""
    leaves = jax.tree.leaves(tree)
    return jnp.concatenate([jnp.ravel(x) for x in leaves]) if leaves else jnp.zeros(0)


def unflatten(x: Array, template):
    """The vector `x` as a pytree shaped like `template`."""
    leaves, treedef = jax.tree.flatten(template)
    out, i = [], 0
    for leaf in leaves:
        out.append(jnp.reshape(x[i : i + leaf.size], leaf.shape))
        i += leaf.size
    return jax.tree.unflatten(treedef, out)


def se_dict(layout, sd) -> dict:
    """Standard errors `sd` (natural units, in `layout` order) keyed by docs/model.md field names."""
    se, i = {}, 0
    for name, n in layout:
        seg = sd[i : i + n]
        i += n
        if name in _VECTORS:
            se[_FIELD_NAME[name]] = [float(x) for x in seg]
        elif name == "recruitment":
            se["recruitment.u"] = [0.0] + [float(x) for x in seg] + [0.0]
        else:
            se[name] = float(seg[0])
    return se
