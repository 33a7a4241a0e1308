"""The paper's classical identification procedure (Methods B, steps 1-8),
as functions on recordings.

Each step works on the trials of one protocol, recognised from the
recordings themselves (not from trial names):

| protocol | recognised as | step |
|---|---|---|
| isometric trains | isometric trials at one angle with several pulse widths | 1: recruitment curve |
| passive sinusoid | imposed trials without stimulation, angle moving | 3: C_p by regression, M_p0 from rest |
| isometric bursts | isometric trials at the maximal pulse width | 4: f_angle, eq. (16) |
| loaded trains | load trials at a submaximal level | 4: f_angle, eq. (17) |
| isokinetic ramps | imposed trials with stimulation, angle moving | 5-8: f_velocity, tau, thr |
| loaded maximal bursts | load trials at the maximal pulse width | 5-7: f_velocity (18), a |

Step 2 (the angular range) is the span of the recorded angles.

Every torque is split as the model does: ``M_k = A_k*f_angle(phi_k)*fv_k +
M_p0 - phi_k/C_p`` with ``A`` from recursion (2) on the recorded inputs, so a
velocity-factor point is ``fv_k = (M_k - M_p(phi_k)) / (A_k*f_angle(phi_k))``
with ``v_k`` from (4). Regressions are done in the torque domain (residual
``M_a - A*f_angle*fv``, no division), so samples of small activation weigh
little instead of blowing up.

`a` is chosen to minimise the hysteresis of (velocity, f_velocity) in the
maximal loaded bursts: above the threshold the factor is a single-valued
line of v, and with a wrong `a` the estimated activation leads or lags the
true one, so the rising and falling parts of the contraction fall on two
different curves. The criterion is the torque-domain residual of the best
line through the above-threshold points (below the threshold the dynamic
factor is hysteretic by design, eq. 19, so those points are left out).

The procedure is NumPy around the core's own rules (the activation
recursion, the velocity factors, the recruitment, angle and passive curves,
called jitted on the recordings): it runs once, on a few thousand samples,
before the gradient fit (`diffmuscle.identify.fit`) polishes its result.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Literal, NamedTuple

import equinox as eqx
import jax
import numpy as np
from jax import Array

from .._dtypes import as_array
from ..errors import InputError
from ..experiment import Experiment, Trial, pad_last, padded_length
from ..params import MAX_ABS_SLOPE_S_PER_DEG, Dynamic, FAngle, MuscleParams, Passive, Recruitment, TwoLine
from ..simulate import simulate_activation, simulate_velocity_factor
from .checks import shared_pulse_width_problem

__all__ = [
    "ClassicalResult",
    "VelocityPoints",
    "classical_fit",
    "activation",
    "recruitment_from_trains",
    "angular_range",
    "passive_from_sinusoid",
    "f_angle_from_bursts",
    "f_angle_from_loaded_trains",
    "fit_f_angle_knots",
    "activation_from_isometric_rise",
    "activation_from_hysteresis",
    "ramp_summaries",
    "velocity_lines",
    "two_line_regression",
    "tau_from_rise",
    "threshold_between_velocities",
    "dynamic_factor",
    "PROTOCOL_NAMES",
]

# How the notes and errors name each protocol.
PROTOCOL_NAMES = {
    "trains": "isometric trains (isometric trials at one angle with several pulse widths; step 1, the recruitment curve)",
    "passive": "passive sinusoid (an imposed trial without stimulation and a moving angle; step 3, C_p and M_p0)",
    "bursts": "isometric bursts (isometric trials at the maximal pulse width; step 4, f_angle (16))",
    "loaded_trains": "loaded trains (load trials at a submaximal level; step 4, f_angle (17))",
    "ramps": "isokinetic ramps (imposed trials with stimulation and a moving angle; steps 5-8, f_velocity, tau, thr)",
    "loaded_bursts": "loaded maximal bursts (load trials at the maximal pulse width; steps 5-7, f_velocity (18) and a)",
}

# Defaults where a protocol is missing (allow_missing=True): Table I's typical values (docs/model.md, "Parameters").
_DEFAULT_VELOCITY = {"h1": 0.7, "h2_s_per_deg": 0.0, "h3_s_per_deg": 0.03, "tau_s": 1.0, "thr_deg_per_s": 8.0}
_DEFAULT_C_P = 1000.0
_DEFAULT_F_ANGLE_NM = 0.2

_STEADY_S = 1.0  # s: the steady part of a train is its last second of stimulation
_MIN_TRAIN_S = 2.0  # s: a train must last this long to reach its steady torque
_MIN_PRE_RAMP_S = 1.0  # s: isometric stimulation before a ramp (activation at steady state)
_MOVING_DEG = 1.0  # deg: an imposed trial whose angle spans less is isometric


# --------------------------------------------------------------------------- results


class VelocityPoints(NamedTuple):
    """The (velocity, f_velocity) points of eq. (18), for plotting Fig. 10.

    Arrays of shape `(P,)`: `velocity_deg_per_s` (v_k, eq. 4), `fv`
    (``M_a/(A*f_angle)``), `trial` (the trial's name), `source` (``"ramp"``
    or ``"load"``). Only samples with ``A*f_angle`` above a third of its
    maximum are kept (the ratio is meaningless near zero activation).
    """

    velocity_deg_per_s: np.ndarray
    fv: np.ndarray
    trial: np.ndarray
    source: np.ndarray


@dataclasses.dataclass(frozen=True)
class ClassicalResult:
    """What [`classical_fit`][] returns.

    **Fields:**
    - `params`: a [`MuscleParams`][] of the requested velocity kind.
    - `notes`: what was estimated from what, and what was missing (list of str).
    - `points`: the (velocity, f_velocity) points of (18), a [`VelocityPoints`][].
    - `thr_interval_deg_per_s`: ``(lo, hi)``, the gap between recorded
      velocities that holds the threshold (dynamic kind), else None.
    - `angular_range_deg`: ``(lo, hi)`` of the recorded angles (step 2).
    - `a_isometric`: `a` from the rise of isometric torque (a cross-check).
    - `missing`: the protocols the experiment lacks (keys of
      `PROTOCOL_NAMES`), for which stated defaults were used; isometric or
      load trials that are there but all at one pulse width are not
      missing trains: a note says they share one width
      (`checks.shared_pulse_width_problem`).
    """

    params: MuscleParams
    notes: list[str]
    points: VelocityPoints
    thr_interval_deg_per_s: tuple[float, float] | None
    angular_range_deg: tuple[float, float]
    a_isometric: float | None
    missing: tuple[str, ...] = ()


# --------------------------------------------------------------------------- numerics on recordings


# The core's rules run on recordings: each call pads its samples (the last
# one repeated; the scans are causal, so the kept samples are unchanged) to a
# multiple of `experiment.PAD_IMPOSED`, so that recordings of different
# lengths share one compiled program.


class _Stacked(NamedTuple):
    """Recordings of different lengths as one array: `x` of shape `(R, M)`
    (each padded with its last sample) and their lengths `n`."""

    x: np.ndarray
    n: tuple[int, ...]

    @classmethod
    def of(cls, xs: Sequence[np.ndarray]) -> _Stacked:
        m = padded_length(max(np.shape(x)[0] for x in xs))
        return cls(np.stack([pad_last(np.asarray(x, dtype=float), m) for x in xs]), tuple(np.shape(x)[0] for x in xs))

    def split(self, y) -> list[np.ndarray]:
        """Rows of `y` (shape `(R, M)`) cut back to their recordings' lengths."""
        y = np.asarray(y)
        return [y[i, :n] for i, n in enumerate(self.n)]


def activation(u: np.ndarray, a: float) -> np.ndarray:
    """Recursion (2) from rest (the core's [`simulate_activation`][]) on a
    recording.

    **Arguments:** `u`: recruitment u_k, shape `(N,)`; `a`: the pole.
    **Returns:** A_k, shape `(N,)`.
    """
    return _activations(_Stacked.of([u]), a)[0]


def _activations(us: _Stacked, a: float) -> list[np.ndarray]:
    """Recursion (2) from rest on each of several recordings, in one call."""
    return us.split(simulate_activation(a, us.x))


def _factor(f_velocity, v: np.ndarray, T_sp: float) -> np.ndarray:
    """The velocity factor `f_velocity` run along a recording from rest (the
    core's [`simulate_velocity_factor`][])."""
    vs = _Stacked.of([v])
    return vs.split(simulate_velocity_factor(f_velocity, vs.x, T_sp))[0]


@eqx.filter_jit
def _apply_curve(curve, x):
    return curve(x)


def _on_samples(curve, x) -> np.ndarray:
    """A core curve (recruitment, f_angle, passive torque) at a recording's samples."""
    x = np.asarray(x, dtype=float)
    return np.asarray(_apply_curve(curve, pad_last(x)))[: x.shape[0]]


