"""Gradient fit of the muscle model to an experiment.

One loss over all trials: the trials are padded to a common length with a
mask and simulated together (the scan runs over time with the trials as a
batch axis), so one evaluation is one `lax.scan`, never a Python loop over
trials or samples.

**Methods.**
- ``"teacher"`` (default, the paper's): the torque of every trial is
  predicted from its *recorded* angles with the imposed model (docs/model.md,
  "Two plants, and why": load trials are treated like imposed ones). Stable for every
  load. Residuals ``(M_model - M_recorded)/M_scale`` with ``M_scale`` the
  largest recorded |torque|.
- ``"output_error"``: load trials are simulated freely on the continuous
  plant (`ContinuousPlant`, the trial's `n_sub`) and both torque and angle
  are compared (angle residuals divided by the sd of the recorded load-trial
  angles); isometric and imposed trials as in ``"teacher"``.

**Parameters and constraints.** Any subset of `FREE_NAMES` is free, the rest
fixed: a bool filter spec over a pytree of *unconstrained* values,
``eqx.partition``/``eqx.combine`` inside the loss. The constraints are
reparameterisations resolved inside the loss, never clipping
(`parameterisation`): ``a`` through a sigmoid, ``C_p`` and the ``f_angle``
knots through exp, the recruitment knots as ``u = [0, cumsum(softmax(z))]``
(monotone from 0 to 1), ``M_p0`` a free real; the velocity factor's own
fields through the factor's `unconstrain`/`constrain` (dynamic: h1 by
sigmoid, tau by exp, thr by softplus; piecewise: knot values by exp). The
model is the model's own step (`simulate_imposed`), the factor evaluated
through its `smooth` surrogate at the anneal's temperature.

**The threshold (dynamic factor, teacher forcing).** The switch at ``thr``
makes the exact least-squares loss piecewise constant in ``thr``: it changes
only when ``thr`` crosses a recorded velocity. The fit searches it
globally: every gap between distinct recorded velocities is a candidate. A
first pass fits the other parameters by Levenberg-Marquardt at 8 candidates
from the start, a coarse pass at 32 spread geometrically over the recorded
velocities from the first pass's best point, a fine pass at every gap
around the two best, and the four best gaps are polished to convergence;
last, the gaps inside a cluster of velocities equal up to rounding at the
winner (a stretch sliding at thr) are tried. Every pass is one compiled
program (`newton.damped_newton`; `threshold.global_thr`).

**Angle noise: errors in variables.** Recorded angles are measurements:
their noise makes the velocities (4) noisy, and near ``thr`` a sample takes
the wrong branch and resets the recovery clock for the rest of its trial.
When the load trials' angle noise (estimated from the angles, or
`angle_noise_deg`) is not zero, the fit maximises the likelihood of
`likelihood.branch_log_contributions`, which sums over every branch history
(a forward recursion over the recovery clock) with each sample's
probability of the upper branch from an empirical-Bayes prior of the true
velocities. That likelihood is smooth in ``thr``; its maximum gives every
parameter, thr included, and its exact Hessian the standard errors. The
maximum is found from the least-squares fit by at most `_OUTER_ITERS`
damped Newton steps with the outer-product curvature (along the atom's
two weakly informed parameters it underestimates the curvature and would
creep for hundreds of steps), then exact-Hessian steps, which verify it
and finish the search (`_eiv_stage`): ``converged`` only where
the exact Newton decrement is below 1e-3 nats at a positive-definite
Hessian (saddle-free steps elsewhere, `newton.damped_newton`).
``thr_interval_deg_per_s`` is then a 95 % interval from the exact profile
likelihood (every other parameter re-maximised at each thr; never narrower
than the gap holding thr), and thr's standard error is the larger of the
curvature's and the interval's width / 3.92 (a maximum pressed against an
imposed trial's exact velocity has a sharp curvature on one side only);
without noise the interval is that gap, and thr has no standard error.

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
import math
import sys
import time
from collections.abc import Iterable, Sequence
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .. import _exported
from .._dtypes import as_array, strong, take_rows
from .._xla_flags import brief_options
from ..errors import InputError
from ..experiment import Experiment
from ..params import MuscleParams
from . import uncertainty
from .classical import PROTOCOL_NAMES, classical_fit
from .data import (
    FitData,
    LoadData,
    check_x64,
    pack_experiment,
    pack_load_trials,
    pad_fit_data,
    recorded_velocities,
    trial_velocities,
    velocity_gap,
)
from .eiv import (
    DECREMENT_TOL,
    LOG_RHO_PRIOR,
    N_NUISANCE,
    compile_ahead,
    covariance_given_thr_sd,
    eiv_fit,
    eiv_gradient_hessian,
    eiv_polish,
    eiv_split,
    exact_decrement,
    inverse_curvature,
    settle_on_walls,
    thr_intervals,
    thr_profile_intervals,
    velocity_noise_sd,
    velocity_sd,
)
from .lbfgs import fit_start
from .likelihood import pad_priors, velocity_prior
from .newton import NewtonResult
from .objective import loss, n_valid_residuals, residuals, teacher_torque
from .parameterisation import (
    APPLIES,
    FREE_NAMES,
    as_float64,
    convert_velocity,
    feasible_start,
    filter_spec,
    flatten,
    from_raw_jit,
    natural_labels,
    natural_layout,
    natural_vector,
    se_dict,
    set_natural,
    to_raw_jit,
    velocity_knots_from_data,
)
from .sliding import sliding_warning
from .threshold import POLISH_ITERS, ThrSearch, global_thr, params_at, thr_gap

__all__ = [
    "FREE_NAMES",
    "FitData",
    "LoadData",
    "FitResult",
    "fit",
    "fit_many",
    "loss_exact",
    "pack_experiment",
    "pack_load_trials",
    "residuals",
    "loss",
    "convert_velocity",
    "velocity_gap",
    "recorded_velocities",
    "teacher_torque",
]

_NOISE_FREE_DEG = 1e-6  # angle noise below this: the velocities are exact (teacher least squares)
_Z_95 = 1.959963984540054  # the normal's 97.5 % quantile
_EXACT_RMS = 1e-7  # normalised rms torque residual below this: noise-free data


@eqx.filter_jit(compiler_options=brief_options())
def loss_exact(params: MuscleParams, data: FitData, load_data: LoadData | None = None) -> Array:
    """[`loss`][] of the exact model (no surrogate) in float64, as one compiled
    program: a new parameter set or same-shaped data compiles nothing."""
    return loss(as_float64(params), data, 0.0, load_data)


@_exported.program(lambda leaves, args: tuple(leaves), brief=True)
def _jacobians(params, data, load_data, theta, layout):
    """Residuals, their Jacobian in natural units and the two diagonals of
    ``dr/dphi`` (teacher trials), all at the exact model, from one forward
    pass with a tangent per parameter and two along the angles."""
    layout = list(layout)
    B, N = data.angle_deg.shape
    P = theta.shape[0]

    def r_of(th, angle):
        return residuals(set_natural(params, layout, th), eqx.tree_at(lambda d: d.angle_deg, data, angle), 0.0, load_data)

    even = jnp.broadcast_to((jnp.arange(N) % 2 == 0).astype(data.angle_deg.dtype), data.angle_deg.shape)
    # tangents: the P unit vectors of theta, then the even and the odd samples' angles
    t_theta = jnp.concatenate([jnp.eye(P, dtype=theta.dtype), jnp.zeros((2, P), theta.dtype)])
    t_angle = jnp.concatenate([jnp.zeros((P, B, N), even.dtype), jnp.stack([even, 1.0 - even])])
    r, t = jax.vmap(lambda a, b: jax.jvp(r_of, (theta, data.angle_deg), (a, b)), out_axes=(None, 0))(t_theta, t_angle)
    J = jnp.moveaxis(t[:P], 0, -1)
    # the angles enter the teacher residuals only, which come first
    t_even, t_odd = (jnp.reshape(t[P + i].ravel()[: B * N], (B, N)) for i in (0, 1))
    # r_k depends on phi_k and phi_{k-1} only: split the two diagonals by parity.
    is_even = even > 0
    d0 = jnp.where(is_even, t_even, t_odd)
    d1 = jnp.where(is_even, t_odd, t_even)
    return r, J, d0, d1


_params_at = eqx.filter_jit(params_at)  # one program instead of some 20 eager operations
_natural_vector = eqx.filter_jit(natural_vector)


@dataclasses.dataclass(frozen=True)
class FitResult:
    """The outcome of [`fit`][].

    **Fields:**
    - `params`: the fitted `MuscleParams` (finite; the start if the fit diverged).
    - `loss`: final mean squared normalised residual (exact model).
    - `iterations`: L-BFGS steps over all phases and starts.
    - `evaluations`: loss-and-gradient evaluations (steps and line-search points).
    - `converged`: whether the last phase met its tolerance.
    - `standard_errors`: keyed by docs/model.md field names; curves
      (``"f_angle.torque_Nm"``, ``"recruitment.u"``) as lists. None where
      the data do not identify the parameter.
    - `thr_interval_deg_per_s`: ``(lo, hi)`` (deg/s) where thr was fitted
      (teacher forcing, thr free), else None: with angle noise the 95 %
      profile-likelihood interval, without it the gap between recorded
      velocities that holds thr.
    - `correlation`: the correlation matrix, labels in `correlation_labels`.
    - `warnings`: messages (strong correlations, unidentifiable parameters,
      divergence).
    - `message`: one line on how the fit ended.
    - `covariance`: the full [`uncertainty.Covariance`][], or None.
    - `angle_noise_deg`: the sd of the load trials' angle noise (deg) the
      error bars assume, and `angle_noise_source` where it came from
      (``"given"``: the `angle_noise_deg` argument; ``"experiment"``: the
      experiment's own field; ``"resting baselines"`` or ``"second
      differences"``: estimated, `uncertainty.estimate_angle_noise`); None
      without load trials or for output error.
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
    angle_noise_deg: float | None = None
    angle_noise_source: str | None = None

    def fit_block(self) -> dict:
        """docs/model.md's ``"fit"`` object (JSON-ready: no NaN, no inf)."""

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
        if self.angle_noise_deg is not None:
            block["angle_noise_deg"] = num(self.angle_noise_deg)
            block["angle_noise_source"] = self.angle_noise_source
        if self.thr_interval_deg_per_s is not None:
            lo, hi = self.thr_interval_deg_per_s
            block["thr_interval_deg_per_s"] = [num(lo), num(hi)]
        if self.warnings:
            block["warnings"] = list(self.warnings)
        block["message"] = self.message
        return block


class _Progress:
    """Progress on stderr (fits longer than a second) and the count of
    value-and-gradient evaluations of one `fit` call (one object per call,
    so concurrent fits do not share it)."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.t0 = time.perf_counter()
        self.shown = False
        self.evaluations = 0

    def __call__(self, phase: str, it: int, value: float, gnorm: float | None):
        if self.quiet:
            return
        if time.perf_counter() - self.t0 > 1.0:
            self.shown = True
            # a stage of many lanes (thr's profile) has no one gradient (None): it shows none, where a NaN shows
            grad = "" if gnorm is None else f"  |grad| {gnorm:.2e}"
            print(f"fit: {phase:<18s} iteration {it:5d}  loss {value:.6e}{grad}", file=sys.stderr, flush=True)

    def done(self, msg: str):
        if self.shown and not self.quiet:
            print(f"fit: {msg} ({time.perf_counter() - self.t0:.1f} s)", file=sys.stderr, flush=True)


def _resolve_free(free, velocity: str, data: FitData) -> frozenset:
    if free is None:
        chosen = set(APPLIES[velocity])
    else:
        chosen = set([free] if isinstance(free, str) else free)
        unknown = sorted(chosen - set(FREE_NAMES))
        if unknown:
            raise InputError(f"unknown free parameter(s) {', '.join(unknown)}; choose from {', '.join(FREE_NAMES)}")
        chosen &= APPLIES[velocity]
    if not bool(np.any(np.asarray(data.stim_is_pw))):
        chosen.discard("recruitment")  # no pulse widths recorded: the curve is never used
    if not chosen:
        raise InputError(f"no free parameter applies to the {velocity} model")
    return frozenset(chosen)


def _prepare(experiment, init, velocity, free, method, drop_nan):
    """The packed data, the free set and the float64 start of one experiment
    (the classical estimate if `init` is None), checked."""
    check_x64()
    if velocity not in APPLIES:
        raise InputError(f"velocity must be one of {', '.join(APPLIES)}, got {velocity!r}")
    if method not in ("teacher", "output_error"):
        raise InputError(f"method must be teacher or output_error, got {method!r}")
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
            data = eqx.tree_at(lambda d: d.mask, pack_experiment(experiment, drop_nan=drop_nan), replace_fn=lambda m: 0.0 * m)
    free_set = _resolve_free(free, velocity, data)
    source = "the start"
    missing = []
    if init is None:
        start_kind = "two_line" if velocity == "piecewise" else velocity
        start = classical_fit(experiment, velocity=start_kind, allow_missing=True, drop_nan=drop_nan)
        init, source = start.params, "the classical start"
        missing = [PROTOCOL_NAMES[k].split(" (")[0] for k in start.missing]  # "isometric trains", ...
    if not np.isclose(float(init.T_sp_s), experiment.T_sp_s, rtol=0, atol=1e-12):
        raise InputError(f"T_sp_s disagrees: start {float(init.T_sp_s)} s, experiment {experiment.T_sp_s} s")
    knots = velocity_knots_from_data(recorded_velocities(data, experiment.T_sp_s)) if velocity == "piecewise" else None
    init, notes = feasible_start(as_float64(convert_velocity(init, velocity, knots)), source)
    if missing:
        # measured 2026-12-24/25 (audits): on load trials alone, or imposed trials alone, the fit ends converged
        # but 3-23 standard errors from the truth on family truths: the defaults' knots misspecify the curves
        notes = [
            f"the experiment lacks the classical procedure's {', '.join(missing)}, so parts of the start are Table I "
            "defaults, whose knots the fit keeps: it can end biased, or at a local minimum, and report converged with "
            "error bars too narrow (README 'Identification'): a start from a fit of a complete experiment (--init) is safer",
            *notes,
        ]
    # a free parameter whose coordinate is not finite would make the whole fit NaN
    raw = to_raw_jit(init)
    paths = jax.tree_util.tree_leaves_with_path(raw)
    free_leaves = jax.tree.leaves(filter_spec(raw, free_set))
    bad = [
        f"{jax.tree_util.keystr(path).lstrip('.')} = {np.asarray(value).tolist()}"
        for (path, r), value, is_free in zip(paths, jax.tree.leaves(init), free_leaves, strict=True)
        if is_free and not np.all(np.isfinite(np.asarray(r)))
    ]
    if bad:
        domain = "a in (0, 1), C_p > 0, tau > 0, a strictly rising recruitment"
        raise InputError(f"{source} lies outside the fit's domain ({domain}): {'; '.join(bad)}")
    return data, load_data, free_set, init, notes


def _with_notes(result: FitResult, notes: list[str]) -> FitResult:
    """`result` with the start's `notes` (`feasible_start`) first among its warnings."""
    return dataclasses.replace(result, warnings=tuple(notes) + tuple(result.warnings)) if notes else result


def fit(
    experiment: Experiment,
    init: MuscleParams | None = None,
    *,
    velocity: Literal["dynamic", "two_line", "piecewise"] = "dynamic",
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
      (`identify.classical.classical_fit`; its two-line factor for a
      piecewise fit). Its velocity factor is converted to `velocity` if it is
      of another kind (`convert_velocity`; a piecewise factor gets the knots
      of `velocity_knots_from_data`).
    - `velocity`: ``"dynamic"`` (eq. 19, the default), ``"two_line"`` or
      ``"piecewise"`` (a free-form static curve, knot values free as ``"f_velocity"``).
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
    data, load_data, free_set, init, notes = _prepare(experiment, init, velocity, free, method, drop_nan)
    progress = _Progress(quiet)

    thr_free = method == "teacher" and "thr_deg_per_s" in free_set
    if anneal is None:
        anneal = (2.0, 0.5, 0.1) if velocity == "two_line" and method == "teacher" else ()
    if method == "output_error":
        anneal = ()
    opts = dict(max_iter=max_iter, gtol=gtol, ftol=ftol, chunk=chunk, memory_size=memory_size)

    if thr_free and velocity == "dynamic":
        result = _fit_dynamic_teacher([experiment], [init], [data], free_set, angle_noise_deg, progress, n_starts, seed)[0]
        return _with_notes(result, notes)
    raw0 = to_raw_jit(init)
    spec = filter_spec(raw0, free_set)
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
        raw, iters, f, g, how = fit_start(raw_s, spec, data, load_data, anneal=anneal, opts=opts, progress=progress)
        total_iters += iters
        params = from_raw_jit(raw)
        f_exact = float(loss_exact(params, data, load_data))
        if not math.isfinite(f_exact):
            how = "diverged"
        if best is None or (how != "diverged" and (best[3] == "diverged" or f_exact < best[1])):
            best = (params, f_exact, g, how)
    params, f_final, g_final, how = best
    warnings_out = []
    if how == "diverged":
        params = init
        f_final = float(loss_exact(init, data, load_data))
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

    # the load trials' noise the error bars assume; output error uses none
    used = None if load_data is not None else _angle_noise(experiment, data, _measured_trials(experiment, data), angle_noise_deg)
    if how == "diverged" or not math.isfinite(f_final):
        # no error bars around a start the fit could not leave
        se, corr, labels, cov = {}, np.zeros((0, 0)), [], None
    else:
        noise = _recorded_noise(experiment, angle_noise_deg)
        se, corr, labels, cov = _standard_errors(
            params, data, load_data, free_set, experiment, noise, warnings_out, load_noise=used
        )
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
        warnings=tuple(notes) + tuple(warnings_out) + (() if used is None or used.warning is None else (used.warning,)),
        message=message,
        method=method,
        covariance=cov,
        angle_noise_deg=None if used is None else used.sd_deg,
        angle_noise_source=None if used is None else used.source,
    )


def fit_many(
    experiments: Sequence[Experiment],
    inits: Sequence[MuscleParams | None] | None = None,
    *,
    velocity: Literal["dynamic", "two_line", "piecewise"] = "dynamic",
    free: Iterable[str] | None = None,
    method: Literal["teacher", "output_error"] = "teacher",
    drop_nan: bool = False,
    angle_noise_deg: float | None = None,
    n_starts: int = 1,
    seed: int = 0,
    quiet: bool = False,
    **options,
) -> list[FitResult]:
    """Fit several experiments: one [`FitResult`][] each, in order.

    The dynamic factor with thr free by teacher forcing (the default) fits
    experiments of one layout (the same trials, the same f_angle and
    recruitment knots) as one batch: the thr profile, the polish, the
    errors-in-variables fit, the Hessians and the thr intervals each run as
    one program vmapped over the experiments. Experiments of different
    layouts form separate batches. Other fits run one by one, each
    compiled once. Arguments as [`fit`][] (`inits` one start per experiment,
    None entries the classical estimate; `options` the L-BFGS settings of
    `fit`); with ``n_starts > 1`` the extra starts' perturbations are drawn
    for the whole batch from `seed`.
    """
    experiments = list(experiments)
    inits = [None] * len(experiments) if inits is None else list(inits)
    if len(inits) != len(experiments):
        raise ValueError(f"{len(inits)} starts for {len(experiments)} experiments")
    batched = method == "teacher" and velocity == "dynamic"
    kw = dict(velocity=velocity, free=free, method=method, drop_nan=drop_nan, angle_noise_deg=angle_noise_deg)
    notes = [[] for _ in experiments]  # the starts' notes (`feasible_start`) where they are made here
    if batched:
        prepared = [_prepare(ex, init, velocity, free, method, drop_nan) for ex, init in zip(experiments, inits, strict=True)]
        batched = all("thr_deg_per_s" in p[2] for p in prepared)
        if not batched:
            # the starts already made, and their notes: no second classical fit, nothing more to move
            inits, notes = [p[3] for p in prepared], [p[4] for p in prepared]
    if not batched:
        return [
            _with_notes(fit(ex, init, n_starts=n_starts, seed=seed, quiet=quiet, **kw, **options), note)
            for ex, init, note in zip(experiments, inits, notes, strict=True)
        ]
    groups: dict[tuple, list[int]] = {}
    for i, (data, _, free_set, init, _) in enumerate(prepared):
        layout = (
            jax.tree.structure(init),
            tuple(np.shape(x) for x in jax.tree.leaves(init)),
            data.angle_deg.shape[0],
            free_set,
            float(init.T_sp_s),
        )
        groups.setdefault(layout, []).append(i)
    results: list[FitResult | None] = [None] * len(experiments)
    progress = _Progress(quiet)
    for idx in groups.values():
        batch = _fit_dynamic_teacher(
            [experiments[i] for i in idx],
            [prepared[i][3] for i in idx],
            [prepared[i][0] for i in idx],
            prepared[idx[0]][2],
            angle_noise_deg,
            progress,
            n_starts,
            seed,
        )
        for i, r in zip(idx, batch, strict=True):
            results[i] = _with_notes(r, prepared[i][4])
    return results


def _teacher_trials(experiment, load_data):
    return experiment.trials if load_data is None else [t for t in experiment.trials if t.protocol != "load"]


def _teacher_jacobians(params, data, free_set):
    """``(loss, r, J, d0, d1)`` of [`_jacobians`][] (teacher forcing) as NumPy,
    the loss their mean squared residual; None without free parameters."""
    layout = natural_layout(params, free_set)
    if not layout:
        return None
    r, J, d0, d1 = (np.asarray(x) for x in _jacobians(params, data, None, _natural_vector(params, layout), tuple(layout)))
    return float(np.sum(r**2) / float(data.n_valid)), r, J, d0, d1


def _finite_loss(f: float) -> float:
    if not math.isfinite(f):
        raise RuntimeError("the fit diverged (non-finite loss)")
    return f


def _standard_errors(params, data, load_data, free_set, experiment, angle_noise_deg, warnings_out, jac=None, load_noise=None):
    """Gauss-Newton standard errors, correlations and covariance of a
    least-squares fit; `jac` the ``(r, J, d0, d1)`` of [`_jacobians`][] if
    already computed. `angle_noise_deg` (given or recorded) is every
    trial's angle noise; without it the load trials take `load_noise`
    (`_angle_noise`, the caller's) and the motor-set ones an estimate of
    their own."""
    layout = natural_layout(params, free_set)
    labels = natural_labels(layout)
    if not layout:
        return {}, np.zeros((0, 0)), labels, None
    if jac is None:
        jac = _jacobians(params, data, load_data, _natural_vector(params, layout), tuple(layout))
    r, J, d0, d1 = (np.asarray(x) for x in jac)
    n_valid = int(round(float(n_valid_residuals(data, load_data))))
    if load_data is None:
        mask = np.asarray(data.mask)
        is_load = np.array([t.protocol == "load" for t in _teacher_trials(experiment, load_data)])
        if angle_noise_deg is None:
            # measured angles (load trials) and motor-set ones (isometric, imposed) separately
            sigma = np.zeros(is_load.shape)
            if is_load.any() and load_noise is not None:
                sigma[is_load] = load_noise.sd_deg
            if (~is_load).any():
                sigma[~is_load] = uncertainty.estimate_angle_noise_deg(np.asarray(data.angle_deg)[~is_load], mask[~is_load])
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

    return se_dict(layout, sd), corr, labels, cov


def _exact_velocities(data: FitData, measured: np.ndarray, T_sp_s: float) -> np.ndarray:
    """The recorded velocities (deg/s) of the trials whose angles are imposed
    (known exactly): where the likelihood jumps as thr crosses them."""
    v = trial_velocities(data, T_sp_s)
    return v[(~measured)[:, None] & (np.asarray(data.mask) > 0)]


def _measured_trials(experiment: Experiment, data: FitData) -> np.ndarray:
    is_load = np.array([t.protocol == "load" for t in experiment.trials])
    return is_load if is_load.shape[0] == data.angle_deg.shape[0] else np.zeros(data.angle_deg.shape[0], bool)


@eqx.filter_jit  # one program per call's shapes, not one eager stack per leaf shape
def _stack(trees):
    """Pytrees of one structure stacked along a new leading axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def _take(tree, sel):
    """Rows `sel` of every leaf of a stacked pytree: the tree itself where
    `sel` is every row in order (a single fit's rows, the common case),
    which spares an indexing program per leaf shape (some 0.3 s of a first
    fit's compilation)."""
    idx = np.asarray(sel)
    leaves = jax.tree.leaves(tree)
    if leaves and np.array_equal(idx, np.arange(leaves[0].shape[0])):
        return tree
    return take_rows(tree, idx)


def _recorded_noise(experiment, angle_noise_deg) -> float | None:
    """The angle noise a fit uses as given: `angle_noise_deg`, else the
    experiment's own (recorded by an import from a rig), else None (estimate it)."""
    return angle_noise_deg if angle_noise_deg is not None else experiment.angle_noise_deg


def _angle_noise(experiment, data, measured, angle_noise_deg) -> uncertainty.AngleNoise | None:
    """The load trials' angle noise: the `angle_noise_deg` argument, else the
    experiment's own field, else estimated from their angles; None without
    load trials. A noise told is checked against the estimate
    (`uncertainty.checked_given_noise`: warned where the angles are noisier)."""
    if not measured.any():
        return None
    estimate = uncertainty.estimate_angle_noise(
        np.asarray(data.angle_deg)[measured], np.asarray(data.mask)[measured], np.asarray(data.stim)[measured]
    )
    if angle_noise_deg is not None:
        return uncertainty.checked_given_noise(float(angle_noise_deg), "given", estimate)
    if experiment.angle_noise_deg is not None:
        return uncertainty.checked_given_noise(float(experiment.angle_noise_deg), "experiment", estimate)
    return estimate


def _thr_warnings(v_rec, thr, search: ThrSearch, sigma_angle) -> list[str]:
    out = []
    positive = v_rec[v_rec > 0]
    if positive.size == 0:
        out.append("no recorded velocity is above 0 deg/s: these data do not identify thr (left at the profile's default)")
    elif thr > float(positive.max()):
        out.append(
            f"thr lies above every recorded velocity ({float(positive.max()):.4g} deg/s): the data give it only a lower bound"
        )
    # a second gap within a hair of the best: the data cannot tell them apart
    cand, prof = search.profile
    near = cand[(prof <= search.f * (1 + 1e-3) + 1e-12) & (np.abs(cand - thr) > 1e-9)]
    far = [c for c in near if velocity_gap(v_rec, float(c)) != velocity_gap(v_rec, thr)]
    if far and sigma_angle <= _NOISE_FREE_DEG:
        out.append(
            f"the thr profile is flat or multimodal: gaps at {', '.join(f'{c:.3g}' for c in sorted(far)[:5])} deg/s fit "
            f"within 0.1 % of the best ({thr:.4g} deg/s)"
        )
    return out


@dataclasses.dataclass
class _Batch:
    """Experiments of one layout, packed for the dynamic teacher fit: the
    data padded to one length (`datas`, and `data` stacked), the recorded
    velocities (`v_free`: the load trials', where the plant can slide at
    thr), which trials have measured angles, the angle noise (given,
    and the `uncertainty.AngleNoise` used, `sigma` its sd), and the free values' templates (one per experiment,
    and stacked) with thr left out (it is searched)."""

    experiments: list
    T_sp_s: float
    datas: list
    data: FitData
    v_recs: list
    v_free: list
    measured: list
    given: list
    noise: list
    templates: tuple
    fixeds: tuple
    template: MuscleParams
    fixed: MuscleParams
    x0: np.ndarray
    n_valid: list

    @classmethod
    def pack(cls, experiments, inits, datas, free_set, angle_noise_deg) -> _Batch:
        T_sp = experiments[0].T_sp_s
        datas = pad_fit_data(datas)
        measured = [_measured_trials(ex, d) for ex, d in zip(experiments, datas, strict=True)]
        given = [_recorded_noise(ex, angle_noise_deg) for ex in experiments]
        noise = [_angle_noise(ex, d, m, angle_noise_deg) for ex, d, m in zip(experiments, datas, measured, strict=True)]
        raws = [strong(to_raw_jit(init)) for init in inits]
        spec = filter_spec(raws[0], free_set - {"thr_deg_per_s"})
        templates, fixeds = zip(*(eqx.partition(r, spec) for r in raws), strict=True)
        return cls(
            experiments=list(experiments),
            T_sp_s=T_sp,
            datas=datas,
            data=_stack(datas),
            v_recs=[recorded_velocities(d, T_sp) for d in datas],
            v_free=[recorded_velocities(d, T_sp, m) for d, m in zip(datas, measured, strict=True)],
            measured=measured,
            given=given,
            noise=noise,
            templates=templates,
            fixeds=fixeds,
            template=_stack(templates),
            fixed=_stack(fixeds),
            x0=np.stack([np.asarray(flatten(t)) for t in templates]),
            n_valid=[float(d.n_valid) for d in datas],
        )

    @property
    def sigma(self) -> list[float]:
        """The load trials' angle noise sd (deg) per experiment, 0 without load trials."""
        return [0.0 if n is None else n.sd_deg for n in self.noise]

    def rows(self, sel):
        """(template, fixed, data) of the experiments `sel`, stacked."""
        return _take(self.template, sel), _take(self.fixed, sel), _take(self.data, sel)


@dataclasses.dataclass
class _Estimate:
    """Where one experiment's fit stands: the free values `x`, thr, the
    iterations so far, convergence and gradient max-norm of the last stage,
    whether the errors-in-variables stage applies (`eiv`), its nuisance
    values ``[thr, log sigma_M, log rho, logit q]``, its maximum as the flat
    vector `xf` with its negative log-likelihood `nll`, whether that
    maximum lies on a wall (`on_wall`: thr at an imposed trial's exact
    velocity), the parameters there (`params`) with their natural vector
    and the nuisance values after it (`theta`, the Hessian's coordinates),
    and the exact gradient and Hessian in natural units there with its
    Newton decrement (`gradient`, `hessian`, `decrement`); `message`, where
    set, is the fit's message instead of the one its state gives."""

    x: np.ndarray
    thr: float
    iterations: int
    converged: bool
    gnorm: float
    f_ls: float
    eiv: bool = False
    nuisance: list | None = None
    xf: np.ndarray | None = None
    nll: float = math.nan
    on_wall: bool = False
    params: MuscleParams | None = None
    theta: np.ndarray | None = None
    gradient: np.ndarray | None = None
    hessian: np.ndarray | None = None
    decrement: float = math.nan
    message: str | None = None


def _search_thr(batch: _Batch, progress, n_starts, seed) -> list[ThrSearch]:
    """The global thr search from every start (the first the given one, the
    others perturbed by N(0, 0.3^2), seeded), the lowest least-squares value
    per experiment; `n_iter` sums the iterations of all starts."""
    E = len(batch.experiments)
    rng = np.random.default_rng(seed)
    best: list[ThrSearch | None] = [None] * E
    iters = np.zeros(E, int)
    for start in range(max(1, int(n_starts))):
        xs = batch.x0 if start == 0 else batch.x0 + 0.3 * rng.standard_normal(batch.x0.shape)
        for e, found in enumerate(global_thr(xs, batch.template, batch.fixed, batch.data, batch.v_recs, progress)):
            iters[e] += found.n_iter
            if best[e] is None or found.f < best[e].f:
                best[e] = found
    progress("least squares", int(iters.max()), 2 * best[0].f / batch.n_valid[0], best[0].gnorm)
    return [b._replace(n_iter=int(i)) for b, i in zip(best, iters, strict=True)]


def _least_squares_estimates(batch: _Batch, found: list[ThrSearch]) -> list[_Estimate]:
    """The estimate of each experiment after the thr search, flagged for the
    errors-in-variables stage where its load trials' angles are noisy and its
    torques are not fitted to rounding (noise-free data, for which the
    likelihood degenerates: sigma_M -> 0)."""
    out = []
    for e, b in enumerate(found):
        exact = math.sqrt(2.0 * b.f / batch.n_valid[e]) < _EXACT_RMS
        out.append(_Estimate(b.x, b.thr, b.n_iter, b.converged, b.gnorm, b.f, _noisy(batch, e) and not exact))
    return out


def _noisy(batch: _Batch, e: int) -> bool:
    """Whether experiment e has load trials with angle noise (the errors-in-variables stage's)."""
    return batch.sigma[e] > _NOISE_FREE_DEG and bool(batch.measured[e].any())


def _eiv_compile_ahead(batch: _Batch, sel, prior, free_set) -> None:
    """`eiv.compile_ahead` for the experiments `sel`, with arguments built as
    `_eiv_stage` and `_take_eiv` build theirs (the start's values)."""
    params = [_params_at(as_array(batch.x0[e]), batch.templates[e], batch.fixeds[e], as_array(0.0)) for e in sel]
    layout = natural_layout(params[0], free_set)
    nuisance = np.zeros(N_NUISANCE + 1)
    xf = np.stack([np.concatenate([batch.x0[e], nuisance]) for e in sel])
    theta = np.stack([np.concatenate([np.asarray(_natural_vector(p, layout)), nuisance]) for p in params])
    compile_ahead(xf, theta, _stack(params), tuple(layout), *batch.rows(sel), prior)


def _eiv_priors(batch: _Batch, sel):
    """The velocity priors of the experiments `sel`, padded and stacked."""
    priors = [
        velocity_prior(
            trial_velocities(batch.datas[e], batch.T_sp_s),
            np.asarray(velocity_sd(batch.datas[e], batch.measured[e], batch.sigma[e], batch.T_sp_s)),
            np.asarray(batch.datas[e].mask),
        )
        for e in sel
    ]
    return _stack(pad_priors(priors))


_OUTER_ITERS = 12  # outer-product Newton steps before a maximum not yet found is handed to exact steps


def _eiv_stage(batch: _Batch, est: list[_Estimate], sel, prior, free_set, progress, starts=None) -> None:
    """Maximum likelihood of the errors-in-variables model for the
    experiments `sel`, from their least-squares estimates (sigma_M from the
    residuals, the atom's nuisance values at their priors), checked by the
    exact Hessian and polished by exact steps where the check fails; updates
    `est` (the estimate, and the exact gradient and Hessian at it).

    The outer-product steps get `_OUTER_ITERS` first: most maxima converge
    in 6-12, but where the likelihood is flat along thr and the atom's size
    (h2 near 0) they zigzag along that ridge for 50-100 (0.6-1.4 s), which
    the exact steps of the polish settle in 1-3. Only a maximum that the
    exact steps cannot settle either (one pressed against a wall, where the
    likelihood jumps and no gradient vanishes) goes on by outer-product
    steps, as far as `POLISH_ITERS` in all, and is settled on its wall.

    `starts` (``{e: xf}``): start only these experiments again, from these
    flat vectors; the others of `sel` run from their maxima (the batch
    keeps its size, so its programs serve) and keep their estimates."""
    xf0 = []
    for e in sel:
        if starts is not None:
            xf0.append(starts[e] if e in starts else est[e].xf)
            continue
        sM0 = math.sqrt(max(2.0 * est[e].f_ls / batch.n_valid[e], 1e-16)) * float(batch.datas[e].torque_scale_Nm)
        xf0.append(np.concatenate([est[e].x, [est[e].thr, math.log(sM0), LOG_RHO_PRIOR[0], 0.0]]))
    xf0 = np.stack(xf0)
    rows = batch.rows(sel)
    walls = [_exact_velocities(batch.datas[e], batch.measured[e], batch.T_sp_s) for e in sel]
    # every round runs the whole batch (one size, one compiled program), recording the rows to do
    todo = np.array([starts is None or e in starts for e in sel])
    for budget in (_OUTER_ITERS, POLISH_ITERS - _OUTER_ITERS):
        r = eiv_fit(as_array(xf0), *rows, prior, budget)
        was_converged = np.asarray(r.converged)
        r = jax.tree.map(np.asarray, settle_on_walls(r, walls, *rows, prior))
        if budget == _OUTER_ITERS:
            shown = float(r.f[0]), float(r.gnorm[0])
        _take_eiv(batch, est, sel, r, was_converged, free_set, prior, write=todo)
        # the exact check: a positive-definite Hessian and a decrement below the tolerance
        failed = todo & np.array([not est[e].on_wall and not est[e].decrement <= DECREMENT_TOL for e in sel])
        if failed.any():
            p, exact = _polish(batch, est, sel, prior, free_set, failed)
            _take_eiv(batch, est, sel, p, p.converged, free_set, prior, exact, write=failed)
        # what neither settled goes on by outer-product steps from where the exact steps left it
        todo = todo & np.array([not est[e].converged for e in sel])
        if not todo.any():
            break
        xf0 = np.stack([est[e].xf for e in sel])
    progress("errors in variables", max(est[e].iterations for e in sel), *shown)


def _polish(batch: _Batch, est, sel, prior, free_set, active) -> tuple[NewtonResult, tuple]:
    """`eiv_polish` from the maxima of `sel` in natural units (and their
    exact gradients and Hessians, from `_take_eiv`) of the rows `active`
    (the others come back as they are), as a `NewtonResult` in the flat raw
    vector ``[x, thr, nuisance]`` again, with the exact ``(g, H)`` at its
    points."""
    layout = tuple(natural_layout(est[sel[0]].params, free_set))
    params = _stack([est[e].params for e in sel])
    _, _, data = batch.rows(sel)
    theta0 = np.stack([est[e].theta for e in sel])
    nll = np.array([est[e].nll for e in sel])
    g0, H0 = np.stack([est[e].gradient for e in sel]), np.stack([est[e].hessian for e in sel])
    theta, f, g, H, n_iter, converged = eiv_polish(theta0, params, layout, data, prior, nll, g0, H0, active)
    xf = []
    for j, e in enumerate(sel):
        raw = to_raw_jit(set_natural(est[e].params, list(layout), jnp.asarray(theta[j][: -N_NUISANCE - 1])))
        spec = filter_spec(raw, free_set - {"thr_deg_per_s"})
        xf.append(np.concatenate([np.asarray(flatten(eqx.partition(raw, spec)[0])), theta[j][-N_NUISANCE - 1 :]]))
    return NewtonResult(np.stack(xf), f, np.max(np.abs(g), axis=1), n_iter, converged), (g, H)


def _take_eiv(batch: _Batch, est, sel, r, was_converged, free_set, prior, exact=None, write=None) -> None:
    """Record the errors-in-variables results `r` (leading axis over `sel`)
    in `est`, with the exact gradient and Hessian in natural units at each
    (`exact` where the caller has them already) and the exact Newton
    decrement (thr held on a wall). `write` (`(len(sel),)` bools, default
    all) picks the rows recorded; the others keep their estimates, and the
    exact programs still run over every row of `sel` (one batch size, one
    compiled program)."""
    write = np.ones(len(sel), bool) if write is None else np.asarray(write, bool)
    for j, e in enumerate(sel):
        if not write[j]:
            continue
        x_e, thr_e, log_sM, log_rho, logit_q = eiv_split(r.x[j])
        est[e].x, est[e].thr = x_e, float(thr_e)
        est[e].iterations += int(r.n_iter[j])
        est[e].gnorm = float(r.gnorm[j])
        est[e].nuisance = [float(thr_e), float(log_sM), float(log_rho), float(logit_q)]
        est[e].xf, est[e].nll = r.x[j], float(r.f[j])
        est[e].on_wall = bool(r.converged[j]) and not bool(was_converged[j])
    layout = None
    for e in sel:
        est[e].params = _params_at(as_array(est[e].x), batch.templates[e], batch.fixeds[e], as_array(est[e].thr))
        if layout is None:  # one layout: the experiments of a batch share their free parameters' shapes
            layout = natural_layout(est[e].params, free_set)
        est[e].theta = np.concatenate([np.asarray(_natural_vector(est[e].params, layout)), est[e].nuisance])
    _, _, data = batch.rows(sel)
    theta, params = np.stack([est[e].theta for e in sel]), _stack([est[e].params for e in sel])
    if exact is None:
        exact = eiv_gradient_hessian(as_array(theta), params, tuple(layout), data, prior)
    g, H = (np.asarray(z) for z in exact)
    for j, e in enumerate(sel):
        if not write[j]:
            continue
        est[e].gradient, est[e].hessian = g[j], H[j]
        est[e].decrement = exact_decrement(g[j], H[j], held=(-N_NUISANCE - 1,) if est[e].on_wall else ())
        # converged is the exact check's verdict: a positive-definite Hessian, a small decrement
        est[e].converged = bool(r.converged[j]) if est[e].on_wall else est[e].decrement <= DECREMENT_TOL


def _eiv_errors(batch: _Batch, est, params, sel, prior, free_set, warnings_out) -> tuple[dict, dict]:
    """Standard errors, correlations, covariance and the thr interval of the
    experiments `sel` from the exact Hessian of the likelihood at their
    maxima (`_take_eiv`): ``{e: [se, corr, labels, covariance, interval]}``,
    and ``{e: xf}`` for the experiments whose thr profile found a point
    better than their maximum (`eiv.thr_intervals`), its flat vector."""
    layout = natural_layout(params[sel[0]], free_set)
    labels = natural_labels(layout) + ["thr_deg_per_s"]
    theta = np.stack([est[e].theta for e in sel])
    p_sel = _stack([params[e] for e in sel])
    template, fixed, data = batch.rows(sel)
    H = np.stack([est[e].hessian for e in sel])
    i_thr = len(labels) - 1
    # thr's standard error from the curvature, where it has one, for its interval's ridge
    sds = [float(np.sqrt(inverse_curvature(H[j])[i_thr, i_thr])) for j in range(len(sel))]
    gaps = [velocity_gap(batch.v_recs[e], est[e].thr) for e in sel]
    ridge = thr_profile_intervals(theta, H, i_thr, sds, gaps, p_sel, tuple(layout), data, prior)
    intervals, best = thr_intervals(
        ridge,
        [est[e].thr for e in sel],
        [est[e].nll for e in sel],
        as_array(np.stack([est[e].xf for e in sel])),
        template,
        fixed,
        data,
        prior,
        [velocity_noise_sd(batch.sigma[e], batch.T_sp_s) for e in sel],
    )
    errors = {}
    for j, e in enumerate(sel):
        lo, hi = intervals[j]
        # where the profile is flatter than the curvature says (a maximum against an imposed
        # trial's exact velocity), the interval's width is the honest error bar, and the other
        # parameters carry it through their dependence on thr
        thr_sd = float(np.nanmax([sds[j], (hi - lo) / (2.0 * _Z_95)]))
        if math.isfinite(thr_sd):
            cov = covariance_given_thr_sd(H[j], i_thr, thr_sd)[:-N_NUISANCE, :-N_NUISANCE]
        else:  # an unbounded interval: s is local, so the curvature's error bars, and thr's infinite (below)
            cov = inverse_curvature(H[j])[:-N_NUISANCE, :-N_NUISANCE]
        sd = np.sqrt(np.clip(np.diag(cov), 0, None))
        ok = np.isfinite(sd) & (np.diag(cov) > 0)
        for lab, good in zip(labels, ok, strict=True):
            if not good:
                warnings_out[e].append(f"parameter {lab} is not identifiable from these data (no standard error)")
        sd = np.where(ok, sd, np.nan)
        corr = uncertainty.correlation(cov)
        warnings_out[e].extend(uncertainty.correlation_warnings(corr, labels))
        se = se_dict(layout, sd[:-1])
        se["thr_deg_per_s"] = float(sd[-1]) if math.isfinite(thr_sd) else thr_sd
        sM2 = (math.exp(est[e].nuisance[1]) / float(batch.datas[e].torque_scale_Nm)) ** 2
        cov_obj = uncertainty.Covariance(tuple(labels), cov, ok, sM2, np.where(batch.measured[e], batch.sigma[e], 0.0))
        errors[e] = [se, corr, labels, cov_obj, intervals[j]]
    return errors, {e: best[j][1] for j, e in enumerate(sel) if best[j] is not None}


def _least_squares_errors(batch: _Batch, e, params, thr, free_set, warnings_out):
    """The loss and the Gauss-Newton error bars of experiment e's
    least-squares fit, thr's interval the gap that holds it:
    ``(loss, [se, corr, labels, covariance, interval])``."""
    data = batch.datas[e]
    jac = _teacher_jacobians(params, data, free_set)
    # the residuals of the error bars' Jacobian give the loss: no second compiled program
    f = _finite_loss(float(loss_exact(params, data)) if jac is None else jac[0])
    jac = None if jac is None else jac[1:]
    se, corr, labels, cov = _standard_errors(
        params, data, None, free_set, batch.experiments[e], batch.given[e], warnings_out, jac=jac, load_noise=batch.noise[e]
    )
    gap = thr_gap(batch.v_recs[e], batch.v_free[e], thr)
    return f, [se, corr, labels, cov, gap if math.isfinite(gap[0]) else (0.0, gap[1])]


def _message(est: _Estimate) -> str:
    if est.message is not None:
        return est.message
    if not est.converged:
        return f"not converged: gradient max-norm {est.gnorm:.2e} after {est.iterations} iterations"
    if est.on_wall:
        return (
            f"converged: errors-in-variables likelihood, its maximum on the wall thr = {est.thr:.6g} deg/s "
            "(an imposed trial's exact velocity)"
        )
    if est.eiv:
        return f"converged: errors-in-variables likelihood (Newton decrement below {DECREMENT_TOL:g} nats)"
    return f"converged: least squares, gradient max-norm {est.gnorm:.2e}"


def _keep_finite_maxima(batch: _Batch, est, sel, prior, least_squares, warnings_out):
    """The experiments of `sel` whose errors-in-variables search ended at a
    finite point, their priors and their losses (`loss_exact`). The others (the search ran away: a
    non-finite parameter, likelihood, gradient, Hessian or loss, seen on experiments with load
    trials only) get their least-squares estimate back, reported as not
    converged with a warning, never a NaN or an exception."""
    kept, losses = [], {}
    for j, e in enumerate(sel):
        x = est[e]
        finite = (
            x.xf is not None
            and bool(np.all(np.isfinite(x.xf)))
            and math.isfinite(x.nll)
            # the error bars need the exact curvature at the maximum
            and all(z is not None and bool(np.all(np.isfinite(z))) for z in (x.gradient, x.hessian))
        )
        if finite:
            losses[e] = float(loss_exact(x.params, batch.datas[e]))
            finite = math.isfinite(losses[e])
        if finite:
            kept.append(j)
            continue
        thr = x.thr
        est[e] = dataclasses.replace(
            least_squares[e],
            eiv=False,
            converged=False,
            message="not converged: the errors-in-variables likelihood's maximum was not found; least-squares estimate",
        )
        warnings_out[e].append(
            f"the errors-in-variables likelihood's maximum was not found (its search ran away, thr {thr:.4g} deg/s); "
            "the least-squares estimate is reported, and its error bars ignore the angle noise's effect on the branches"
        )
    return [sel[j] for j in kept], (_take(prior, kept) if kept else None), {sel[j]: losses[sel[j]] for j in kept}


def _fit_dynamic_teacher(experiments, inits, datas, free_set, angle_noise_deg, progress, n_starts, seed) -> list[FitResult]:
    """The dynamic factor with thr free, by teacher forcing, for experiments
    of one layout together: the global profile over thr, the
    Levenberg-Marquardt polish, and with angle noise the errors-in-variables
    maximum likelihood; every compiled stage runs over all experiments at once."""
    batch = _Batch.pack(experiments, inits, datas, free_set, angle_noise_deg)
    E = len(experiments)
    # the errors-in-variables stage's programs compile beside the thr search (on a second core)
    noisy = [e for e in range(E) if _noisy(batch, e)]
    noisy_prior = _eiv_priors(batch, noisy) if noisy else None
    if noisy:
        _eiv_compile_ahead(batch, noisy, noisy_prior, free_set)
    found = _search_thr(batch, progress, n_starts, seed)
    warnings_out = [_thr_warnings(batch.v_recs[e], found[e].thr, found[e], batch.sigma[e]) for e in range(E)]
    est = _least_squares_estimates(batch, found)
    sel = [e for e in range(E) if est[e].eiv]
    prior = noisy_prior if sel == noisy else _eiv_priors(batch, sel) if sel else None
    losses: dict[int, float] = {}
    if sel:
        least_squares = {e: dataclasses.replace(est[e]) for e in sel}
        _eiv_stage(batch, est, sel, prior, free_set, progress)
        sel, prior, losses = _keep_finite_maxima(batch, est, sel, prior, least_squares, warnings_out)
    params = [
        est[e].params
        if est[e].params is not None
        else _params_at(jnp.asarray(est[e].x), batch.templates[e], batch.fixeds[e], jnp.asarray(est[e].thr))
        for e in range(E)
    ]
    f_final: list[float] = [losses.get(e, math.nan) for e in range(E)]
    kept_warnings = [list(w) for w in warnings_out]
    errors, better = _eiv_errors(batch, est, params, sel, prior, free_set, warnings_out) if sel else ({}, {})
    if better:
        # thr's profile beat the maximum (it stopped at a local one): once more from the profile's best point,
        # kept where it ends higher
        before = {e: dataclasses.replace(est[e]) for e in better}
        _eiv_stage(batch, est, sel, prior, free_set, progress, starts=better)
        warnings_out[:] = kept_warnings  # the error bars' warnings come again from the second pass
        for e in better:
            if not est[e].nll < before[e].nll:
                est[e] = before[e]
            else:
                params[e] = est[e].params
                f_final[e] = float(loss_exact(est[e].params, batch.datas[e]))
                warnings_out[e].append(
                    f"the likelihood's first maximum (thr {before[e].thr:.4g} deg/s) was a local one: thr's profile found "
                    f"a better point, and the search from there ended {before[e].nll - est[e].nll:.3g} nats higher"
                )
        errors, _ = _eiv_errors(batch, est, params, sel, prior, free_set, warnings_out)
    for e in range(E):
        if e not in errors:
            f_final[e], errors[e] = _least_squares_errors(batch, e, params[e], est[e].thr, free_set, warnings_out[e])
    for e in sel:  # with angle noise: whether thr's interval can be trusted (identify.sliding)
        said = sliding_warning(params[e], experiments[e])
        if said is not None:
            warnings_out[e].append(said)
    for e in range(E):  # a noise level the error bars assume that the angles contradict, or none estimable
        if batch.noise[e] is not None and batch.noise[e].warning is not None:
            warnings_out[e].append(batch.noise[e].warning)
    messages = [_message(x) for x in est]
    progress.done(messages[0] if E == 1 else f"{sum(x.converged for x in est)} of {E} fits converged")
    return [
        FitResult(
            params=params[e],
            loss=f_final[e],
            iterations=est[e].iterations,
            evaluations=est[e].iterations,
            converged=est[e].converged,
            standard_errors=errors[e][0],
            thr_interval_deg_per_s=errors[e][4],
            correlation=errors[e][1],
            correlation_labels=tuple(errors[e][2]),
            warnings=tuple(warnings_out[e]),
            message=messages[e],
            method="teacher",
            covariance=errors[e][3],
            angle_noise_deg=None if batch.noise[e] is None else batch.noise[e].sd_deg,
            angle_noise_source=None if batch.noise[e] is None else batch.noise[e].source,
        )
        for e in range(E)
    ]
