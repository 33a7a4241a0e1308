"""Gradient fit of the muscle model to an experiment.

One loss over all trials: the trials are padded to a common length with a
mask and simulated together (the scan runs over time with the trials as a
batch axis), so one evaluation is one `lax.scan`, never a Python loop over
trials or samples.

**Methods.**
- ``"teacher"`` (default, the paper's): the torque of every trial is
  predicted from its *recorded* angles with the imposed model (MODEL.md,
  "Stability": load trials are treated like imposed ones). Stable for every
  load. Residuals ``(M_model - M_recorded)/M_scale`` with ``M_scale`` the
  largest recorded |torque|.
- ``"output_error"``: load trials are simulated freely on the continuous
  plant (`ContinuousPlant`, the trial's `n_sub`) and both torque and angle
  are compared (angle residuals divided by the sd of the recorded load-trial
  angles); isometric and imposed trials as in ``"teacher"``.

**Parameters and constraints.** Any subset of `FREE_NAMES` is free, the rest
fixed: a bool filter spec over a pytree of *unconstrained* values,
``eqx.partition``/``eqx.combine`` inside the loss. The constraints are
reparameterisations resolved inside the loss, never clipping: ``a`` and
``h1`` through a sigmoid (0 < . < 1), ``tau_s`` and ``C_p`` through exp,
``f_angle`` knots through exp (> 0), ``thr`` through softplus (>= 0), the
recruitment knots as ``u = [0, cumsum(softmax(z))]`` (monotone from 0 to 1);
``h2``, ``h3`` and ``M_p0`` are free reals (scaled to order one).

**The threshold (dynamic factor, teacher forcing).** The switch at ``thr``
makes the exact least-squares loss piecewise constant in ``thr``: it changes
only when ``thr`` crosses a recorded velocity. The fit searches it
globally: every gap between distinct recorded velocities is a candidate. A
coarse pass fits the other parameters by Levenberg-Marquardt at 32
candidates spread geometrically over the recorded velocities (twice, the
second from the best point of the first), a fine pass at every gap around
the two best, and the four best gaps are polished to convergence; every
pass is one vmapped program (`newton.damped_newton`).

**Angle noise: errors in variables.** Recorded angles are measurements:
their noise makes the velocities (4) noisy, and near ``thr`` a sample takes
the wrong branch and resets the recovery clock for the rest of its trial.
When the load trials' angle noise (estimated from the angles, or
`angle_noise_deg`) is not zero, the fit maximises the likelihood of
`likelihood.branch_log_contributions`, which sums over every branch history
(a forward recursion over the recovery clock) with each sample's
probability of the upper branch from an empirical-Bayes prior of the true
velocities. That likelihood is smooth in ``thr``; its maximum (damped
Newton with the outer-product curvature, from the least-squares fit) gives
every parameter, thr included, and its exact Hessian the standard errors.
``thr_interval_deg_per_s`` is then a 95 % likelihood-ratio interval along
the profile ridge (never narrower than the gap holding thr); without noise
it is that gap, and thr has no standard error.

**Optimiser.** Teacher-forcing fits of the dynamic factor with thr free
use the second-order loop of `newton` (tens of iterations). Other fits
(thr fixed, two_line, output error) use optax L-BFGS with a zoom line
search. The whole step (value, gradient, update, apply) runs inside one
`eqx.filter_jit`, a `lax.while_loop` of up to `chunk` steps, with the data,
the fixed parameters and the temperature passed as arguments: a second fit
of same-shaped data compiles nothing. A run stops when the gradient norm
in the unconstrained coordinates is below `gtol`, or when an iteration
lowers the loss by less than ``ftol*|loss|`` (the line search found nothing
better), or after `max_iter` steps; a fit that stops on a stall with a
large gradient or on the step limit is reported ``converged=False``. The
two_line factor's ``max`` of lines is smoothed during an anneal
(``T*0.01`` in factor units); the reported fit, its loss and standard
errors use the exact model.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import sys
import time
from collections.abc import Iterable
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import optax.tree_utils as otu
from jax import Array

from ..experiment import Experiment
from ..io import InputError
from ..load import SecondOrderLoad
from ..params import Dynamic, FAngle, MuscleParams, Passive, Recruitment, TwoLine
from ..plant import ContinuousPlant
from ..simulate import previous_inputs
from . import newton, uncertainty
from .likelihood import branch_log_contributions, velocity_prior

__all__ = [
    "FREE_NAMES",
    "FitData",
    "LoadData",
    "FitResult",
    "fit",
    "pack_experiment",
    "pack_load_trials",
    "residuals",
    "loss",
    "convert_velocity",
    "velocity_gap",
    "recorded_velocities",
    "teacher_torque",
]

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
_APPLIES = {
    "dynamic": {"a", "tau_s", "h1", "h2_s_per_deg", "thr_deg_per_s", "M_p0_Nm", "C_p_deg_per_Nm", "f_angle", "recruitment"},
    "two_line": {"a", "h1", "h2_s_per_deg", "h3_s_per_deg", "M_p0_Nm", "C_p_deg_per_Nm", "f_angle", "recruitment"},
}
MIN_SAMPLES = 3  # a trial needs two velocities (4) and a torque to say anything
# Scales that bring the free reals to order one for L-BFGS's first steps.
_SCALE_H = 0.01  # s/deg
_SCALE_MP0 = 0.1  # N*m
_SCALE_THR = 10.0  # deg/s
# Smooth-max temperature of the two-line factor per deg/s of surrogate temperature.
_TWO_LINE_FV_PER_DEG_S = 0.01
_ANNEAL_GTOL = 1e-7
_ANNEAL_MAX_ITER = 200


# --------------------------------------------------------------------------- data


class FitData(eqx.Module):
    """The trials of an experiment as padded arrays (teacher forcing).

    **Fields** (B trials, padded to N samples):
    - `angle_deg`, `torque_Nm`, `stim`: shape `(B, N)`; `stim` is the pulse
      width (us) where `stim_is_pw`, else the recruitment u.
    - `stim_is_pw`: shape `(B,)` bool.
    - `mask`: shape `(B, N)`, 1 for samples that enter the loss.
    - `torque_scale_Nm`: scalar, the residuals' divisor.
    """

    angle_deg: Array
    torque_Nm: Array
    stim: Array
    stim_is_pw: Array
    mask: Array
    torque_scale_Nm: Array

    @property
    def n_valid(self) -> Array:
        return jnp.sum(self.mask)


class LoadData(eqx.Module):
    """Load trials for output-error fitting: as `FitData` plus the stacked
    loads (a `SecondOrderLoad` with leaves of shape `(L,)`), the torque
    residuals' divisor `torque_scale_Nm` (the whole experiment's) and the
    angle residuals' `angle_scale_deg`. `n_sub` (static) is the plant's."""

    angle_deg: Array
    torque_Nm: Array
    stim: Array
    stim_is_pw: Array
    mask: Array
    loads: SecondOrderLoad
    torque_scale_Nm: Array
    angle_scale_deg: Array
    n_sub: int = eqx.field(static=True, default=10)


def _fill_nan(x: np.ndarray) -> np.ndarray:
    bad = ~np.isfinite(x)
    if not bad.any():
        return x
    k = np.arange(x.size)
    if bad.all():
        return np.zeros_like(x)
    return np.interp(k, k[~bad], x[~bad])


def _trial_arrays(trial, drop_nan: bool, source: str):
    angle = np.asarray(trial.angle_deg, float)
    torque = np.asarray(trial.torque_Nm, float)
    is_pw = trial.pulse_width_us is not None
    stim = np.asarray(trial.pulse_width_us if is_pw else trial.u, float)
    n = angle.shape[0]
    if n < MIN_SAMPLES:
        raise InputError(f"{source}trial {trial.name!r}: {n} samples; the fit needs at least {MIN_SAMPLES}")
    mask = np.ones(n)
    cols = (("angle_deg", angle), ("torque_Nm", torque), ("pulse_width_us" if is_pw else "u", stim))
    for col, x in cols:
        bad = np.nonzero(~np.isfinite(x))[0]
        if bad.size and not drop_nan:
            raise InputError(
                f"{source}trial {trial.name!r}: row {int(bad[0]) + 2} (sample {int(bad[0])}), column {col}: "
                f"{x[bad[0]]} (NaN or missing); use --drop-nan (drop_nan=True) to mask such samples"
            )
        if bad.size:
            mask[bad] = 0.0
            if col == "angle_deg":
                mask[np.minimum(bad + 1, n - 1)] = 0.0  # the velocity (4) there used the bad sample
            elif col != "torque_Nm":
                # the stimulation reaches the torque from the next sample on (A_{k+1}); its
                # effect decays as a^j, so three samples cover it to a^3 ~ 1 %
                for j in (1, 2, 3):
                    mask[np.minimum(bad + j, n - 1)] = 0.0
    angle, torque, stim = _fill_nan(angle), np.where(np.isfinite(torque), torque, 0.0), _fill_nan(stim)
    if mask.sum() < 1:
        raise InputError(f"{source}trial {trial.name!r}: no valid samples left after masking NaN")
    return angle, torque, stim, is_pw, mask


def _pad(rows, n, value=0.0):
    out = np.full((len(rows), n), value)
    for i, r in enumerate(rows):
        out[i, : r.shape[0]] = r
    return out


def _pad_edge(rows, n):
    # Padding repeats the last value: the padded samples are masked, and a
    # constant angle keeps the padded velocities at 0 (no spurious switches).
    out = np.empty((len(rows), n))
    for i, r in enumerate(rows):
        out[i, : r.shape[0]] = r
        out[i, r.shape[0] :] = r[-1]
    return out


def _check_x64():
    if not jax.config.jax_enable_x64:
        raise RuntimeError("the fit needs float64: call jax.config.update('jax_enable_x64', True) first")


def pack_experiment(experiment: Experiment, *, drop_nan: bool = False, trials=None, source: str = "") -> FitData:
    """Pad the trials of an experiment into one [`FitData`][] (teacher forcing).

    **Arguments:**
    - `experiment`: an `Experiment`.
    - `drop_nan`: mask NaN samples instead of raising `InputError` (an angle
      NaN also masks the next sample, whose velocity used it; a stimulation
      NaN the next three).
    - `trials`: optionally a subset of the trials (default all).

    Raises `InputError` for NaN samples (naming trial, row and column) and
    for trials shorter than `MIN_SAMPLES`.
    """
    _check_x64()
    trials = experiment.trials if trials is None else trials
    if not trials:
        raise InputError(f"{source}no trials to fit")
    packed = [_trial_arrays(t, drop_nan, source) for t in trials]
    n = max(p[0].shape[0] for p in packed)
    angle = _pad_edge([p[0] for p in packed], n)
    torque = _pad([p[1] for p in packed], n)
    stim = _pad_edge([p[2] for p in packed], n)
    mask = _pad([p[4] for p in packed], n)
    valid_torque = np.abs(torque[mask > 0])
    scale = float(valid_torque.max()) if valid_torque.size else 1.0
    if not scale > 0:
        scale = 1.0
    return FitData(
        jnp.asarray(angle),
        jnp.asarray(torque),
        jnp.asarray(stim),
        jnp.asarray([p[3] for p in packed]),
        jnp.asarray(mask),
        jnp.asarray(scale),
    )


def pack_load_trials(
    experiment: Experiment, *, drop_nan: bool = False, torque_scale_Nm=None, source: str = ""
) -> LoadData | None:
    """The load trials of an experiment as [`LoadData`][] (output error), or None."""
    _check_x64()
    trials = experiment.by_protocol("load")
    if not trials:
        return None
    loads, n_subs = [], set()
    for t in trials:
        load = t.load_model()
        if not isinstance(load, SecondOrderLoad):
            raise InputError(
                f"{source}trial {t.name!r}: output-error fitting needs a continuous load "
                "(C, zeta, f_n or I, B, C), not l1, l2, l3"
            )
        loads.append(SecondOrderLoad(load.I_Nm_s2_per_deg, load.B_Nm_s_per_deg, load.C_deg_per_Nm, load.phi_nom_deg))
        n_subs.add(int((t.plant or {}).get("n_sub", 10)))
    if len(n_subs) > 1:
        raise InputError(f"{source}load trials use different n_sub {sorted(n_subs)}; output-error fitting needs one")
    data = pack_experiment(experiment, drop_nan=drop_nan, trials=trials, source=source)
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *loads)
    ang = np.asarray(data.angle_deg)[np.asarray(data.mask) > 0]
    angle_scale = float(np.std(ang)) if ang.size > 1 and np.std(ang) > 0 else 1.0
    scale = data.torque_scale_Nm if torque_scale_Nm is None else jnp.asarray(torque_scale_Nm)
    return LoadData(
        data.angle_deg,
        data.torque_Nm,
        data.stim,
        data.stim_is_pw,
        data.mask,
        stacked,
        scale,
        jnp.asarray(angle_scale),
        n_subs.pop(),
    )


# --------------------------------------------------------------------------- the model along recorded angles


def _smax(x: Array, y: Array, temp: Array) -> Array:
    """``max(x, y)``, or the smooth ``max + temp*log1p(exp(-|x-y|/temp))``."""
    smooth = temp > 0
    safe = jnp.where(smooth, temp, 1.0)
    m = jnp.maximum(x, y)
    return jnp.where(smooth, m + safe * jnp.log1p(jnp.exp(-jnp.abs(x - y) / safe)), m)


def _stimulus_u(params: MuscleParams, stim: Array, stim_is_pw: Array) -> Array:
    return jnp.where(stim_is_pw[:, None], params.recruitment(stim), stim)


def teacher_torque(params: MuscleParams, angle_deg: Array, u: Array, temp=0.0) -> tuple[Array, Array]:
    """Torque (N*m) of the imposed model along recorded angles, batched.

    **Arguments:** `angle_deg`, `u` of shape `(B, N)`; `temp` (deg/s) the
    two_line factor's smoothing temperature (0: the exact model, equal to
    `simulate_imposed`; the dynamic factor is always exact).

    **Returns:** ``(torque_Nm, velocity_deg_per_s)``, both `(B, N)`.
    """
    temp = jnp.asarray(temp)
    T = params.T_sp_s
    a = params.a
    zero = jnp.zeros_like(angle_deg[:, :1])
    v = jnp.concatenate([zero, jnp.diff(angle_deg, axis=1)], axis=1) / T
    fvel = params.f_velocity
    u_prev = previous_inputs(u)

    if isinstance(fvel, Dynamic):
        # the model's own factor (params.Dynamic), state E = exp(-s/tau); no surrogate:
        # thr is searched over gaps and, with angle noise, through `likelihood`

        def body(carry, x):
            A1, A2, E = carry
            up, vk = x
            A = params.activation_step(A1, A2, up)
            fv, E = fvel(vk, E, T)
            return (A, A1, E), (A, fv)

        zero = jnp.zeros(angle_deg.shape[0], angle_deg.dtype)
        _, (A, fv) = jax.lax.scan(body, (zero, zero, zero), (u_prev.T, v.T))  # A = 0 and s = +inf (E = 0) at rest
        A, fv = A.T, fv.T
    elif isinstance(fvel, TwoLine):

        def body(carry, up):
            A = 2.0 * a * carry[0] - a * a * carry[1] + (1.0 - a) ** 2 * up
            return jnp.stack([A, carry[0]]), A

        init = jnp.zeros((2, angle_deg.shape[0]), angle_deg.dtype)
        _, A = jax.lax.scan(body, init, u_prev.T)
        A = A.T
        t_fv = temp * _TWO_LINE_FV_PER_DEG_S
        line = jnp.maximum(_smax(1.0 - fvel.h3_s_per_deg * v, fvel.h1 - fvel.h2_s_per_deg * v, t_fv), 0.0)
        fv = jnp.where(v <= 0.0, 1.0, line)
    else:
        raise ValueError(f"the gradient fit supports the dynamic and two_line velocity factors, not {type(fvel).__name__}")
    torque = A * params.f_angle(angle_deg) * fv + params.passive(angle_deg)
    return torque, v


def _output_error_residuals(params: MuscleParams, data: LoadData) -> Array:
    plant = ContinuousPlant(data.n_sub)
    u = _stimulus_u(params, data.stim, data.stim_is_pw)
    params = params.with_hinges()

    def one(load, u_trial):
        state = plant.init(params, load)

        def body(st, up):
            return plant.step(params, load, st, up)

        _, out = jax.lax.scan(body, state, previous_inputs(u_trial))
        return out.torque_Nm, out.angle_deg

    torque, angle = jax.vmap(one)(data.loads, u)
    rt = data.mask * (torque - data.torque_Nm) / data.torque_scale_Nm
    ra = data.mask * (angle - data.angle_deg) / data.angle_scale_deg
    return jnp.concatenate([rt, ra], axis=1)


def residuals(params: MuscleParams, data: FitData, temp=0.0, load_data: LoadData | None = None) -> Array:
    """Normalised residuals ``mask*(M_model - M_recorded)/M_scale``, shape `(B, N)`
    (teacher forcing; with `load_data`, output-error residuals of the load
    trials, torque and angle, are appended as `(L, 2N')` flattened after)."""
    u = _stimulus_u(params, data.stim, data.stim_is_pw)
    torque, _ = teacher_torque(params, data.angle_deg, u, temp)
    r = data.mask * (torque - data.torque_Nm) / data.torque_scale_Nm
    if load_data is None:
        return r
    return jnp.concatenate([r.ravel(), _output_error_residuals(params, load_data).ravel()])


def _n_valid(data: FitData, load_data) -> Array:
    n = data.n_valid
    if load_data is not None:
        n = n + 2.0 * jnp.sum(load_data.mask)
    return n


def loss(params: MuscleParams, data: FitData, temp=0.0, load_data: LoadData | None = None) -> Array:
    """Mean squared normalised residual (dimensionless)."""
    r = residuals(params, data, temp, load_data)
    return jnp.sum(r**2) / _n_valid(data, load_data)


# --------------------------------------------------------------------------- parameterisation


def _logit(x):
    return jnp.log(x) - jnp.log1p(-x)


def _inv_softplus(x):
    x = jnp.asarray(x)
    return jnp.where(x > 30.0, x, jnp.log(jnp.expm1(jnp.maximum(x, 1e-12))))


def _to_raw(p: MuscleParams) -> MuscleParams:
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


def _from_raw(r: MuscleParams) -> MuscleParams:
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
_to_raw_jit = eqx.filter_jit(_to_raw)
_from_raw_jit = eqx.filter_jit(_from_raw)


_LEAF = {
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


def _filter_spec(params: MuscleParams, free: frozenset) -> MuscleParams:
    spec = jax.tree.map(lambda _: False, params)
    for name in free:
        spec = eqx.tree_at(_LEAF[name], spec, True)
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


def _as_float64(params: MuscleParams) -> MuscleParams:
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), params)


def _strong(tree):
    """Every array leaf with a fixed (not weak) dtype: a weak-typed leaf is a
    different signature for `filter_jit`, i.e. a recompilation."""
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.result_type(x)) if eqx.is_array(x) else x, tree)


# --------------------------------------------------------------------------- natural-unit vector (standard errors)


def _natural_layout(params: MuscleParams, free: Iterable[str]) -> list[tuple[str, int]]:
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


def _natural_vector(params, layout):
    parts = []
    for name, _n in layout:
        x = _LEAF[name](params)
        parts.append(x[1:-1] if name == "recruitment" else jnp.reshape(x, (-1,)))
    return jnp.concatenate(parts) if parts else jnp.zeros(0)


def _set_natural(params, layout, theta):
    i = 0
    for name, n in layout:
        seg = theta[i : i + n]
        i += n
        if name == "recruitment":
            u = params.recruitment.u
            seg = jnp.concatenate([u[:1], seg, u[-1:]])
        elif name != "f_angle":
            seg = seg[0]
        params = eqx.tree_at(_LEAF[name], params, seg)
    return params


def _labels(layout):
    out = []
    for name, n in layout:
        if name == "f_angle":
            out += [f"f_angle.torque_Nm[{i}]" for i in range(n)]
        elif name == "recruitment":
            out += [f"recruitment.u[{i + 1}]" for i in range(n)]
        else:
            out.append(name)
    return out


# --------------------------------------------------------------------------- optimiser


@functools.lru_cache(maxsize=8)
def _lbfgs(memory_size: int = 20) -> optax.GradientTransformationExtraArgs:
    # Cached so the same object (a static argument of the jitted run) is reused: no recompile.
    return optax.lbfgs(memory_size=memory_size, linesearch=optax.scale_by_zoom_linesearch(max_linesearch_steps=40))


def _value_fn(free, *, fixed, data, temp, load_data):
    return loss(_from_raw(eqx.combine(free, fixed)), data, temp, load_data)


@eqx.filter_jit
def _lbfgs_run(free, opt_state, fixed, data, load_data, temp, max_steps, gtol, ftol, optimizer):
    """Up to `max_steps` L-BFGS steps in one compiled `while_loop`.

    **Returns:** ``(free, opt_state, steps, loss, grad_norm, stalled,
    evaluations)``; evaluations counts the value-and-gradient evaluations
    (one per step plus the line search's trial points).
    """
    vag = optax.value_and_grad_from_state(_value_fn)
    kw = dict(fixed=fixed, data=data, temp=temp, load_data=load_data)

    def step(carry):
        free, state, k, f, g, stalled, n_eval = carry
        value, grad = vag(free, state=state, **kw)
        updates, state = optimizer.update(grad, state, free, value=value, grad=grad, value_fn=_value_fn, **kw)
        free = optax.apply_updates(free, updates)
        f_new = otu.tree_get(state, "value")
        g_new = otu.tree_norm(otu.tree_get(state, "grad"))
        stalled = jnp.abs(value - f_new) <= ftol * jnp.abs(f_new)
        n_eval = n_eval + 1 + otu.tree_get(state, "num_linesearch_steps").astype(n_eval.dtype)
        return free, state, k + 1, f_new, g_new, stalled, n_eval

    def cond(carry):
        _, _, k, f, g, stalled, _ = carry
        return (k < max_steps) & (g > gtol) & ~stalled & ~jnp.isnan(f)

    # (inf, inf) only opens the loop; the first step evaluates the loss itself.
    inf = jnp.asarray(jnp.inf, jnp.float64)
    zero = jnp.zeros((), max_steps.dtype)
    init = (free, opt_state, zero, inf, inf, jnp.asarray(False), zero)
    return jax.lax.while_loop(cond, step, init)


@eqx.filter_jit
def _loss_exact(params, data, load_data):
    return loss(params, data, 0.0, load_data)


@eqx.filter_jit
def _jacobians(params, data, load_data, theta, layout):
    """Residuals, their Jacobian in natural units and the two diagonals of
    ``dr/dphi`` (teacher trials), all at the exact model."""
    layout = list(layout)

    def r_of(th):
        return residuals(_set_natural(params, layout, th), data, 0.0, load_data)

    r = r_of(theta)
    J = jax.jacfwd(r_of)(theta)

    def r_of_angle(angle):
        return residuals(params, eqx.tree_at(lambda d: d.angle_deg, data, angle))

    N = data.angle_deg.shape[1]
    even = jnp.broadcast_to((jnp.arange(N) % 2 == 0).astype(data.angle_deg.dtype), data.angle_deg.shape)
    _, t_even = jax.jvp(r_of_angle, (data.angle_deg,), (even,))
    _, t_odd = jax.jvp(r_of_angle, (data.angle_deg,), (1.0 - even,))
    # r_k depends on phi_k and phi_{k-1} only: split the two diagonals by parity.
    is_even = even > 0
    d0 = jnp.where(is_even, t_even, t_odd)
    d1 = jnp.where(is_even, t_odd, t_even)
    return r, J, d0, d1


# --------------------------------------------------------------------------- result


@dataclasses.dataclass(frozen=True)
class FitResult:
    """The outcome of [`fit`][].

    **Fields:**
    - `params`: the fitted `MuscleParams` (finite; the start if the fit diverged).
    - `loss`: final mean squared normalised residual (exact model).
    - `iterations`: L-BFGS steps over all phases and starts.
    - `evaluations`: loss-and-gradient evaluations (steps and line-search points).
    - `converged`: whether the last phase met its tolerance.
    - `standard_errors`: keyed by MODEL.md field names; curves
      (``"f_angle.torque_Nm"``, ``"recruitment.u"``) as lists. None where
      the data do not identify the parameter.
    - `thr_interval_deg_per_s`: ``(lo, hi)``, the gap between recorded
      velocities that holds the fitted thr (teacher forcing, thr free), else None.
    - `correlation`: the correlation matrix, labels in `correlation_labels`.
    - `warnings`: messages (strong correlations, unidentifiable parameters,
      divergence).
    - `message`: one line on how the fit ended.
    - `covariance`: the full [`uncertainty.Covariance`][], or None.
    """

    params: MuscleParams
    loss: float
    iterations: int
    evaluations: int
    converged: bool
    standard_errors: dict
    thr_interval_deg_per_s: tuple[float, float | None] | None
    correlation: np.ndarray
    correlation_labels: tuple[str, ...]
    warnings: tuple[str, ...]
    message: str
    method: str = "teacher"
    covariance: uncertainty.Covariance | None = None

    def fit_block(self) -> dict:
        """MODEL.md's ``"fit"`` object (JSON-ready: no NaN, no inf)."""

        def num(x):
            return float(x) if x is not None and math.isfinite(float(x)) else None

        se = {}
        for k, v in self.standard_errors.items():
            se[k] = [num(x) for x in v] if isinstance(v, list) else num(v)
        block = {
            "method": "gradient",
            "objective": self.method,
            "loss": num(self.loss),
            "iterations": int(self.iterations),
            "evaluations": int(self.evaluations),
            "converged": bool(self.converged),
            "standard_errors": se,
        }
        if self.thr_interval_deg_per_s is not None:
            lo, hi = self.thr_interval_deg_per_s
            block["thr_interval_deg_per_s"] = [num(lo), num(hi)]
        if self.warnings:
            block["warnings"] = list(self.warnings)
        block["message"] = self.message
        return block


def recorded_velocities(data: FitData, T_sp_s: float) -> np.ndarray:
    """The velocities (4) ``(phi_k - phi_{k-1})/T_sp`` (deg/s) of every sample
    in the loss (``v_0 = 0``), flattened: shape `(n_valid,)`."""
    angle = np.asarray(data.angle_deg)
    v = np.concatenate([np.zeros_like(angle[:, :1]), np.diff(angle, axis=1)], axis=1) / float(T_sp_s)
    return v[np.asarray(data.mask) > 0]


def velocity_gap(velocities: np.ndarray, thr: float) -> tuple[float, float | None]:
    """The gap ``[lo, hi)`` of recorded velocities that holds `thr`: ``lo`` the
    largest velocity <= thr, ``hi`` the smallest > thr (None if none)."""
    v = np.asarray(velocities, float)
    below, above = v[v <= thr], v[v > thr]
    lo = float(below.max()) if below.size else -math.inf
    hi = float(above.min()) if above.size else None
    return lo, hi


# --------------------------------------------------------------------------- the fit


class _Progress:
    """Progress on stderr (fits longer than a second) and the count of
    value-and-gradient evaluations of one `fit` call (one object per call,
    so concurrent fits do not share it)."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.t0 = time.perf_counter()
        self.shown = False
        self.evaluations = 0

    def __call__(self, phase: str, it: int, value: float, gnorm: float):
        if self.quiet:
            return
        if time.perf_counter() - self.t0 > 1.0:
            self.shown = True
            print(f"fit: {phase:<18s} iteration {it:5d}  loss {value:.6e}  |grad| {gnorm:.2e}", file=sys.stderr, flush=True)

    def done(self, msg: str):
        if self.shown and not self.quiet:
            print(f"fit: {msg} ({time.perf_counter() - self.t0:.1f} s)", file=sys.stderr, flush=True)


def _resolve_free(free, velocity: str, data: FitData) -> frozenset:
    if free is None:
        chosen = set(_APPLIES[velocity])
    else:
        chosen = set([free] if isinstance(free, str) else free)
        unknown = sorted(chosen - set(FREE_NAMES))
        if unknown:
            raise InputError(f"unknown free parameter(s) {', '.join(unknown)}; choose from {', '.join(FREE_NAMES)}")
        chosen &= _APPLIES[velocity]
    if not bool(np.any(np.asarray(data.stim_is_pw))):
        chosen.discard("recruitment")  # no pulse widths recorded: the curve is never used
    if not chosen:
        raise InputError(f"no free parameter applies to the {velocity} model")
    return frozenset(chosen)


def _run_phase(raw, spec, data, load_data, temp, *, max_iter, gtol, ftol, chunk, memory_size, progress, phase):
    free, fixed = eqx.partition(_strong(raw), spec)
    opt = _lbfgs(memory_size)
    state = _strong(opt.init(free))
    total, last_good, f, g, stalled = 0, free, math.inf, math.inf, False
    temp = jnp.asarray(temp, jnp.float64)
    gtol_a, ftol_a = jnp.asarray(gtol, jnp.float64), jnp.asarray(ftol, jnp.float64)
    while total < max_iter:
        steps = min(chunk, max_iter - total)
        free_new, state, k, f_j, g_j, st_j, n_j = _lbfgs_run(
            free, state, fixed, data, load_data, temp, jnp.asarray(steps, jnp.int64), gtol_a, ftol_a, opt
        )
        free_new, state = _strong(free_new), _strong(state)
        total += int(k)
        progress.evaluations += int(n_j)
        f, g, stalled = float(f_j), float(g_j), bool(st_j)
        finite = math.isfinite(f) and all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(free_new))
        if not finite:
            return eqx.combine(last_good, fixed), total, f, g, "diverged"
        free = last_good = free_new
        progress(phase, total, f, g)
        if g <= gtol:
            return eqx.combine(free, fixed), total, f, g, "gtol"
        if stalled or int(k) < steps:
            return eqx.combine(free, fixed), total, f, g, "stalled"
    return eqx.combine(free, fixed), total, f, g, "max_iter"


def _fit_one(raw0, spec, data, load_data, *, anneal, opts, progress):
    """One start: the anneal (two_line's smoothed max), then the exact model."""
    raw, iters = raw0, 0
    # the anneal phases only bring the fit near the optimum: a loose tolerance there
    loose = dict(opts, gtol=max(opts["gtol"], _ANNEAL_GTOL), max_iter=min(opts["max_iter"], _ANNEAL_MAX_ITER))
    for temp in anneal:
        raw, k, f, g, how = _run_phase(raw, spec, data, load_data, temp, progress=progress, phase=f"anneal T={temp:.3g}", **loose)
        iters += k
        if how == "diverged":
            return raw, iters, f, g, how
    raw, k, f, g, how = _run_phase(raw, spec, data, load_data, 0.0, progress=progress, phase="exact", **opts)
    return raw, iters + k, f, g, how


def fit(
    experiment: Experiment,
    init: MuscleParams | None = None,
    *,
    velocity: Literal["dynamic", "two_line"] = "dynamic",
    free: Iterable[str] | None = None,
    method: Literal["teacher", "output_error"] = "teacher",
    drop_nan: bool = False,
    angle_noise_deg: float | None = None,
    n_starts: int = 1,
    seed: int = 0,
    max_iter: int = 3000,
    gtol: float = 1e-10,
    ftol: float = 1e-13,
    anneal: tuple[float, ...] | None = None,
    chunk: int = 100,
    memory_size: int = 20,
    quiet: bool = False,
) -> FitResult:
    """Fit the model to every trial of an experiment by gradient (L-BFGS).

    **Arguments:**
    - `experiment`: an `Experiment` (e.g. `io.read_experiment`).
    - `init`: the start; default the classical procedure's estimate
      (`identify.classical.classical_fit`). Its velocity factor is converted
      to `velocity` if it is of the other kind (`convert_velocity`).
    - `velocity`: ``"dynamic"`` (eq. 19, the default) or ``"two_line"``.
    - `free`: names from `FREE_NAMES` (default all that apply to `velocity`:
      h3 is not used by the dynamic factor, tau and thr not by two_line).
    - `method`: ``"teacher"`` (torque from the recorded angles) or
      ``"output_error"`` (load trials simulated on the continuous plant; no
      surrogate for thr there: it is fitted as an ordinary parameter).
    - `drop_nan`: mask NaN samples instead of raising `InputError`.
    - `angle_noise_deg`: sd (deg) of the noise of the recorded (load-trial)
      angles, used by the errors-in-variables likelihood and the error bars;
      None takes the experiment's own `angle_noise_deg` (recorded by an
      import from a rig, `diffmuscle.recording`) or, where it has none,
      estimates it from the angles (`uncertainty.estimate_angle_noise_deg`);
      0 says they are exact (teacher least squares).
    - `n_starts`: starts; the first is `init`, the others perturb its
      unconstrained values by N(0, 0.3^2) (seeded by `seed`); the lowest loss wins.
    - `max_iter`, `gtol`, `ftol`, `chunk`, `memory_size`: per phase, see the
      module docstring ("Optimiser").
    - `anneal`: the two_line factor's smoothing temperatures (deg/s),
      default ``(2, 0.5, 0.1)`` (none for the dynamic factor).
    - `quiet`: no progress on stderr (shown only for fits longer than 1 s).

    **Returns:** a [`FitResult`][].

    ```python
    result = fit(experiment, init, velocity="dynamic")
    io.write_params("fit.json", result.params, fit=result.fit_block())
    ```
    """
    _check_x64()
    if velocity not in _APPLIES:
        raise InputError(f"velocity must be dynamic or two_line, got {velocity!r}")
    if method not in ("teacher", "output_error"):
        raise InputError(f"method must be teacher or output_error, got {method!r}")
    if angle_noise_deg is None:
        angle_noise_deg = experiment.angle_noise_deg
    data = pack_experiment(experiment, drop_nan=drop_nan)
    load_data = None
    if method == "output_error":
        load_data = pack_load_trials(experiment, drop_nan=drop_nan, torque_scale_Nm=data.torque_scale_Nm)
        teacher_trials = [t for t in experiment.trials if t.protocol != "load"]
        if load_data is not None and teacher_trials:
            data = pack_experiment(experiment, drop_nan=drop_nan, trials=teacher_trials)
            data = eqx.tree_at(lambda d: d.torque_scale_Nm, data, load_data.torque_scale_Nm)
        elif load_data is not None:
            # only load trials: a zero-mask teacher block keeps one code path
            data = eqx.tree_at(lambda d: d.mask, pack_experiment(experiment, drop_nan=drop_nan), lambda m: 0.0 * m)
    free_set = _resolve_free(free, velocity, data)
    if init is None:
        from .classical import classical_fit  # the paper's procedure (issue 3, the other half)

        init = classical_fit(experiment, velocity=velocity, allow_missing=True, drop_nan=drop_nan).params
    if not np.isclose(float(init.T_sp_s), experiment.T_sp_s, rtol=0, atol=1e-12):
        raise InputError(f"T_sp_s disagrees: start {float(init.T_sp_s)} s, experiment {experiment.T_sp_s} s")
    init = _as_float64(convert_velocity(init, velocity))
    progress = _Progress(quiet)

    thr_free = method == "teacher" and "thr_deg_per_s" in free_set
    if anneal is None:
        anneal = (2.0, 0.5, 0.1) if velocity == "two_line" and method == "teacher" else ()
    if method == "output_error":
        anneal = ()
    v_rec = recorded_velocities(data, experiment.T_sp_s)
    opts = dict(max_iter=max_iter, gtol=gtol, ftol=ftol, chunk=chunk, memory_size=memory_size)

    if thr_free and velocity == "dynamic":
        return _fit_dynamic_teacher(experiment, init, data, free_set, v_rec, angle_noise_deg, progress, n_starts, seed)
    raw0 = _to_raw_jit(init)
    spec = _filter_spec(raw0, free_set)
    rng = np.random.default_rng(seed)
    best = None
    total_iters = 0
    for start in range(max(1, int(n_starts))):
        if start == 0:
            raw_s = raw0
        else:
            free_part, fixed_part = eqx.partition(raw0, spec)
            free_part = jax.tree.map(lambda x: x + 0.3 * jnp.asarray(rng.standard_normal(np.shape(x))), free_part)
            raw_s = eqx.combine(free_part, fixed_part)
        raw, iters, f, g, how = _fit_one(raw_s, spec, data, load_data, anneal=anneal, opts=opts, progress=progress)
        total_iters += iters
        params = _from_raw_jit(raw)
        f_exact = float(_loss_exact(params, data, load_data))
        if not math.isfinite(f_exact):
            how = "diverged"
        if best is None or (how != "diverged" and (best[3] == "diverged" or f_exact < best[1])):
            best = (params, f_exact, g, how)
    params, f_final, g_final, how = best
    warnings_out = []
    if how == "diverged":
        params = init
        f_final = float(_loss_exact(init, data, load_data))
        warnings_out.append("the fit diverged (non-finite loss or parameters); the start is returned unchanged")
    converged = how in ("gtol", "stalled") and math.isfinite(f_final)
    if how == "stalled" and g_final > 1e3 * gtol * max(1.0, f_final) and g_final > 1e-6:
        converged = False
    message = {
        "gtol": f"converged: gradient norm {g_final:.2e} <= gtol {gtol:g}",
        "stalled": f"stopped: relative loss decrease below ftol {ftol:g} (gradient norm {g_final:.2e})",
        "max_iter": f"not converged: max_iter {max_iter} reached (gradient norm {g_final:.2e})",
        "diverged": "diverged: non-finite loss; start returned",
    }[how]
    progress.done(message)

    thr_interval = None  # thr is free only in the dynamic teacher fit, returned above

    if how == "diverged" or not math.isfinite(f_final):
        # no error bars around a start the fit could not leave
        se, corr, labels, cov = {}, np.zeros((0, 0)), [], None
    else:
        se, corr, labels, cov = _standard_errors(params, data, load_data, free_set, experiment, angle_noise_deg, warnings_out)
    return FitResult(
        params=params,
        loss=f_final,
        iterations=total_iters,
        evaluations=progress.evaluations,
        converged=bool(converged),
        standard_errors=se,
        thr_interval_deg_per_s=thr_interval,
        correlation=corr,
        correlation_labels=tuple(labels),
        warnings=tuple(warnings_out),
        message=message,
        method=method,
        covariance=cov,
    )


def _teacher_trials(experiment, load_data):
    return experiment.trials if load_data is None else [t for t in experiment.trials if t.protocol != "load"]


def _standard_errors(params, data, load_data, free_set, experiment, angle_noise_deg, warnings_out):
    layout = _natural_layout(params, free_set)
    labels = _labels(layout)
    if not layout:
        return {}, np.zeros((0, 0)), labels, None
    theta = _natural_vector(params, layout)
    r, J, d0, d1 = _jacobians(params, data, load_data, theta, tuple(layout))
    r, J, d0, d1 = (np.asarray(x) for x in (r, J, d0, d1))
    n_valid = int(round(float(_n_valid(data, load_data))))
    if load_data is None:
        mask = np.asarray(data.mask)
        is_load = np.array([t.protocol == "load" for t in _teacher_trials(experiment, load_data)])
        if angle_noise_deg is None:
            # measured angles (load trials) and motor-set ones (isometric, imposed) separately
            angle = np.asarray(data.angle_deg)
            sigma = np.zeros(is_load.shape)
            for group in (is_load, ~is_load):
                if group.any():
                    sigma[group] = uncertainty.estimate_angle_noise_deg(angle[group], mask[group])
        else:
            sigma = np.full(is_load.shape, float(angle_noise_deg))
        cov = uncertainty.gauss_newton_covariance(
            J, r, labels, n_valid=n_valid, d0=d0 * mask, d1=d1 * mask, sigma_angle_deg=sigma
        )
    else:
        cov = uncertainty.gauss_newton_covariance(J.reshape(1, -1, J.shape[-1]), r.reshape(1, -1), labels, n_valid=n_valid)
    sd = cov.standard_errors
    sd = np.where(cov.identifiable, sd, np.nan)
    for lab, ok in zip(labels, cov.identifiable, strict=False):
        if not ok:
            warnings_out.append(f"parameter {lab} is not identifiable from these data (no standard error)")
    corr = uncertainty.correlation(cov.cov)
    warnings_out.extend(uncertainty.correlation_warnings(corr, labels))

    return _se_dict(layout, sd), corr, labels, cov


# --------------------------------------------------------------------------- global thr, second-order fits, errors in variables
#
# The dynamic factor's thr is searched globally: the exact teacher loss is
# piecewise constant in thr, so a profile over the gaps between recorded
# velocities (every other free parameter re-fitted by Levenberg-Marquardt
# for each candidate, the candidates vmapped) finds the best gap. With angle
# noise the fit then maximises the errors-in-variables likelihood of
# `likelihood.branch_log_likelihood`, where thr is smooth, and its Hessian
# gives the standard errors of every parameter, thr included.

_PROFILE_COARSE = 32  # candidate gaps in the coarse pass (at quantiles of the recorded velocities)
_PROFILE_FINE_MAX = 96  # gaps in the fine pass, around the two best coarse candidates
_THR_MIN_DEG_PER_S = 0.5  # lowest coarse candidate (a lower gap is still reachable in the fine pass)
_PROFILE_ITERS = 8  # Levenberg-Marquardt steps per candidate
_POLISH_ITERS = 200
_POLISH_LANES = 4  # best gaps polished to convergence: neighbouring gaps can tie to a few digits
_NOISE_FREE_DEG = 1e-6  # angle noise below this: the velocities are exact (teacher least squares)
_EXACT_RMS = 1e-7  # normalised rms torque residual below this: noise-free data


def _flatten(tree) -> Array:
    leaves = jax.tree.leaves(tree)
    return jnp.concatenate([jnp.ravel(x) for x in leaves]) if leaves else jnp.zeros(0)


def _unflatten(x: Array, template):
    leaves, treedef = jax.tree.flatten(template)
    out, i = [], 0
    for leaf in leaves:
        out.append(jnp.reshape(x[i : i + leaf.size], leaf.shape))
        i += leaf.size
    return jax.tree.unflatten(treedef, out)


def _params_at(x, template, fixed, thr):
    """The parameter set of flat unconstrained values `x` (the free leaves of
    `template`'s structure) with the threshold set to `thr` (deg/s)."""
    p = _from_raw(eqx.combine(_unflatten(x, template), fixed))
    return eqx.tree_at(_LEAF["thr_deg_per_s"], p, thr)


def _ls_residuals(x, template, fixed, data, thr):
    return residuals(_params_at(x, template, fixed, thr), data).ravel()


def _ls_value(x, template, fixed, data, thr):
    return 0.5 * jnp.sum(_ls_residuals(x, template, fixed, data, thr) ** 2)


@eqx.filter_jit
def _profile_thr(x0s, thrs, template, fixed, data, max_iter: int):
    """Levenberg-Marquardt from each start `x0s[i]` at the fixed threshold
    `thrs[i]`, all candidates as one vmapped program.

    **Returns:** a `newton.NewtonResult` with a leading candidate axis.
    """
    model = newton.least_squares_model(_ls_residuals)

    def one(x0, thr):
        return newton.damped_newton(model, _ls_value, x0, template, fixed, data, thr, max_iter=max_iter)

    return jax.vmap(one)(x0s, thrs)


_EIV_DECREMENT_TOL = 1e-3  # nats the quadratic model may still promise at convergence: within ~0.05 SE of the maximum
_N_NUISANCE = 3  # log sigma_M, log rho, logit q after thr in the likelihood's vector
_LOG_RHO_PRIOR = (0.0, 4.0)  # the atom at thr relative to the continuum: weak, N(0, 4^2) on log rho
_LOGIT_Q_PRIOR_SD = 2.0


def _eiv_split(xf):
    return xf[:-4], xf[-4], xf[-3], xf[-2], xf[-1]


def _eiv_contributions(xf, template, fixed, data, prior):
    """Per-sample log-likelihood of the flat vector ``[x, thr, log sigma_M, log rho, logit q]``, `(B, N)`."""
    x, thr, log_sM, log_rho, logit_q = _eiv_split(xf)
    p = _params_at(x, template, fixed, thr)
    u = _stimulus_u(p, data.stim, data.stim_is_pw)
    return branch_log_contributions(p, data.angle_deg, data.torque_Nm, u, data.mask, prior, jnp.exp(log_sM), log_rho, logit_q)


def _eiv_penalty(xf, *_):
    # weak priors keep the atom's two nuisance parameters identifiable when no sample lies near thr
    mu, sd = _LOG_RHO_PRIOR
    return 0.5 * ((xf[-2] - mu) / sd) ** 2 + 0.5 * (xf[-1] / _LOGIT_Q_PRIOR_SD) ** 2


def _eiv_nll(xf, template, fixed, data, prior):
    return -jnp.sum(_eiv_contributions(xf, template, fixed, data, prior)) + _eiv_penalty(xf)


@eqx.filter_jit
def _eiv_fit(xf0, template, fixed, data, prior, max_iter: int):
    model = newton.outer_product_model(_eiv_contributions, _eiv_penalty)
    return newton.damped_newton(
        model, _eiv_nll, xf0, template, fixed, data, prior, max_iter=max_iter, gtol=1e-9, decrement_tol=_EIV_DECREMENT_TOL
    )


def _eiv_nll_natural(theta, params, layout, data, prior):
    """The same objective in natural units ``[free parameters, thr, log sigma_M, log rho, logit q]``."""
    p = _set_natural(params, layout, theta[:-4])
    p = eqx.tree_at(_LEAF["thr_deg_per_s"], p, theta[-4])
    u = _stimulus_u(p, data.stim, data.stim_is_pw)
    c = branch_log_contributions(p, data.angle_deg, data.torque_Nm, u, data.mask, prior, jnp.exp(theta[-3]), theta[-2], theta[-1])
    return -jnp.sum(c) + _eiv_penalty(theta)


@eqx.filter_jit
def _eiv_nll_along(thetas, params, layout, data, prior):
    """The likelihood at each row of `thetas` (natural units), vmapped."""
    layout = list(layout)
    return jax.vmap(lambda th: _eiv_nll_natural(th, params, layout, data, prior))(thetas)


_CHI2_95 = 3.841458820694124  # 95 % quantile of chi-square with one degree of freedom
_THR_PROFILE_POINTS = 41


def _thr_profile_interval(theta, H, i_thr, se_thr, gap, params, layout, data, prior) -> tuple[float, float]:
    """95 % interval for thr from the likelihood ratio along the profile ridge.

    The other parameters follow thr along ``d = -H_oo^{-1} H_o,thr`` (the
    profile of the local quadratic model), while the likelihood itself is
    evaluated exactly along that line, so a one-sided wall (an imposed
    trial's exact velocity) or an asymmetric profile shows in the interval.
    The interval is ``{thr: 2*(NLL - NLL_min) <= chi2_1(0.95)}`` around the
    best point, and never narrower than the recorded gap that holds thr.
    """
    n = theta.size
    others = np.array([j for j in range(n) if j != i_thr])
    direction = np.zeros(n)
    direction[i_thr] = 1.0
    H_oo = H[np.ix_(others, others)]
    direction[others] = -np.linalg.lstsq(H_oo, H[others, i_thr], rcond=1e-12)[0]
    lo_gap, hi_gap = gap
    width = (hi_gap - lo_gap) if (hi_gap is not None and math.isfinite(lo_gap)) else 0.0
    half = 4.0 * se_thr if math.isfinite(se_thr) and se_thr > 0 else 2.0
    half = max(half, 2.0 * width, 0.05)
    deltas = np.linspace(-half, half, _THR_PROFILE_POINTS)
    thetas = np.asarray(theta)[None, :] + deltas[:, None] * direction[None, :]
    nll = np.asarray(_eiv_nll_along(jnp.asarray(thetas), params, layout, data, prior))
    nll = np.where(np.isfinite(nll), nll, np.inf)
    thr0 = float(theta[i_thr])
    best = int(np.argmin(nll))
    inside = 2.0 * (nll - nll[best]) <= _CHI2_95
    j_lo = best
    while j_lo > 0 and inside[j_lo - 1]:
        j_lo -= 1
    j_hi = best
    while j_hi < deltas.size - 1 and inside[j_hi + 1]:
        j_hi += 1

    def crossing(j_in, j_out):
        # linear interpolation of 2*dNLL to the chi-square level between two grid points
        a, b = 2.0 * (nll[j_in] - nll[best]), 2.0 * (nll[j_out] - nll[best])
        if not math.isfinite(b) or b <= a:
            return deltas[j_in]
        return deltas[j_in] + (deltas[j_out] - deltas[j_in]) * (_CHI2_95 - a) / (b - a)

    d_lo = crossing(j_lo, j_lo - 1) if j_lo > 0 else deltas[0]
    d_hi = crossing(j_hi, j_hi + 1) if j_hi < deltas.size - 1 else deltas[-1]
    lo, hi = thr0 + d_lo, thr0 + d_hi
    if hi_gap is not None and math.isfinite(lo_gap):
        lo, hi = min(lo, lo_gap), max(hi, hi_gap)
    return max(0.0, float(lo)), float(hi)


@eqx.filter_jit
def _eiv_hessian(theta, params, layout, data, prior):
    layout = list(layout)
    return jax.hessian(_eiv_nll_natural)(theta, params, layout, data, prior)


def _velocity_sd(data: FitData, measured: np.ndarray, sigma_angle_deg: float, T_sp_s: float) -> Array:
    """sd (deg/s) of each recorded velocity (4): ``sqrt(2)*sigma/T`` in trials
    whose angles are measured (load trials), 0 in imposed ones and at k = 0."""
    B, N = data.angle_deg.shape
    sv = np.zeros((B, N))
    sv[measured, 1:] = math.sqrt(2.0) * sigma_angle_deg / T_sp_s
    return jnp.asarray(sv)


def _thr_candidates(velocities: np.ndarray) -> np.ndarray:
    """Midpoints of every gap between distinct positive recorded velocities
    (and one beyond the largest), sorted: each stands for its whole gap."""
    v = np.unique(np.round(velocities[velocities > 0], 12))
    if v.size == 0:
        return np.array([1.0])
    mids = 0.5 * (v[1:] + v[:-1])
    return np.concatenate([[0.5 * v[0]], mids, [v[-1] + max(1.0, 0.05 * v[-1])]])


def _profile_lanes(idx, starts, cand, template, fixed, data, max_iter):
    """`_profile_thr` over candidate indices `idx` from `starts` (one row
    each), in batches of `_PROFILE_COARSE` lanes (the last padded), so every
    pass reuses one compiled program. **Returns:** ``(f, x)`` per candidate."""
    f_out, x_out = [], []
    for k in range(0, len(idx), _PROFILE_COARSE):
        part, xs = list(idx[k : k + _PROFILE_COARSE]), list(starts[k : k + _PROFILE_COARSE])
        n = len(part)
        part += [part[-1]] * (_PROFILE_COARSE - n)
        xs += [xs[-1]] * (_PROFILE_COARSE - n)
        r = _profile_thr(jnp.asarray(np.stack(xs)), jnp.asarray(cand[part]), template, fixed, data, max_iter)
        f = np.asarray(r.f)[:n]
        f_out += list(np.where(np.isfinite(f), f, np.inf))
        x_out += [np.asarray(x) for x in r.x[:n]]
    return f_out, x_out


def _global_thr(x0, template, fixed, data, velocities, progress):
    """The best gap for thr, each candidate with the other parameters re-fitted.

    1. Coarse: `_PROFILE_COARSE` candidates spread geometrically over the
       recorded velocities, from `x0`.
    2. Coarse again, warm: every candidate from the best point of pass 1, so
       the profile compares thresholds, not how far each start had to go.
    3. Fine: every gap between the coarse neighbours of the two best coarse
       candidates (at most `_PROFILE_FINE_MAX`, the nearest first).
    4. Polish: the `_POLISH_LANES` best gaps to convergence; the lowest wins
       (near-ties between neighbouring gaps are decided only there).

    **Returns:** ``(thr, x, f, converged, gnorm, n_iter, profile)``, `profile`
    the candidates and their losses (for the multimodality check).
    """
    cand = _thr_candidates(velocities)
    idx = np.arange(cand.size)
    if cand.size > _PROFILE_COARSE:
        # spread in velocity (geometrically), not in gap index: most gaps lie among the
        # near-zero velocities of rests, where no muscle puts its threshold
        lo = max(_THR_MIN_DEG_PER_S, float(cand[0]))
        targets = np.geomspace(lo, max(float(cand[-1]), 2.0 * lo), _PROFILE_COARSE)
        idx = np.unique(np.clip(np.searchsorted(cand, targets), 0, cand.size - 1))
    x0 = np.asarray(x0)
    f1, x1 = _profile_lanes(idx, [x0] * idx.size, cand, template, fixed, data, _PROFILE_ITERS)
    warm = x1[int(np.argmin(f1))]
    f2, x2 = _profile_lanes(idx, [warm] * idx.size, cand, template, fixed, data, _PROFILE_ITERS)
    progress("thr profile (coarse)", 2 * _PROFILE_ITERS, float(min(f2)), float("nan"))
    # fine: every gap between the coarse neighbours of the two best coarse candidates
    seen, fine = {int(i) for i in idx}, []
    for j in np.argsort(f2)[:2]:
        lo_i = int(idx[j - 1]) if j > 0 else 0
        hi_i = int(idx[j + 1]) if j + 1 < idx.size else cand.size - 1
        window = [i for i in range(lo_i, hi_i + 1) if i not in seen]
        window.sort(key=lambda i: abs(i - int(idx[j])))
        for i in window[: _PROFILE_FINE_MAX // 2]:
            seen.add(i)
            fine.append(i)
    best_x = x2[int(np.argmin(f2))]
    f3, x3 = _profile_lanes(fine, [best_x] * len(fine), cand, template, fixed, data, _PROFILE_ITERS) if fine else ([], [])
    all_idx, all_f, all_x = list(idx) + fine, f2 + f3, x2 + x3
    progress("thr profile (fine)", len(all_idx), float(min(all_f)), float("nan"))
    top = np.argsort(all_f)[:_POLISH_LANES]
    lanes = [all_idx[j] for j in top]
    starts = [all_x[j] for j in top]
    n = len(lanes)
    lanes += [lanes[-1]] * (_POLISH_LANES - n)
    starts += [starts[-1]] * (_POLISH_LANES - n)
    mids = np.array([_gap_midpoint(velocities, float(cand[i])) for i in lanes])
    r = _profile_thr(jnp.asarray(np.stack(starts)), jnp.asarray(mids), template, fixed, data, _POLISH_ITERS)
    f = np.where(np.isfinite(np.asarray(r.f)), np.asarray(r.f), np.inf)[:n]
    b = int(np.argmin(f))
    for j, i in enumerate(lanes[:n]):
        all_f[all_idx.index(i)] = f[j]
    n_iter = 2 * _PROFILE_ITERS + (_PROFILE_ITERS if fine else 0) + int(np.max(np.asarray(r.n_iter)))
    profile = (cand[np.asarray(all_idx)], np.asarray(all_f))
    return float(mids[b]), r.x[b], float(f[b]), bool(r.converged[b]), float(r.gnorm[b]), n_iter, profile


def _gap_midpoint(velocities: np.ndarray, thr: float) -> float:
    lo, hi = velocity_gap(velocities, thr)
    return 0.5 * (lo + hi) if (hi is not None and math.isfinite(lo)) else thr


def _measured_trials(experiment: Experiment, data: FitData) -> np.ndarray:
    is_load = np.array([t.protocol == "load" for t in experiment.trials])
    return is_load if is_load.shape[0] == data.angle_deg.shape[0] else np.zeros(data.angle_deg.shape[0], bool)


def _fit_dynamic_teacher(experiment, init, data, free_set, v_rec, angle_noise_deg, progress, n_starts, seed) -> FitResult:
    """The dynamic factor with thr free, by teacher forcing: the global
    profile over thr, the Levenberg-Marquardt polish, and with angle noise
    the errors-in-variables maximum likelihood (module comment above)."""
    warnings_out: list[str] = []
    measured = _measured_trials(experiment, data)
    if angle_noise_deg is None:
        mask = np.asarray(data.mask)
        sigma_angle = (
            uncertainty.estimate_angle_noise_deg(np.asarray(data.angle_deg)[measured], mask[measured]) if measured.any() else 0.0
        )
    else:
        sigma_angle = float(angle_noise_deg)
    raw0 = _strong(_to_raw_jit(init))
    spec = _filter_spec(raw0, free_set - {"thr_deg_per_s"})
    template, fixed = eqx.partition(raw0, spec)
    rng = np.random.default_rng(seed)
    best = None
    iters = 0
    for start in range(max(1, int(n_starts))):
        x0 = _flatten(template)
        if start:
            x0 = x0 + 0.3 * jnp.asarray(rng.standard_normal(x0.shape))
        thr, x, f, conv, gnorm_s, n_it, profile = _global_thr(x0, template, fixed, data, v_rec, progress)
        iters += n_it
        if best is None or f < best[1]:
            best = (x, f, thr, conv, gnorm_s, profile)
    x, f_ls, thr, converged, gnorm, (cand, prof) = best
    progress("least squares", iters, 2 * f_ls / float(data.n_valid), gnorm)
    positive = v_rec[v_rec > 0]
    if positive.size == 0:
        warnings_out.append(
            "no recorded velocity is above 0 deg/s: these data do not identify thr (left at the profile's default)"
        )
    elif thr > float(positive.max()):
        warnings_out.append(
            f"thr lies above every recorded velocity ({float(positive.max()):.4g} deg/s): the data give it only a lower bound"
        )
    # a second gap within a hair of the best: the data cannot tell them apart
    near = cand[(prof <= f_ls * (1 + 1e-3) + 1e-12) & (np.abs(cand - thr) > 1e-9)]
    far = [c for c in near if velocity_gap(v_rec, float(c)) != velocity_gap(v_rec, thr)]
    if far and sigma_angle <= _NOISE_FREE_DEG:
        warnings_out.append(
            f"the thr profile is flat or multimodal: gaps at {', '.join(f'{c:.3g}' for c in sorted(far)[:5])} deg/s fit "
            f"within 0.1 % of the best ({thr:.4g} deg/s)"
        )

    # torques fitted to rounding: noise-free data, for which the likelihood degenerates (sigma_M -> 0)
    exact = math.sqrt(2.0 * f_ls / float(data.n_valid)) < _EXACT_RMS
    eiv = sigma_angle > _NOISE_FREE_DEG and bool(measured.any()) and not exact
    log_sM = None
    if eiv:
        sigma_v = _velocity_sd(data, measured, sigma_angle, experiment.T_sp_s)
        angle = np.asarray(data.angle_deg)
        v_all = np.concatenate([np.zeros_like(angle[:, :1]), np.diff(angle, axis=1)], axis=1) / experiment.T_sp_s
        prior = velocity_prior(v_all, np.asarray(sigma_v), np.asarray(data.mask))
        sM0 = math.sqrt(max(2.0 * f_ls / float(data.n_valid), 1e-16)) * float(data.torque_scale_Nm)
        xf0 = jnp.concatenate([x, jnp.asarray([thr, math.log(sM0), _LOG_RHO_PRIOR[0], 0.0])])
        r = _eiv_fit(xf0, template, fixed, data, prior, _POLISH_ITERS)
        iters += int(r.n_iter)
        progress("errors in variables", iters, float(r.f), float(r.gnorm))
        x, thr_j, log_sM, log_rho, logit_q = _eiv_split(r.x)
        thr = float(thr_j)
        converged, gnorm = bool(r.converged), float(r.gnorm)
    params = _params_at(x, template, fixed, jnp.asarray(thr, jnp.float64))
    f_final = float(_loss_exact(params, data, None))
    if not math.isfinite(f_final):
        raise RuntimeError("the fit diverged (non-finite loss)")
    message = (
        (
            f"converged: errors-in-variables likelihood (Newton decrement below {_EIV_DECREMENT_TOL:g} nats)"
            if eiv
            else f"converged: least squares, gradient max-norm {gnorm:.2e}"
        )
        if converged
        else f"not converged: gradient max-norm {gnorm:.2e} after {iters} iterations"
    )
    progress.done(message)

    if eiv:
        layout = _natural_layout(params, free_set)
        labels = _labels(layout) + ["thr_deg_per_s"]
        nuisance = [thr, float(log_sM), float(log_rho), float(logit_q)]
        theta = jnp.concatenate([_natural_vector(params, layout), jnp.asarray(nuisance)])
        H = np.asarray(_eiv_hessian(theta, params, tuple(layout), data, prior))
        cov_full = _inverse_curvature(H)
        cov = cov_full[:-_N_NUISANCE, :-_N_NUISANCE]
        sd = np.sqrt(np.clip(np.diag(cov), 0, None))
        ok = np.isfinite(sd) & (np.diag(cov) > 0)
        for lab, good in zip(labels, ok, strict=True):
            if not good:
                warnings_out.append(f"parameter {lab} is not identifiable from these data (no standard error)")
        sd = np.where(ok, sd, np.nan)
        corr = uncertainty.correlation(cov)
        warnings_out.extend(uncertainty.correlation_warnings(corr, labels))
        se = _se_dict(layout, sd[:-1])
        se["thr_deg_per_s"] = float(sd[-1])
        thr_interval = _thr_profile_interval(
            np.asarray(theta), H, len(labels) - 1, float(sd[-1]), velocity_gap(v_rec, thr), params, tuple(layout), data, prior
        )
        sM2 = (math.exp(float(log_sM)) / float(data.torque_scale_Nm)) ** 2
        covariance = uncertainty.Covariance(tuple(labels), cov, ok, sM2, np.where(measured, sigma_angle, 0.0))
    else:
        se, corr, labels, covariance = _standard_errors(params, data, None, free_set, experiment, angle_noise_deg, warnings_out)
        thr_interval = velocity_gap(v_rec, thr)
        if not math.isfinite(thr_interval[0]):
            thr_interval = (0.0, thr_interval[1])
    return FitResult(
        params=params,
        loss=f_final,
        iterations=iters,
        evaluations=iters,
        converged=bool(converged),
        standard_errors=se,
        thr_interval_deg_per_s=thr_interval,
        correlation=corr,
        correlation_labels=tuple(labels),
        warnings=tuple(warnings_out),
        message=message,
        method="teacher",
        covariance=covariance,
    )


def _inverse_curvature(H: np.ndarray) -> np.ndarray:
    """Inverse of a Hessian in natural units, scaled to unit diagonal first
    (C_p is ~1e3, h2 ~1e-3); directions of non-positive curvature get an
    infinite variance instead of a negative one."""
    d = np.sqrt(np.abs(np.diag(H)))
    d = np.where(d > 0, d, 1.0)
    Hs = H / np.outer(d, d)
    w, V = np.linalg.eigh(Hs)
    tol = 1e-12 * max(float(np.max(np.abs(w))), 1e-300)
    inv_w = np.where(w > tol, 1.0 / np.where(w > tol, w, 1.0), np.inf)
    with np.errstate(invalid="ignore"):
        C = (V * inv_w) @ V.T
    C = np.where(np.isfinite(C), C, np.nan)
    bad = ~(w > tol)
    if bad.any():
        # a direction the data do not fix: every parameter it touches loses its SE
        touched = np.any(np.abs(V[:, bad]) > 1e-6, axis=1)
        C[touched, :] = np.nan
        C[:, touched] = np.nan
    return C / np.outer(d, d)


def _se_dict(layout, sd) -> dict:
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