def dynamic_factor(v: np.ndarray, h1, h2, tau, thr, T_sp: float) -> np.ndarray:
    """Eq. (19) along a recording from rest (``s_{-1} = +inf``): ``s_k`` is
    the time since the last sample with ``v > thr``."""
    return _factor(Dynamic(h1, h2, tau, thr), v, T_sp)


def _golden(f: Callable[[float], float], lo: float, hi: float, n_grid: int = 41, tol: float = 1e-10) -> float:
    """Minimise a scalar function on [lo, hi]: a grid, then golden sections
    around the best grid point (the criteria here are not convex far out)."""
    xs = np.linspace(lo, hi, n_grid)
    fs = np.array([f(x) for x in xs])
    i = int(np.argmin(fs))
    a, b = xs[max(i - 1, 0)], xs[min(i + 1, n_grid - 1)]
    g = (math.sqrt(5.0) - 1.0) / 2.0
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = f(c), f(d)
    while b - a > tol * (1.0 + abs(a) + abs(b)):
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = f(d)
    x = 0.5 * (a + b)
    return float(x if f(x) <= fs[i] else xs[i])


def _pav(y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Isotonic (non-decreasing) least-squares fit by pool-adjacent-violators."""
    blocks: list[list[float]] = []  # [value, weight, count]
    for yi, wi in zip(y, w, strict=True):
        blocks.append([float(yi), float(wi), 1])
        while len(blocks) > 1 and blocks[-2][0] > blocks[-1][0]:
            v2, w2, n2 = blocks.pop()
            v1, w1, n1 = blocks.pop()
            blocks.append([(v1 * w1 + v2 * w2) / (w1 + w2), w1 + w2, n1 + n2])
    return np.concatenate([np.full(n, v) for v, _, n in blocks])


# --------------------------------------------------------------------------- one trial, decomposed


def _stim(trial: Trial) -> np.ndarray:
    return trial.pulse_width_us if trial.pulse_width_us is not None else trial.u


def _window(trial: Trial) -> tuple[int, int] | None:
    """First and last stimulated sample (stimulation > 0), or None."""
    on = np.nonzero(_stim(trial) > 0)[0]
    if on.size == 0:
        return None
    return int(on[0]), int(on[-1])


def _level(trial: Trial) -> float:
    """The trial's stimulation level: the median pulse width (or u) while stimulated."""
    w = _window(trial)
    if w is None:
        return 0.0
    s = _stim(trial)[w[0] : w[1] + 1]
    return float(np.median(s[s > 0]))


def _u(trial: Trial, rec: Recruitment) -> np.ndarray:
    if trial.u is not None:
        return np.asarray(trial.u, dtype=float)
    return _on_samples(rec, trial.pulse_width_us)


def _stimulated_u(trial: Trial, rec: Recruitment) -> float:
    """The median u over the stimulated window (first to last stimulated sample)."""
    k_on, k_off = _window(trial)
    return float(np.median(_u(trial, rec)[k_on : k_off + 1]))


def _velocity(trial: Trial, T: float) -> np.ndarray:
    phi = trial.angle_deg
    return np.concatenate([[0.0], np.diff(phi)]) / T


def _f_angle_np(fa: FAngle, angle):
    return _on_samples(fa, angle)


def _passive_np(passive: Passive, angle):
    return _on_samples(passive, angle)


class _Decomposed(NamedTuple):
    """A trial split as the model does: ``Ma = drive*fv``, drive = A*f_angle."""

    trial: Trial
    v: np.ndarray
    Ma: np.ndarray
    A: np.ndarray
    drive: np.ndarray


def _decompose(trial: Trial, T: float, rec: Recruitment, a: float, fa: FAngle, passive: Passive) -> _Decomposed:
    A = activation(_u(trial, rec), a)
    Ma = trial.torque_Nm - _passive_np(passive, trial.angle_deg)
    return _Decomposed(trial, _velocity(trial, T), Ma, A, A * _f_angle_np(fa, trial.angle_deg))


# --------------------------------------------------------------------------- sorting an experiment into protocols


@dataclasses.dataclass
class _Protocols:
    trains: list[Trial]
    passive: list[Trial]
    bursts: list[Trial]
    loaded_trains: list[Trial]
    ramps: list[Trial]
    loaded_bursts: list[Trial]
    isometric: list[Trial]  # every stimulated isometric trial (the rise of torque gives a cross-check of a)


def _check_finite(experiment: Experiment) -> None:
    for t in experiment.trials:
        cols = {"t_s": t.t_s, "angle_deg": t.angle_deg, "torque_Nm": t.torque_Nm}
        cols["pulse_width_us" if t.pulse_width_us is not None else "u"] = _stim(t)
        for col, x in cols.items():
            x = np.asarray(x, dtype=float)
            bad = np.nonzero(~np.isfinite(x))[0]
            if bad.size:
                k = int(bad[0])
                raise InputError(
                    f"trial {t.name!r} ({t.file}): sample {k} (CSV row {k + 2}), column {col}: {x[k]} (NaN or infinite)"
                )
        if t.n_samples < 2:
            raise InputError(f"trial {t.name!r} ({t.file}): {t.n_samples} sample(s); every protocol needs at least 2")


def _fill_nan(experiment: Experiment) -> tuple[Experiment, list[str]]:
    """Fill NaN or infinite samples by linear interpolation in time (the
    procedure's sums need every sample; the gradient fit masks them instead)."""
    trials, notes = [], []
    for t in experiment.trials:
        k = np.arange(t.n_samples)
        changes, count = {}, 0
        stim_name = "pulse_width_us" if t.pulse_width_us is not None else "u"
        for col in ("angle_deg", "torque_Nm", stim_name):
            x = np.asarray(getattr(t, col), dtype=float)
            bad = ~np.isfinite(x)
            if bad.any():
                if bad.all():
                    raise InputError(f"trial {t.name!r} ({t.file}): column {col} has no finite sample")
                changes[col] = np.where(bad, np.interp(k, k[~bad], x[~bad]), x)
                count += int(bad.sum())
        if not np.all(np.isfinite(t.t_s)):
            changes["t_s"] = k * float(experiment.T_sp_s)
        if changes:
            notes.append(f"trial {t.name!r}: {count} NaN or infinite sample value(s) filled by linear interpolation")
            t = t.replace(**changes)
        trials.append(t)
    return Experiment(experiment.T_sp_s, tuple(trials)), notes


def _moving(trial: Trial) -> bool:
    return float(np.ptp(trial.angle_deg)) >= _MOVING_DEG


def _sort(experiment: Experiment) -> _Protocols:
    iso, passive, ramps, loads = [], [], [], []
    for t in experiment.trials:
        stimulated = _window(t) is not None
        if t.protocol == "load":
            if stimulated:
                loads.append(t)
        elif t.protocol == "imposed" and _moving(t):
            (ramps if stimulated else passive).append(t)
        elif stimulated:
            iso.append(t)
        # An unstimulated trial that does not move is rest data only (step 3's M_p0).
    # Trains: the angle with the most distinct pulse widths (pulse widths, not u:
    # the recruitment curve maps pulse widths).
    by_angle: dict[float, list[Trial]] = {}
    for t in iso:
        if t.pulse_width_us is not None:
            by_angle.setdefault(round(float(np.median(t.angle_deg)), 6), []).append(t)
    trains: list[Trial] = []
    if by_angle:
        best = max(by_angle.values(), key=lambda ts: len({round(_level(t), 9) for t in ts}))
        if len({round(_level(t), 9) for t in best}) >= 2:
            trains = best
    levels = [_level(t) for t in experiment.trials if t.pulse_width_us is not None and _window(t) is not None]
    pw_max = max(levels) if levels else None

    def maximal(t: Trial) -> bool:
        if t.u is not None:
            return _level(t) >= 1.0 - 1e-9
        return pw_max is not None and _level(t) >= pw_max * (1.0 - 1e-9)

    return _Protocols(
        trains=trains,
        passive=passive,
        bursts=[t for t in iso if maximal(t)],
        loaded_trains=[t for t in loads if not maximal(t)],
        ramps=ramps,
        loaded_bursts=[t for t in loads if maximal(t)],
        isometric=iso,
    )


# --------------------------------------------------------------------------- step 1: recruitment


def _steady_minus_rest(trial: Trial, T: float, what: str) -> float:
    """Mean torque over the last second of stimulation minus the mean rest
    torque before it (N*m); checks the trial is long enough."""
    k_on, k_off = _window(trial)
    n_steady = max(1, int(round(_STEADY_S / T)))
    dur = (k_off - k_on + 1) * T
    if dur < _MIN_TRAIN_S - 1e-9:
        raise InputError(
            f"trial {trial.name!r} ({what}): stimulation lasts {dur:g} s; this step needs at least {_MIN_TRAIN_S:g} s "
            f"of constant stimulation to reach the steady torque"
        )
    M = trial.torque_Nm
    # Samples 0..k_on are at rest: A_k depends on u up to k-1.
    return float(np.mean(M[k_off - n_steady + 1 : k_off + 1]) - np.mean(M[: k_on + 1]))


def _rest_noise_sd(trials: Sequence[Trial]) -> float:
    """Pooled sd (N*m) of the rest torque before stimulation of isometric trials."""
    res = []
    for t in trials:
        k_on = _window(t)[0]
        if k_on >= 1:
            r = t.torque_Nm[: k_on + 1]
            res.append(r - r.mean())
    if not res:
        return 0.0
    r = np.concatenate(res)
    dof = max(r.size - len(res), 1)
    return float(np.sqrt(np.sum(r * r) / dof))


def recruitment_from_trains(
    trains: Sequence[Trial], T_sp_s: float, knots_us: Sequence[float] | None = None
) -> tuple[Recruitment, list[str]]:
    """Step 1: the isometric recruitment curve from constant trains at one angle.

    The steady torque minus the rest torque of each train, normalised by that
    of the strongest train, is u at its pulse width (the activation settles at
    u, eq. 2, and the angle and velocity factors are the same in every train).
    The points are made monotone (pool-adjacent-violators). Knots: the train
    pulse widths, with u = 0 at the threshold (the widest train with no torque
    above the noise, else a linear extrapolation to u = 0) and u = 1 at
    saturation (the narrowest train with the maximal torque); or the given
    `knots_us` (first = threshold, last = saturation), interpolated.

    **Returns:** ``(Recruitment, notes)``.
    """
    pws = np.array([_level(t) for t in trains])
    dM = np.array([_steady_minus_rest(t, T_sp_s, "isometric train") for t in trains])
    levels, inv = np.unique(np.round(pws, 9), return_inverse=True)
    counts = np.bincount(inv).astype(float)
    dM_mean = np.bincount(inv, weights=dM) / counts
    names = ", ".join(repr(t.name) for t in trains)
    # The monotone fit first, then the normalisation by its top (the widest train's pooled value):
    # normalised by the largest raw value, a non-monotone set of points (torque falling with the
    # pulse width) pooled below 1 and left no train at saturation.
    dM_mono = _pav(dM_mean, counts)
    top = float(dM_mono[-1])
    # The noise of one steady-minus-rest difference (N*m): 3 sd of the rest torque, over the means of
    # the steady second and of the rest before it.
    sd = _rest_noise_sd(trains)
    n_steady = max(1, int(round(_STEADY_S / T_sp_s)))
    noise = 3.0 * sd * math.sqrt(2.0 / n_steady)
    if not top > noise:
        raise InputError(
            f"isometric trains {names}: no train produces torque above its rest torque by more than the rest noise (the "
            f"largest steady-minus-rest torque of a monotone fit over the pulse widths is {top:.3g} N*m, the noise "
            f"{noise:.3g} N*m); "
            "the recruitment curve is undefined"
        )
    u = dM_mono / top
    tol = max(noise / top, 1e-9)  # the noise in units of u
    notes = []
    zero = np.nonzero(u <= tol)[0]
    if zero.size:
        i0 = int(zero[-1])
        thr_us = float(levels[i0])
    else:
        i0 = -1
        if levels.size < 2:
            raise InputError("isometric trains: a single train above threshold cannot locate the threshold")
        slope = (u[1] - u[0]) / (levels[1] - levels[0])
        thr_us = float(max(levels[0] - u[0] / slope, 0.0)) if slope > 0 else 0.0
        notes.append(f"recruitment: no train at or below threshold; threshold {thr_us:.4g} us by linear extrapolation")
    i1 = int(np.nonzero(u >= 1.0 - tol)[0][0])  # never empty: u[-1] = 1
    if i1 <= i0:
        # within twice the noise the same train is both at threshold and at saturation: the knots
        # would not increase
        raise InputError(
            f"isometric trains {names}: the rise of steady torque with the pulse width ({top:.3g} N*m) is within "
            f"twice the rest noise ({noise:.3g} N*m), so threshold and saturation cannot be told apart; the "
            "recruitment curve is undefined"
        )
    inner_pw, inner_u = levels[i0 + 1 : i1], u[i0 + 1 : i1]
    keep = (inner_u > tol) & (inner_u < 1.0 - tol)
    inner_pw, inner_u = inner_pw[keep], inner_u[keep]
    # Pooled (equal) values from the monotone fit become one knot.
    if inner_u.size:
        uu, first = np.unique(inner_u, return_index=True)
        inner_pw = np.array([inner_pw[inner_u == x].mean() for x in uu])
        inner_u = uu
    pw_pts = np.concatenate([[thr_us], inner_pw, [levels[i1]]])
    u_pts = np.concatenate([[0.0], inner_u, [1.0]])
    if knots_us is None:
        knots, uk = pw_pts, u_pts
        notes.append(
            f"recruitment: {len(trains)} isometric trains at {levels.size} pulse widths, steady torque normalised; "
            f"threshold {thr_us:.4g} us, saturation {levels[i1]:.4g} us"
        )
    else:
        knots = np.asarray(knots_us, dtype=float)
        if knots.ndim != 1 or knots.size < 2 or np.any(np.diff(knots) <= 0):
            raise InputError(f"recruitment_knots_us must be at least 2 strictly increasing pulse widths, got {list(knots)}")
        uk = np.interp(knots, pw_pts, u_pts)
        uk[0], uk[-1] = 0.0, 1.0
        bad = np.nonzero(np.diff(uk) <= 0)[0]
        if bad.size:
            raise InputError(
                f"recruitment_knots_us: the trains give no increase of u between knots {knots[bad[0]]:g} and "
                f"{knots[bad[0] + 1]:g} us (u = {uk[bad[0]]:.3g}, {uk[bad[0] + 1]:.3g}); choose knots between threshold "
                f"{thr_us:.4g} us and saturation {levels[i1]:.4g} us"
            )
        notes.append(
            f"recruitment: trains interpolated at the given knots {list(knots)} us (first = threshold, last = saturation)"
        )
    return Recruitment(knots, uk), notes


# --------------------------------------------------------------------------- step 2: angular range


def angular_range(trials: Sequence[Trial]) -> tuple[float, float]:
    """Step 2: the span (deg) of the recorded angles of `trials`."""
    if not trials:
        raise InputError("angular range: no trials")
    return float(min(np.min(t.angle_deg) for t in trials)), float(max(np.max(t.angle_deg) for t in trials))


# --------------------------------------------------------------------------- step 3: passive


def _rest_samples(trials: Sequence[Trial]) -> tuple[np.ndarray, np.ndarray]:
    """(angle, torque) of every sample with zero activation: whole unstimulated
    trials and the samples up to the first stimulus of the others."""
    angs, tqs = [], []
    for t in trials:
        w = _window(t)
        n = t.n_samples if w is None else w[0] + 1
        angs.append(t.angle_deg[:n])
        tqs.append(t.torque_Nm[:n])
    return np.concatenate(angs), np.concatenate(tqs)


def passive_from_sinusoid(sinusoids: Sequence[Trial], rest_trials: Sequence[Trial] = ()) -> tuple[Passive, list[str]]:
    """Step 3: C_p by linear regression of torque on angle, ``M = M_p0 -
    phi/C_p`` (no activation), over the passive sinusoid(s) and the rest
    samples of `rest_trials` (the samples before their first stimulus: they
    are passive too, and isometric bursts at several angles widen the angle
    range: about 2.5 times smaller errors than the sinusoid alone with the
    standard set); M_p0 from rest: the mean of ``M + phi/C_p`` over those
    samples (the regression's intercept). With no `rest_trials` this is the
    paper's regression on the sinusoid alone.

    **Returns:** ``(Passive, notes)``.
    """
    for t in sinusoids:
        if t.n_samples < 10:
            raise InputError(f"trial {t.name!r} (passive sinusoid): {t.n_samples} samples; the regression needs at least 10")
    ra, rt = _rest_samples(list(rest_trials)) if rest_trials else (np.zeros(0), np.zeros(0))
    sa = np.concatenate([t.angle_deg for t in sinusoids])
    st = np.concatenate([t.torque_Nm for t in sinusoids])
    ang, tq = np.concatenate([sa, ra]), np.concatenate([st, rt])
    slope, _ = np.polyfit(ang, tq, 1)
    names = ", ".join(repr(t.name) for t in sinusoids)
    sine_slope = float(np.polyfit(sa, st, 1)[0])
    if not slope < 0:
        # the regression pools the rest samples of the other trials: name them, and say what the
        # sinusoid alone gives, so a fault in another trial is not blamed on the sinusoid
        rest = ", ".join(repr(t.name) for t in rest_trials)
        over = f" and the rest samples (before the first stimulus) of {rest}" if ra.size else ""
        alone = f"; the sinusoid alone gives {sine_slope:.3g} N*m/deg" if ra.size else ""
        raise InputError(
            f"passive sinusoid {names}{over}: the passive torque does not fall with the angle (slope {slope:.3g} "
            f"N*m/deg over {ang.size} samples{alone})"
        )
    C_p = -1.0 / slope
    M_p0 = float(np.mean(tq + ang / C_p))
    sine_only = -1.0 / sine_slope
    notes = [
        f"passive: C_p = {C_p:.5g} deg/(N*m) by regression over {sa.size} samples of {names} and {ra.size} rest samples "
        f"of other trials (the sinusoid alone gives {sine_only:.5g}); M_p0 = {M_p0:.5g} N*m from rest"
    ]
    return Passive(M_p0, C_p), notes


def _passive_from_rest(trials: Sequence[Trial]) -> tuple[Passive, list[str]]:
    ra, rt = _rest_samples(trials)
    if ra.size >= 2 and np.ptp(ra) >= 5.0:
        slope, _ = np.polyfit(ra, rt, 1)
        if slope < 0:
            C_p = -1.0 / slope
            M_p0 = float(np.mean(rt + ra / C_p))
            return Passive(M_p0, C_p), [
                f"passive: no passive sinusoid; C_p = {C_p:.5g} deg/(N*m) by regression over rest samples at "
                f"{np.ptp(ra):.3g} deg of angles, M_p0 = {M_p0:.5g} N*m"
            ]
    C_p = _DEFAULT_C_P
    M_p0 = float(np.mean(rt + ra / C_p)) if ra.size else 0.0
    return Passive(M_p0, C_p), [
        f"passive: no passive sinusoid and too few rest angles; C_p = {C_p:g} deg/(N*m) assumed, M_p0 = {M_p0:.5g} N*m from rest"
    ]


# --------------------------------------------------------------------------- step 4: f_angle


def f_angle_from_bursts(bursts: Sequence[Trial], T_sp_s: float, rec: Recruitment) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (16): at maximal isometric stimulation the steady torque minus the
    rest torque is ``u*f_angle(angle)`` (fv = 1 at rest, A = u at steady state).

    **Returns:** ``(angle_deg, torque_Nm)`` per distinct angle (averaged), sorted.
    """
    ang = np.array([float(np.median(t.angle_deg)) for t in bursts])
    val = []
    for t in bursts:
        u = _stimulated_u(t, rec)
        val.append(_steady_minus_rest(t, T_sp_s, "isometric burst") / u)
    keys, inv = np.unique(np.round(ang, 6), return_inverse=True)
    return keys, np.bincount(inv, weights=np.array(val)) / np.bincount(inv)


def f_angle_from_loaded_trains(
    trains: Sequence[Trial],
    T_sp_s: float,
    rec: Recruitment,
    a: float,
    passive: Passive,
    fv_of: Callable[[np.ndarray], np.ndarray],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq. (17): over the last second of a loaded train the joint is near its
    equilibrium angle, and ``f_angle(angle_k) = M_a,k/(A_k*fv_k)`` there, with
    A from (2) and fv from the velocity factor `fv_of(v)` run along the
    recording. Every sample of that second is a point (the angle still creeps
    as the dynamic factor recovers), weighted ``1/n`` so a train counts as
    much as one isometric burst.

    **Returns:** ``(angle_deg, torque_Nm, weight)``, arrays over the points.
    """
    ang, val, wts = [], [], []
    n_steady = max(1, int(round(_STEADY_S / T_sp_s)))
    for t in trains:
        k_on, k_off = _window(t)
        if (k_off - k_on + 1) * T_sp_s < _MIN_TRAIN_S - 1e-9:
            raise InputError(
                f"trial {t.name!r} (loaded train): stimulation lasts {(k_off - k_on + 1) * T_sp_s:g} s; "
                f"eq. (17) needs at least {_MIN_TRAIN_S:g} s to reach the equilibrium"
            )
        sl = slice(k_off - n_steady + 1, k_off + 1)
        g = (activation(_u(t, rec), a) * fv_of(_velocity(t, T_sp_s)))[sl]
        Ma = (t.torque_Nm - _passive_np(passive, t.angle_deg))[sl]
        ok = g > 0
        ang.append(t.angle_deg[sl][ok])
        val.append(Ma[ok] / g[ok])
        wts.append(np.full(int(ok.sum()), 1.0 / max(int(ok.sum()), 1)))
    return np.concatenate(ang), np.concatenate(val), np.concatenate(wts)


def fit_f_angle_knots(
    knots_deg: np.ndarray, angle_deg: np.ndarray, torque_Nm: np.ndarray, weight: np.ndarray | None = None
) -> tuple[np.ndarray, list[str]]:
    """Knot values of a piecewise-linear f_angle (constant beyond the ends) by
    weighted least squares through the points; knots no point informs are
    filled by a light second-difference smoothing. Values are kept >= 0.

    **Returns:** ``(torque_at_knots, notes)``.
    """
    eye = np.eye(knots_deg.size)
    sw = np.sqrt(np.ones_like(angle_deg) if weight is None else weight)
    W = sw[:, None] * np.stack([np.interp(angle_deg, knots_deg, eye[j]) for j in range(knots_deg.size)], axis=1)
    torque_Nm = sw * torque_Nm
    notes = []
    if np.linalg.matrix_rank(W) < knots_deg.size:
        D = np.diff(eye, 2, axis=0) if knots_deg.size > 2 else np.zeros((0, knots_deg.size))
        lam = 1e-6 * max(float(np.trace(W.T @ W)), 1.0)
        x = np.linalg.solve(W.T @ W + lam * D.T @ D + 1e-12 * eye, W.T @ torque_Nm)
        notes.append("f_angle: some knots have no data near them; filled by smoothing")
    else:
        x = np.linalg.lstsq(W, torque_Nm, rcond=None)[0]
    if np.any(x < 0):
        notes.append("f_angle: negative knot values clipped to 0")
    return np.maximum(x, 0.0), notes


# --------------------------------------------------------------------------- a


def activation_from_isometric_rise(iso: Sequence[Trial], T_sp_s: float, rec: Recruitment) -> float | None:
    """`a` from the rise and fall of isometric torque (a cross-check of the
    hysteresis estimate, and the fallback without loaded bursts): the active
    torque of an isometric trial is ``A_k(a)*f`` with one unknown gain f per
    trial, fitted with `a` by least squares. None without isometric trials."""
    data = []
    for t in iso:
        k_on = _window(t)[0]
        Ma = t.torque_Nm - np.mean(t.torque_Nm[: k_on + 1])
        data.append((_u(t, rec), Ma))
    if not data:
        return None

    us = _Stacked.of([u for u, _ in data])

    def sse(a):
        total = 0.0
        for A, (_, Ma) in zip(_activations(us, a), data, strict=True):
            AA = np.dot(A, A)
            if AA > 0:
                total += np.dot(Ma, Ma) - np.dot(A, Ma) ** 2 / AA
        return total

    return _golden(sse, 0.005, 0.95)


def _line_sse(Ma, D, v):
    """min over (c0, c1) of sum (Ma - D*(c0 - c1*v))^2, and the minimiser."""
    X = np.stack([D, -D * v], axis=1)
    coef, *_ = np.linalg.lstsq(X, Ma, rcond=None)
    r = Ma - X @ coef
    return float(r @ r), coef


def activation_from_hysteresis(
    loaded: Sequence[Trial], T_sp_s: float, rec: Recruitment, fa: FAngle, passive: Passive, v_cut: float
) -> tuple[float, float, int]:
    """Steps 5-7: `a` minimising the hysteresis of (velocity, f_velocity) in
    maximal loaded bursts: the torque-domain residual of the best line
    ``fv = c0 - c1*v`` through the points with ``v >= v_cut`` (above the
    threshold), normalised by their active torque.

    **Returns:** ``(a, residual fraction at a, number of points)``.
    """
    data = []
    for t in loaded:
        Ma = t.torque_Nm - _passive_np(passive, t.angle_deg)
        v = _velocity(t, T_sp_s)
        sel = v >= v_cut
        data.append((_u(t, rec), _f_angle_np(fa, t.angle_deg), Ma, v, sel))
    n_pts = int(sum(int(d[4].sum()) for d in data))
    if n_pts < 3:
        raise InputError(f"loaded maximal bursts: only {n_pts} samples above {v_cut:.3g} deg/s; the hysteresis criterion needs 3")
    Ma_all = np.concatenate([d[2][d[4]] for d in data])
    scale = float(Ma_all @ Ma_all)

    us = _Stacked.of([d[0] for d in data])

    def crit(a):
        D = np.concatenate([(A * f)[sel] for A, (_, f, _, _, sel) in zip(_activations(us, a), data, strict=True)])
        v = np.concatenate([d[3][d[4]] for d in data])
        return _line_sse(Ma_all, D, v)[0] / scale

    a = _golden(crit, 0.005, 0.95)
    return a, crit(a), n_pts


# --------------------------------------------------------------------------- steps 5-8: f_velocity


class RampSummary(NamedTuple):
    """One isokinetic ramp: its velocity, its factor (LS over the ramp
    samples), the ramp's sample indices and the samples of the isometric
    hold after it while still stimulated."""

    trial: Trial
    velocity_deg_per_s: float
    fv: float
    ramp: np.ndarray
    hold: np.ndarray


def ramp_summaries(ramps: Sequence[Trial], T_sp_s: float) -> list[RampSummary]:
    """Find the constant-velocity part of each ramp and the hold after it.

    Raises `InputError` for a ramp with less than 1 s of stimulation before it.
    The factor `fv` is filled in by [`velocity_lines`][]; here it is NaN.
    """
    out = []
    for t in ramps:
        v = _velocity(t, T_sp_s)
        vmax = v[np.argmax(np.abs(v))]
        moving = np.nonzero(np.abs(v - vmax) <= 0.05 * abs(vmax))[0]
        k0, k1 = int(moving[0]), int(moving[-1])
        ramp = np.arange(k0, k1 + 1)
        ramp = ramp[np.abs(v[ramp] - vmax) <= 0.05 * abs(vmax)]
        k_on, k_off = _window(t)
        if (k0 - k_on) * T_sp_s < _MIN_PRE_RAMP_S - 1e-9:
            raise InputError(
                f"trial {t.name!r} (isokinetic ramp): the ramp starts {(k0 - k_on) * T_sp_s:g} s after the stimulation; "
                f"it needs at least {_MIN_PRE_RAMP_S:g} s of isometric stimulation first"
            )
        if k1 > k_off:
            raise InputError(f"trial {t.name!r} (isokinetic ramp): the ramp outlasts the stimulation (sample {k1} > {k_off})")
        rest = np.arange(k1 + 1, k_off + 1)
        hold = rest[np.cumsum(np.abs(v[rest]) > 1e-9) == 0]
        out.append(RampSummary(t, float(np.median(v[ramp])), float("nan"), ramp, hold))
    return out


def _segment_sse(v, Ma, D):
    """Torque-domain two-line regression for every split of the points sorted
    by velocity: line 1 ``fv = 1 - h3*v`` left of the split, line 2
    ``fv = h1 - h2*v`` right of it. Vectorised with cumulative sums.

    **Returns:** ``(order, sse, h3, h1, h2)`` with arrays over splits
    ``i = 0..P`` (i points on line 1)."""
    order = np.argsort(v, kind="stable")
    v, Ma, D = v[order], Ma[order], D[order]
    z = np.zeros(1)
    # Line 1: r = Ma - D = -h3*D*v.
    r1 = Ma - D
    x1 = D * v
    S_rr = np.concatenate([z, np.cumsum(r1 * r1)])
    S_rx = np.concatenate([z, np.cumsum(r1 * x1)])
    S_xx = np.concatenate([z, np.cumsum(x1 * x1)])
    ok1 = S_xx > 0
    h3 = np.where(ok1, -S_rx / np.where(ok1, S_xx, 1.0), 0.0)
    sse1 = S_rr - np.where(ok1, S_rx**2 / np.where(ok1, S_xx, 1.0), 0.0)

    # Line 2 on the tail: Ma = h1*D - h2*D*v; reverse cumulative sums.
    def tail(x):
        return np.concatenate([np.cumsum(x[::-1])[::-1], z])

    g11, g12, g22 = tail(D * D), tail(-D * D * v), tail(D * D * v * v)
    b1, b2, mm = tail(D * Ma), tail(-D * v * Ma), tail(Ma * Ma)
    det = g11 * g22 - g12 * g12
    full = det > 1e-12 * np.maximum(g11 * g22, 1e-300)
    dsafe = np.where(full, det, 1.0)
    h1 = np.where(full, (g22 * b1 - g12 * b2) / dsafe, np.where(g11 > 0, b1 / np.where(g11 > 0, g11, 1.0), 1.0))
    h2 = np.where(full, (g11 * b2 - g12 * b1) / dsafe, 0.0)
    sse2 = mm - np.where(full, h1 * b1 + h2 * b2, np.where(g11 > 0, b1**2 / np.where(g11 > 0, g11, 1.0), 0.0))
    return order, v, np.maximum(sse1, 0.0) + np.maximum(sse2, 0.0), h3, h1, h2


def two_line_regression(v: np.ndarray, Ma: np.ndarray, D: np.ndarray) -> tuple[float, float, float, float]:
    """The paper's two-line regression (Fig. 10) on shortening points
    (``Ma = D*fv``): the split of the points sorted by velocity with the least
    total squared torque residual, line 1 through (0, 1).

    **Returns:** ``(h1, h2_s_per_deg, h3_s_per_deg, break_deg_per_s)``.
    """
    pos = v > 0
    v, Ma, D = v[pos], Ma[pos], D[pos]
    if v.size < 3:
        raise InputError(f"two-line regression: {v.size} shortening samples; it needs at least 3")
    _, vs, sse, h3, h1, h2 = _segment_sse(v, Ma, D)
    # Splits between distinct velocities only, with at least 2 points on line 2.
    valid = np.zeros(vs.size + 1, bool)
    valid[1:-2] = np.diff(vs)[:-1] > 0
    valid[0] = True
    i = int(np.argmin(np.where(valid, sse, np.inf)))
    brk = 0.5 * (vs[i - 1] + vs[i]) if i > 0 else 0.0
    return float(h1[i]), float(h2[i]), float(h3[i]), float(brk)


def _ramp_split(summaries: Sequence[RampSummary]) -> tuple[float, float]:
    """Classify shortening ramps as below / above the drop of the factor by a
    two-line fit on the ramps' (v, fv): returns ``(v_lo, v_hi)``, the fastest
    ramp below and the slowest above (0 and inf where a side is empty)."""
    sh = sorted((s for s in summaries if s.velocity_deg_per_s > 0), key=lambda s: s.velocity_deg_per_s)
    if not sh:
        return 0.0, math.inf
    v = np.array([s.velocity_deg_per_s for s in sh])
    fv = np.array([s.fv for s in sh])
    best = (math.inf, 0)
    for i in range(v.size + 1):
        lo_v, lo_f, hi_v, hi_f = v[:i], fv[:i], v[i:], fv[i:]
        sse = 0.0
        if i:
            h3 = -np.dot(lo_f - 1.0, lo_v) / np.dot(lo_v, lo_v)
            sse += float(np.sum((lo_f - 1.0 + h3 * lo_v) ** 2))
        if hi_v.size >= 2:
            c = np.polyfit(hi_v, hi_f, 1)
            sse += float(np.sum((hi_f - np.polyval(c, hi_v)) ** 2))
        if sse < best[0] - 1e-15:
            best = (sse, i)
    i = best[1]
    return (float(v[i - 1]) if i else 0.0), (float(v[i]) if i < v.size else math.inf)


def tau_from_rise(holds: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], h1: float) -> float:
    """Step 8: tau from the slow rise of torque after a fast shortening ramp.

    During the isometric hold after the ramp, ``fv = 1 - (1-h1)*exp(-s/tau)``
    with s the time since the ramp's last sample. `holds` gives, per hold,
    ``(s_s, Ma_Nm, drive_Nm)``: the times s, the active torque and
    ``A*f_angle`` at the hold's samples. tau (s) minimises
    ``sum (Ma - drive*fv(s))^2`` (golden sections over log tau in [0.02, 50] s).
    """
    s = np.concatenate([h[0] for h in holds])
    Ma = np.concatenate([h[1] for h in holds])
    D = np.concatenate([h[2] for h in holds])

    def sse(log_tau):
        r = Ma - D * (1.0 - (1.0 - h1) * np.exp(-s / math.exp(log_tau)))
        return float(r @ r)

    return math.exp(_golden(sse, math.log(0.02), math.log(50.0)))


def velocity_lines(v: np.ndarray, Ma: np.ndarray, D: np.ndarray) -> tuple[float, float]:
    """h1, h2 of the above-threshold line ``fv = h1 - h2*v`` by torque-domain
    least squares through points above the threshold."""
    if v.size < 2:
        raise InputError(f"f_velocity: {v.size} samples above the threshold; the line needs at least 2")
    _, (h1, h2) = _line_sse(Ma, D, v)
    if np.ptp(v) < 1e-9:
        h1, h2 = float(np.dot(D, Ma) / np.dot(D, D)), 0.0
    return float(h1), float(h2)


@eqx.filter_jit
def _factor_over_thresholds(f_velocity: Dynamic, thr: Array, v: Array, T_sp_s) -> Array:
    """The dynamic factor with each threshold of `thr` (shape `(M,)`) run
    along the recordings `v` (shape `(R, N)`): shape `(M, R, N)`."""

    def one(t):
        return simulate_velocity_factor(eqx.tree_at(lambda f: f.thr_deg_per_s, f_velocity, t), v, T_sp_s)

    return jax.vmap(one)(thr)


def threshold_between_velocities(
    decomposed: Sequence[_Decomposed], h1: float, h2: float, tau: float, T_sp_s: float, lo: float, hi: float
) -> tuple[float, tuple[float, float], float]:
    """Step 8: thr between recorded velocities. Every recorded shortening
    velocity in ``[lo, hi]`` bounds a candidate gap; the gap whose midpoint
    gives the least torque residual of the full dynamic factor (19) run along
    every trial wins (ties: the union of the tied neighbouring gaps).

    **Returns:** ``(thr, (gap_lo, gap_hi), residual)``.
    """
    vs = np.concatenate([d.v for d in decomposed])
    cand_v = np.unique(np.concatenate([vs[(vs > lo) & (vs < hi)], [lo, hi] if math.isfinite(hi) else [lo, vs.max()]]))
    if cand_v.size < 2:
        return 0.5 * (lo + hi), (lo, hi), math.nan
    mids = 0.5 * (cand_v[:-1] + cand_v[1:])

    vs = _Stacked.of([d.v for d in decomposed])
    # candidates padded like the samples: one compiled program for any count of them
    thr = pad_last(mids, padded_length(mids.size, 16))
    fvs = np.asarray(_factor_over_thresholds(Dynamic(h1, h2, tau, 0.0), as_array(thr), as_array(vs.x), T_sp_s))
    fvs = fvs[: mids.size]
    costs = np.array(
        [sum(float(r @ r) for r in (d.Ma - d.drive * fv for d, fv in zip(decomposed, vs.split(f), strict=True))) for f in fvs]
    )
    best = float(costs.min())
    tied = np.nonzero(costs <= best + 1e-12 * max(best, 1e-30) + 1e-28)[0]
    # The tied run that contains the first minimum.
    i = int(np.argmin(costs))
    j0 = j1 = i
    while j0 - 1 in tied:
        j0 -= 1
    while j1 + 1 in tied:
        j1 += 1
    gap = (float(cand_v[j0]), float(cand_v[j1 + 1]))
    return 0.5 * (gap[0] + gap[1]), gap, best


# --------------------------------------------------------------------------- the procedure


class _Velocity(NamedTuple):
    a: float
    h1: float
    h2: float
    h3: float | None  # None: the two-line regression gave a value the parameter files refuse (dynamic only)
    tau: float
    thr: float
    thr_interval: tuple[float, float] | None
    points: VelocityPoints
    notes: list[str]


def _points(decs: Sequence[_Decomposed], source: str) -> list[tuple]:
    out = []
    for d in decs:
        m = d.drive >= np.max(d.drive) / 3.0 if np.max(d.drive) > 0 else np.zeros_like(d.drive, bool)
        out.append((d.v[m], d.Ma[m] / d.drive[m], np.full(int(m.sum()), d.trial.name), np.full(int(m.sum()), source)))
    return out


def _ramp_factors(summaries, T, rec, a, fa, passive, notes):
    """Each isokinetic ramp's velocity factor (the drive-weighted regression
    of its active torque during the ramp) and the velocities the factor drops
    between, ``(summaries, v_lo, v_hi)``. Ramps first: 2 s of isometric
    stimulation before each makes A = u there whatever a, so their factors
    do not depend on the still-unknown a."""
    rdecs = [_decompose(s.trial, T, rec, a, fa, passive) for s in summaries]
    summaries = [
        s._replace(fv=float(np.dot(d.drive[s.ramp], d.Ma[s.ramp]) / np.dot(d.drive[s.ramp], d.drive[s.ramp])))
        for s, d in zip(summaries, rdecs, strict=True)
    ]
    v_lo, v_hi = _ramp_split(summaries)
    if summaries:
        ordered = sorted(summaries, key=lambda s: s.velocity_deg_per_s)
        notes.append(
            "f_velocity: isokinetic ramps at "
            + ", ".join(f"{s.velocity_deg_per_s:g}" for s in ordered)
            + " deg/s give fv = "
            + ", ".join(f"{s.fv:.3f}" for s in ordered)
            + f"; the factor drops between {v_lo:g} and {v_hi:g} deg/s"
        )
    return summaries, v_lo, v_hi


def _hysteresis_step(P: _Protocols, T, rec, fa, passive, a0, a, v_hi, notes):
    """a by the hysteresis of (v, fv) in the maximal loaded bursts, and the
    velocity `v_cut` above which samples count as above thr: ``(a, v_cut)``."""
    if not P.loaded_bursts:
        src = "from the isometric rise of torque" if a0 is not None else "assumed (no isometric trials either)"
        notes.append(f"a = {a:.5g} {src} (no loaded maximal bursts for the hysteresis criterion)")
        return a, (v_hi if math.isfinite(v_hi) else 0.0)
    if math.isfinite(v_hi):
        v_cut = v_hi
    else:
        vs = np.concatenate([_velocity(t, T) for t in P.loaded_bursts])
        v_cut = float(np.median(vs[vs > 0])) if np.any(vs > 0) else 0.0
        notes.append(
            f"f_velocity: no ramp above the threshold; loaded-burst points above their median velocity "
            f"{v_cut:.3g} deg/s taken as above it"
        )
    a, resid, n_pts = activation_from_hysteresis(P.loaded_bursts, T, rec, fa, passive, v_cut)
    notes.append(
        f"a = {a:.5g} minimises the hysteresis of (v, fv) over {n_pts} samples above {v_cut:g} deg/s of "
        f"{len(P.loaded_bursts)} maximal loaded bursts (residual {100 * resid:.3g} % of their active torque)"
    )
    return a, v_cut


def _above(decs, cut):
    """Velocities, active torques and drives of the stimulated samples at or above `cut` (deg/s)."""
    vv, mm, dd = [], [], []
    for d in decs:
        m = (d.v >= cut) & (d.drive > 0)
        vv.append(d.v[m])
        mm.append(d.Ma[m])
        dd.append(d.drive[m])
    return (
        np.concatenate(vv) if vv else np.zeros(0),
        np.concatenate(mm) if mm else np.zeros(0),
        np.concatenate(dd) if dd else np.zeros(0),
    )


def _two_line_step(alld, notes):
    """Two-line regression on every shortening sample (Fig. 10): h1-h3 of the
    original model, and h3 kept for reference by the dynamic one."""
    allv = np.concatenate([d.v for d in alld])
    allM = np.concatenate([d.Ma for d in alld])
    allD = np.concatenate([d.drive for d in alld])
    t1, t2, t3, brk = two_line_regression(allv, allM, allD)
    notes.append(
        f"two-line regression over {int(np.sum(allv > 0))} shortening samples: h1 = {t1:.4g}, "
        f"h2 = {t2:.4g} s/deg, h3 = {t3:.4g} s/deg, break {brk:.3g} deg/s"
    )
    return t1, t2, t3


def _recovery_and_threshold(summaries, rdecs, alld, h1, h2, T, v_lo, v_hi, notes):
    """tau from the slow rise of torque in the holds after the fast ramps,
    and thr in the gap between recorded velocities: ``(tau, thr, thr_interval)``."""
    tau = _DEFAULT_VELOCITY["tau_s"]
    holds = []
    for s, d in zip(summaries, rdecs, strict=True):
        if s.velocity_deg_per_s >= v_hi and s.hold.size:
            sh = (s.hold - s.ramp[-1]) * T
            holds.append((sh, d.Ma[s.hold], d.drive[s.hold]))
    if holds:
        tau = tau_from_rise(holds, h1)
        notes.append(f"tau = {tau:.5g} s from the slow rise of torque in the holds after {len(holds)} fast ramps")
    else:
        notes.append(f"tau: no hold after a fast ramp; tau = {tau:g} s assumed")
    thr, thr_interval, _ = threshold_between_velocities(alld, h1, h2, tau, T, v_lo, v_hi)
    notes.append(
        f"thr = {thr:.4g} deg/s, the middle of the gap {thr_interval[0]:.4g} .. "
        f"{thr_interval[1]:.4g} deg/s between recorded velocities"
    )
    return tau, thr, thr_interval


def _velocity_steps(P: _Protocols, T: float, rec, fa, passive, a0: float | None, kind: str) -> _Velocity:
    """The velocity factor and a: the ramps' factors, a by hysteresis, the
    two-line regression, h1 and h2 above the threshold, and for the dynamic
    factor tau and thr (each step in its own function, its findings in `notes`)."""
    notes: list[str] = []
    summaries = ramp_summaries(P.ramps, T) if P.ramps else []
    a = a0 if a0 is not None else 0.25
    summaries, v_lo, v_hi = _ramp_factors(summaries, T, rec, a, fa, passive, notes)
    a, v_cut = _hysteresis_step(P, T, rec, fa, passive, a0, a, v_hi, notes)
    rdecs = [_decompose(s.trial, T, rec, a, fa, passive) for s in summaries]
    ldecs = [_decompose(t, T, rec, a, fa, passive) for t in P.loaded_bursts]
    alld = rdecs + ldecs
    if not alld:
        dv = _DEFAULT_VELOCITY
        notes.append("f_velocity: no ramps and no loaded bursts; Table I's typical values assumed " + str(dv))
        pts = VelocityPoints(np.zeros(0), np.zeros(0), np.zeros(0, str), np.zeros(0, str))
        return _Velocity(a, dv["h1"], dv["h2_s_per_deg"], dv["h3_s_per_deg"], dv["tau_s"], dv["thr_deg_per_s"], None, pts, notes)
    t1, t2, t3 = _two_line_step(alld, notes)
    pts_list = _points(rdecs, "ramp") + _points(ldecs, "load")
    points = VelocityPoints(*(np.concatenate([p[i] for p in pts_list]) for i in range(4)))
    h1, h2 = velocity_lines(*_above(alld, v_cut))
    notes.append(f"f_velocity: h1 = {h1:.5g}, h2 = {h2:.5g} s/deg by regression over the samples at or above {v_cut:g} deg/s")
    if kind == "two_line":
        _check_slope("h2_s_per_deg", t2, "the two-line regression", alld)
        h3 = t3
        if not h3 > t2:
            h3 = t2 + 1e-6
            notes.append("two-line regression gave h3 <= h2; h3 set just above h2 so the lines meet at v > 0")
        _check_slope("h3_s_per_deg", h3, "the two-line regression", alld)
        return _Velocity(a, t1, t2, h3, _DEFAULT_VELOCITY["tau_s"], _DEFAULT_VELOCITY["thr_deg_per_s"], None, points, notes)
    _check_slope("h2_s_per_deg", h2, f"the regression at or above {v_cut:g} deg/s", alld)
    tau, thr, thr_interval = _recovery_and_threshold(summaries, rdecs, alld, h1, h2, T, v_lo, v_hi, notes)
    h3 = t3
    if abs(t3) <= MAX_ABS_SLOPE_S_PER_DEG:
        notes.append(f"h3 = {t3:.4g} s/deg from the two-line regression, kept for reference (the dynamic factor does not use it)")
    else:
        # the dynamic factor does not use h3, so a value the parameter files refuse is left out, not refused
        h3 = None
        notes.append(
            f"h3: the two-line regression gave {t3:.4g} s/deg, beyond the +-{MAX_ABS_SLOPE_S_PER_DEG:g} s/deg a parameter "
            "file allows (the recordings do not identify the second line); left out (the dynamic factor does not use it)"
        )
    return _Velocity(a, h1, h2, h3, tau, thr, thr_interval, points, notes)


def _check_slope(name: str, value: float, how: str, decs) -> None:
    """InputError where a velocity slope is beyond the parameter files' limit
    (`params.MAX_ABS_SLOPE_S_PER_DEG`): such a value is not a muscle's, it says
    that the trials `decs` (decomposed) do not identify it, and a fit from it
    would write a file that its readers refuse."""
    if abs(value) <= MAX_ABS_SLOPE_S_PER_DEG:
        return
    names = ", ".join(sorted({repr(d.trial.name) for d in decs}))
    raise InputError(
        f"f_velocity.{name}: {how} over the shortening samples of {names} gives {value:.4g} s/deg, beyond the "
        f"+-{MAX_ABS_SLOPE_S_PER_DEG:g} s/deg a parameter file allows: these recordings do not identify it (the "
        f"{PROTOCOL_NAMES['ramps']} and {PROTOCOL_NAMES['loaded_bursts']} do)"
    )


def classical_fit(
    experiment: Experiment,
    velocity: Literal["dynamic", "two_line"] = "dynamic",
    f_angle_knots_deg: Sequence[float] | None = None,
    recruitment_knots_us: Sequence[float] | None = None,
    *,
    allow_missing: bool = False,
    drop_nan: bool = False,
) -> ClassicalResult:
    """The paper's identification procedure (Methods B, steps 1-8).

    **Arguments:**
    - `experiment`: recordings (see the module docstring for the protocols
      it needs and how each is recognised).
    - `velocity`: ``"dynamic"`` (eq. 19, the paper's modified model) or
      ``"two_line"`` (the original).
    - `f_angle_knots_deg`: f_angle knots (deg); default the isometric burst angles.
    - `recruitment_knots_us`: recruitment knots (us); default the train pulse
      widths, from threshold to saturation.
    - `allow_missing`: if False a missing protocol raises `InputError` naming
      it; if True a stated default is used and noted.
    - `drop_nan`: if False a NaN or infinite sample raises `InputError`
      naming the trial and row; if True it is filled by linear
      interpolation in time and noted.

    **Returns:** a [`ClassicalResult`][].

    Order: recruitment (1), angular range (2), passive (3), f_angle from the
    bursts (16), then the velocity steps with `a` by hysteresis (5-8), then
    f_angle from bursts and loaded trains (16, 17) together, then the
    velocity steps again with that f_angle.

    ```python
    exp = identification_experiment(shipped_params("cat_soleus_default"))
    res = classical_fit(exp)
    res.params.a, res.notes
    ```
    """
    if velocity not in ("dynamic", "two_line"):
        raise InputError(f"velocity must be 'dynamic' or 'two_line', got {velocity!r}")
    experiment, P, notes, missing = _protocols_of(experiment, allow_missing, drop_nan)
    T = float(experiment.T_sp_s)
    rec = _recruitment_step(experiment, P, T, recruitment_knots_us, notes)
    rng = _angular_range_step(experiment, P, notes)
    passive = _passive_step(experiment, P, notes)
    # a: the isometric rise, a cross-check and the start of the velocity steps.
    a_iso = activation_from_isometric_rise(P.isometric, T, rec)
    # Step 4, eq. (16).
    b_ang, b_val = f_angle_from_bursts(P.bursts, T, rec) if P.bursts else (np.zeros(0), np.zeros(0))
    knots = _f_angle_knots(f_angle_knots_deg, b_ang)
    fa = _f_angle_step(P, T, rec, rng, b_ang, b_val, knots, None, notes)
    vel = _velocity_steps(P, T, rec, fa, passive, a_iso if a_iso is not None else 0.25, velocity)
    if P.loaded_trains:
        fa, vel = _loaded_trains_step(P, T, rec, passive, rng, b_ang, b_val, knots, vel, velocity, notes)
    else:
        notes.append(
            f"f_angle: {b_ang.size} burst angles (16) at knots " + ", ".join(f"{x:g}" for x in np.asarray(fa.angle_deg)) + " deg"
        )
    knots = np.asarray(fa.angle_deg)  # read on the host: indexing the device array compiles a slice
    if f_angle_knots_deg is None and b_ang.size < 2:
        # no isometric bursts at 2 angles: the knots are the loaded trains' equilibria (or fewer)
        fa = _span_angular_range(fa, rng, notes)
        knots = np.asarray(fa.angle_deg)
    if rng[0] < float(knots[0]) - 1e-9 or rng[1] > float(knots[-1]) + 1e-9:
        notes.append(
            f"f_angle: the angular range {rng[0]:.4g} .. {rng[1]:.4g} deg exceeds the knots "
            f"{float(knots[0]):g} .. {float(knots[-1]):g} deg; f_angle is constant beyond them"
        )
    notes += vel.notes
    if a_iso is not None:
        notes.append(f"a = {a_iso:.5g} from the rise of isometric torque (cross-check)")
    params = MuscleParams(T, vel.a, rec, fa, _velocity_factor(vel, velocity), passive)
    return ClassicalResult(params, notes, vel.points, vel.thr_interval, rng, a_iso, missing)


def _protocols_of(
    experiment: Experiment, allow_missing: bool, drop_nan: bool
) -> tuple[Experiment, _Protocols, list[str], tuple[str, ...]]:
    """The experiment (NaN samples filled if `drop_nan`), its trials sorted
    into protocols, and the first notes (what was filled, what is missing).
    A missing protocol raises `InputError` unless `allow_missing`."""
    filled: list[str] = []
    if drop_nan:
        experiment, filled = _fill_nan(experiment)
    _check_finite(experiment)
    P = _sort(experiment)
    missing = [k for k in ("trains", "passive", "bursts", "ramps", "loaded_bursts", "loaded_trains") if not getattr(P, k)]
    shared = shared_pulse_width_problem(experiment)
    if shared is not None:
        # the trials are there at one width: not "missing" (see checks.shared_pulse_width_problem)
        missing = [k for k in missing if not ((k == "trains" and P.isometric) or (k == "loaded_trains" and P.loaded_bursts))]
    if (missing or shared) and not allow_missing:
        raise InputError(
            "the classical procedure needs protocol(s) this experiment lacks: "
            + "; ".join([*(PROTOCOL_NAMES[k] for k in missing), *([shared] if shared else [])])
            + ". Pass allow_missing=True to use stated defaults instead."
        )
    notes = filled + [f"missing: {PROTOCOL_NAMES[k]}" for k in missing] + ([f"recruitment: {shared}"] if shared else [])
    return experiment, P, notes, tuple(missing)


def _recruitment_step(experiment: Experiment, P: _Protocols, T: float, knots_us, notes: list[str]) -> Recruitment:
    """Step 1: the recruitment curve from the isometric trains, else a
    straight line (noted) from u = 0 at half the lowest recorded level (a
    quarter of it where all share one) to u = 1 at the highest, with a knot
    at every recorded level (given `knots_us`: at those)."""
    if P.trains:
        rec, n = recruitment_from_trains(P.trains, T, knots_us)
        notes += n
        return rec
    levels = sorted({_level(t) for t in experiment.trials if t.pulse_width_us is not None and _window(t) is not None})
    hi = levels[-1] if levels else 200.0
    if knots_us is not None:
        knots = np.asarray(knots_us, float)
    else:
        # A knot at every recorded level, so that the gradient fit can bend the curve where the
        # data are, and u = 0 below the lowest: a trial there still recruits something
        knots = np.unique(np.round([0.5 * levels[0] if len(levels) > 1 else hi / 4.0, *levels, hi], 6))
    notes.append(
        f"recruitment: no isometric trains; linear from {knots[0]:g} us (u = 0) to {knots[-1]:g} us (u = 1) assumed, "
        f"knots at {', '.join(f'{k:.4g}' for k in knots)} us"
    )
    return Recruitment(knots, (knots - knots[0]) / (knots[-1] - knots[0]))  # a straight line in pulse width


def _angular_range_step(experiment: Experiment, P: _Protocols, notes: list[str]) -> tuple[float, float]:
    """Step 2: the span of the load trials' angles (of all trials without any)."""
    moving = [t for t in experiment.trials if t.protocol == "load"] or list(experiment.trials)
    rng = angular_range(moving)
    notes.append(
        f"angular range {rng[0]:.4g} .. {rng[1]:.4g} deg ({'load' if P.loaded_bursts or P.loaded_trains else 'all'} trials)"
    )
    return rng


def _passive_step(experiment: Experiment, P: _Protocols, notes: list[str]) -> Passive:
    """Step 3: the passive torque from the sinusoid (and rest samples), else from rest."""
    if P.passive:
        passive, n = passive_from_sinusoid(P.passive, [t for t in experiment.trials if t not in P.passive])
    else:
        passive, n = _passive_from_rest(experiment.trials)
    notes += n
    return passive


def _f_angle_knots(given_deg, b_ang: np.ndarray) -> np.ndarray | None:
    """The f_angle knots: those given (checked), else the burst angles, else
    None (decided once the loaded trains are in)."""
    if given_deg is not None:
        knots = np.asarray(given_deg, dtype=float)
        if knots.ndim != 1 or knots.size < 2 or np.any(np.diff(knots) <= 0):
            raise InputError(f"f_angle_knots_deg must be at least 2 strictly increasing angles, got {list(knots)}")
        return knots
    return b_ang if b_ang.size >= 2 else None


def _f_angle_step(P: _Protocols, T: float, rec, rng, points_ang, points_val, knots, weight, notes: list[str]) -> FAngle:
    """f_angle through the points (angle, torque) at `knots`; without knots,
    at the points' angles, or constant over the angular range `rng` when
    there are points at fewer than 2 angles (noted)."""
    if knots is None:
        if points_ang.size >= 2:
            knots = np.unique(np.round(points_ang, 6))
            notes.append("f_angle: knots at the angles of the available points (no isometric bursts at 2 angles)")
        else:
            ref = P.trains or P.isometric
            val = _DEFAULT_F_ANGLE_NM
            if points_val.size:
                val = float(points_val[0])
            elif ref:
                t = max(ref, key=_level)
                u = _stimulated_u(t, rec)
                if u > 0:
                    val = _steady_minus_rest(t, T, "isometric trial") / u
                else:  # the recruitment curve says the trial recruits nothing: its torque says nothing of f_angle
                    notes.append(
                        f"f_angle: trial '{t.name}' recruits nothing by the recruitment curve (u = 0 at its pulse widths); "
                        f"the default {val:.4g} N*m is used"
                    )
            notes.append(f"f_angle: no data at 2 angles; constant {val:.4g} N*m assumed over the angular range")
            return FAngle(np.array([rng[0], max(rng[1], rng[0] + 1.0)]), np.array([val, val]))
    vals, n = fit_f_angle_knots(knots, points_ang, points_val, weight)
    notes.extend(n)
    return FAngle(knots, vals)


def _loaded_trains_step(P: _Protocols, T: float, rec, passive, rng, b_ang, b_val, knots, vel: _Velocity, velocity, notes):
    """Eq. (17) with the velocity factor `vel` just found, then f_angle from
    the bursts and the trains together, then the velocity steps again with
    that f_angle.

    **Returns:** ``(f_angle, velocity steps)``."""
    fvel = _velocity_factor(vel, velocity)
    t_ang, t_val, t_w = f_angle_from_loaded_trains(P.loaded_trains, T, rec, vel.a, passive, lambda v: _factor(fvel, v, T))
    if knots is None and b_ang.size + len(P.loaded_trains) >= 2:
        # One knot per burst angle and per train's mean equilibrium angle.
        n_st = t_ang.size // len(P.loaded_trains)
        eq = [float(np.mean(x)) for x in np.array_split(t_ang, len(P.loaded_trains))] if n_st else []
        knots = np.unique(np.round(np.concatenate([b_ang, eq]), 6))
    fa = _f_angle_step(
        P,
        T,
        rec,
        rng,
        np.concatenate([b_ang, t_ang]),
        np.concatenate([b_val, t_val]),
        knots,
        np.concatenate([np.ones(b_ang.size), t_w]),
        notes,
    )
    vel = _velocity_steps(P, T, rec, fa, passive, vel.a, velocity)
    eq_ang = [float(np.mean(x)) for x in np.array_split(t_ang, len(P.loaded_trains))]
    notes.append(
        f"f_angle: {b_ang.size} burst angles (16) and {len(P.loaded_trains)} loaded-train equilibria near "
        + ", ".join(f"{x:.4g}" for x in eq_ang)
        + " deg (17), least squares at knots "
        + ", ".join(f"{x:g}" for x in np.asarray(fa.angle_deg))
        + " deg"
    )
    return fa, vel


def _span_angular_range(fa: FAngle, rng: tuple[float, float], notes: list[str]) -> FAngle:
    """f_angle (whose knots are not the isometric bursts' angles) with a knot
    at each end of the angular range `rng` that lies beyond its end knots by
    more than half their median spacing, valued as
    the curve there (constant beyond the end knots: the curve is the same),
    so that a gradient fit from it can shape f_angle where the load trials
    went. Without isometric bursts the knots are the loaded trains'
    equilibria, which a load trial can pass by 10 deg and more (measured
    2026-12-25: Methods B without its bursts, six family truths at 0.02 deg,
    33 % of the scalars within 2 standard errors with the curve held flat
    beyond 116 deg where the trials reached 128)."""
    ang, val = np.asarray(fa.angle_deg, float), np.asarray(fa.torque_Nm, float)
    margin = 0.5 * float(np.median(np.diff(ang))) if ang.size > 1 else 1.0
    added = []
    if rng[0] < ang[0] - margin:
        ang, val = np.concatenate([[rng[0]], ang]), np.concatenate([[val[0]], val])
        added.append(rng[0])
    if rng[1] > ang[-1] + margin:
        ang, val = np.concatenate([ang, [rng[1]]]), np.concatenate([val, [val[-1]]])
        added.append(rng[1])
    if not added:
        return fa
    notes.append(
        "f_angle: knots added at " + ", ".join(f"{x:.4g}" for x in added) + " deg, the ends of the angular range "
        "(valued as the curve there, constant beyond its knots), so the fit can shape it where the trials went"
    )
    return FAngle(ang, val)


def _velocity_factor(vel: _Velocity, velocity: str):
    """The velocity factor Module of the velocity steps' estimates."""
    if velocity == "dynamic":
        return Dynamic(vel.h1, vel.h2, vel.tau, vel.thr, vel.h3)
    return TwoLine(vel.h1, vel.h2, vel.h3)
