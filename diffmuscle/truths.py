"""A family of plausible muscles: truths for tests, benchmarks and calibration.

One shipped truth hides what an estimator does on other muscles (issue 11:
``cat_soleus_default`` has h2 = 0 and thr on a grid). This module samples
parameter sets within the spreads of Table I-B of Veltink et al. (1992),
pooled over the paper's experiments I-IV (docs/model.md, "Parameters"), with the
curves the paper gives no numbers for chosen to be plausible (illustrative,
as in ``fits/``).

Ranges (all continuous, uniform unless said; units as in docs/model.md):

- `a`: from f_an 2.2-4.0 Hz, ``a = exp(-2*pi*f_an*T_sp)`` (0.081-0.251 at T_sp 0.1 s).
- `tau_s`: 0.8-1.2 s. `h1`: 0.58-0.82.
- `h2_s_per_deg`: -0.001 to 0.003 s/deg, a mixture: 15 % of the mass on the
  near-zero band ``|h2| <= 1e-4``, the rest uniform over the whole range, so
  both signs and near 0 occur.
- `h3_s_per_deg`: 0.03-0.05 s/deg (kept for reference; the dynamic factor
  does not use it).
- `thr_deg_per_s`: 4-12 deg/s, continuous, never on a grid.
- `M_p0_Nm`: 0.02-0.12 N*m. `C_p_deg_per_Nm`: 500-2500 deg/(N*m), log-uniform.
- `f_angle`: knots 80, 90, ..., 130 deg; a Gaussian hump
  ``peak*exp(-((x-x_pk)/w)^2/2)``, peak 0.12-0.30 N*m, x_pk 90-120 deg,
  w 25-50 deg; every knot >= 0.28*peak (the largest knot >= 0.98*peak).
- `recruitment`: 7 knots ``linspace(thr_us, sat_us, 7)``, thr_us 40-70 us,
  sat_us 170-230 us; u a normalised logistic ``(s(x)-s(0))/(s(1)-s(0))``,
  ``s(x) = 1/(1+exp(-k*(x-c)))`` at ``x = 0, 1/6, ..., 1``, k 4-9,
  c 0.4-0.6: strictly increasing from 0 to 1.

The knots are where the standard experiment puts its data
([`protocols.identification_experiment`][diffmuscle.protocols.identification_experiment]:
isometric bursts every 10 deg from the first f_angle knot, isometric trains
at ``linspace`` of the first and last recruitment knots), which are also the
classical fit's default knots, so the model class of a fit contains the truth.

**Corners** ([`CORNERS`][], ``truth_family(..., corners=True)``): h2 at
-0.001, 0 and +0.003 s/deg; thr 5e-4 deg/s above the 6 deg/s isokinetic
ramp, a velocity every standard experiment records (and 5e-4 below the
12 deg/s ramp); a strongly saturating recruitment curve (k 14, c 0.3: the
top three knots within 0.006 of 1).

**Checked, rejected and resampled.** Every truth a sampler returns (with
``check=True``, the default) has passed [`experiment_problems`][]: the
noise-free standard experiment is finite, its load-trial angles stay in
[60, 160] deg, and its load trials record at least 10 velocities above thr
and 10 in (0, thr] (the threshold is crossed, so the data say something
about it). Noise is added after the simulation, so a noisy experiment of a
checked truth is finite too. A truth that fails is drawn again from the
same generator (at most 50 times, then `RuntimeError`); a check costs one
noise-free experiment (about 0.2 s after the first compilation).
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from .params import Dynamic, FAngle, MuscleParams, Passive, Recruitment

__all__ = [
    "RANGES",
    "CORNERS",
    "F_ANGLE_KNOTS_DEG",
    "sample_truth",
    "truth_family",
    "truth_values",
    "experiment_problems",
]

# Ranges of the sampled quantities, (lo, hi), natural units (see the module docstring).
RANGES: dict[str, tuple[float, float]] = {
    "f_an_hz": (2.2, 4.0),
    "tau_s": (0.8, 1.2),
    "h1": (0.58, 0.82),
    "h2_s_per_deg": (-0.001, 0.003),
    "h3_s_per_deg": (0.03, 0.05),
    "thr_deg_per_s": (4.0, 12.0),
    "M_p0_Nm": (0.02, 0.12),
    "C_p_deg_per_Nm": (500.0, 2500.0),
    "f_angle_peak_Nm": (0.12, 0.30),
    "f_angle_peak_deg": (90.0, 120.0),
    "f_angle_width_deg": (25.0, 50.0),
    "recruitment_threshold_us": (40.0, 70.0),
    "recruitment_saturation_us": (170.0, 230.0),
    "recruitment_steepness": (4.0, 9.0),
    "recruitment_center": (0.4, 0.6),
}
_ORDER = tuple(RANGES)  # one uniform variate per entry, in this order

# h2: mixture of a uniform over the whole range and a near-zero band.
_H2_NEAR_ZERO = 1e-4  # s/deg, half-width of the band
_H2_NEAR_ZERO_MASS = 0.15

F_ANGLE_KNOTS_DEG = (80.0, 90.0, 100.0, 110.0, 120.0, 130.0)
_N_RECRUITMENT_KNOTS = 7

# Checks of the synthetic experiment (see experiment_problems).
_ANGLE_RANGE_DEG = (60.0, 160.0)
_MIN_CROSSINGS = 10
_MAX_TRIES = 50

# Corner truths: overrides of the sampled quantities (same names as RANGES).
CORNERS: dict[str, dict[str, float]] = {
    "h2_min": {"h2_s_per_deg": -0.001},
    "h2_zero": {"h2_s_per_deg": 0.0},
    "h2_max": {"h2_s_per_deg": 0.003},
    "thr_above_6dps_ramp": {"thr_deg_per_s": 6.0005},
    "thr_below_12dps_ramp": {"thr_deg_per_s": 11.9995},
    "strong_saturation": {"recruitment_steepness": 14.0, "recruitment_center": 0.3},
}


def _rng(rng_or_seed) -> np.random.Generator:
    if isinstance(rng_or_seed, np.random.Generator):
        return rng_or_seed
    return np.random.default_rng(rng_or_seed)


def _h2_quantile(q: np.ndarray) -> np.ndarray:
    """Inverse CDF of h2's mixture density (piecewise constant, so the CDF is
    piecewise linear through the breakpoints)."""
    lo, hi = RANGES["h2_s_per_deg"]
    b = _H2_NEAR_ZERO
    x = np.array([lo, -b, b, hi])
    dens = (1.0 - _H2_NEAR_ZERO_MASS) / (hi - lo) + np.array([0.0, _H2_NEAR_ZERO_MASS / (2 * b), 0.0])
    cdf = np.concatenate([[0.0], np.cumsum(dens * np.diff(x))])
    return np.interp(q, cdf, x)


def _values_from_uniforms(q: np.ndarray) -> dict[str, float]:
    """Map uniform variates in [0, 1), one per `RANGES` entry, to the sampled quantities."""
    out = {}
    for name, qi in zip(_ORDER, q, strict=True):
        lo, hi = RANGES[name]
        if name == "h2_s_per_deg":
            out[name] = float(_h2_quantile(qi))
        elif name == "C_p_deg_per_Nm":
            out[name] = float(math.exp(math.log(lo) + qi * (math.log(hi) - math.log(lo))))
        else:
            out[name] = float(lo + qi * (hi - lo))
    return out


def _recruitment_u(steepness: float, center: float) -> np.ndarray:
    x = np.linspace(0.0, 1.0, _N_RECRUITMENT_KNOTS)
    s = 1.0 / (1.0 + np.exp(-steepness * (x - center)))
    u = (s - s[0]) / (s[-1] - s[0])
    u[0], u[-1] = 0.0, 1.0
    return u


def _build(v: dict[str, float], T_sp_s: float) -> MuscleParams:
    a = math.exp(-2.0 * math.pi * v["f_an_hz"] * T_sp_s)
    pw = np.linspace(v["recruitment_threshold_us"], v["recruitment_saturation_us"], _N_RECRUITMENT_KNOTS)
    u = _recruitment_u(v["recruitment_steepness"], v["recruitment_center"])
    knots = np.asarray(F_ANGLE_KNOTS_DEG)
    fa = v["f_angle_peak_Nm"] * np.exp(-0.5 * ((knots - v["f_angle_peak_deg"]) / v["f_angle_width_deg"]) ** 2)
    fvel = Dynamic(v["h1"], v["h2_s_per_deg"], v["tau_s"], v["thr_deg_per_s"], v["h3_s_per_deg"])
    return MuscleParams(T_sp_s, a, Recruitment(pw, u), FAngle(knots, fa), fvel, Passive(v["M_p0_Nm"], v["C_p_deg_per_Nm"]))


def truth_values(truth: MuscleParams) -> dict[str, float]:
    """The scalar fields of a dynamic truth by their names in files (docs/model.md), plus ``f_an_hz``
    (Python floats, natural units)."""
    fv = truth.f_velocity
    return {
        "a": float(truth.a),
        "f_an_hz": float(truth.f_an_hz),
        "tau_s": float(fv.tau_s),
        "h1": float(fv.h1),
        "h2_s_per_deg": float(fv.h2_s_per_deg),
        "h3_s_per_deg": float(fv.h3_s_per_deg),
        "thr_deg_per_s": float(fv.thr_deg_per_s),
        "M_p0_Nm": float(truth.passive.M_p0_Nm),
        "C_p_deg_per_Nm": float(truth.passive.C_p_deg_per_Nm),
    }


def experiment_problems(truth: MuscleParams, experiment=None) -> list[str]:
    """What is wrong with the standard synthetic experiment of `truth`
    (empty list: nothing).

    Checks, on `experiment` or else on the noise-free
    ``protocols.identification_experiment(truth)``: every angle and torque
    finite; load-trial angles within [60, 160] deg; over all load trials at
    least 10 recorded velocities (4) above thr and at least 10 in (0, thr].
    The continuous plant's `StabilityWarning` (h2 < 0) is silenced here: this
    check is what decides whether the load ran away.
    """
    from .protocols import identification_experiment
    from .simulate import StabilityWarning

    if experiment is None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", StabilityWarning)
            try:
                experiment = identification_experiment(truth)
            except ValueError as e:  # the continuous plant diverged
                return [str(e)]
    problems = []
    for t in experiment.trials:
        if not (np.all(np.isfinite(t.angle_deg)) and np.all(np.isfinite(t.torque_Nm))):
            problems.append(f"trial {t.name}: non-finite angle or torque")
    if problems:
        return problems
    thr = float(truth.f_velocity.thr_deg_per_s)
    lo, hi = _ANGLE_RANGE_DEG
    above = below = 0
    for t in experiment.by_protocol("load"):
        ang = np.asarray(t.angle_deg, float)
        if ang.min() < lo or ang.max() > hi:
            problems.append(f"trial {t.name}: angle {ang.min():.1f}-{ang.max():.1f} deg outside [{lo:g}, {hi:g}]")
        v = np.diff(ang) / experiment.T_sp_s
        above += int(np.sum(v > thr))
        below += int(np.sum((v > 0) & (v <= thr)))
    if above < _MIN_CROSSINGS or below < _MIN_CROSSINGS:
        problems.append(
            f"load trials record {above} velocities above thr = {thr:.4g} deg/s and {below} in (0, thr]; "
            f"need {_MIN_CROSSINGS} of each"
        )
    return problems


def _accepted(rng: np.random.Generator, q: np.ndarray, overrides: dict, T_sp_s: float, check: bool) -> MuscleParams:
    for _ in range(_MAX_TRIES):
        values = _values_from_uniforms(q)
        values.update(overrides)
        truth = _build(values, T_sp_s)
        if not check:
            return truth
        problems = experiment_problems(truth)
        if not problems:
            return truth
        q = rng.random(len(_ORDER))  # rejected: a fresh, unstratified draw
    raise RuntimeError(f"no acceptable truth in {_MAX_TRIES} draws (overrides {overrides}); last problems: {problems}")


def sample_truth(rng_or_seed=None, *, T_sp_s: float = 0.1, check: bool = True, overrides: dict | None = None) -> MuscleParams:
    """One plausible muscle (dynamic velocity factor), drawn independently
    from the ranges of the module docstring.

    **Arguments:**
    - `rng_or_seed`: a `numpy.random.Generator` (advanced in place) or a seed
      for `numpy.random.default_rng`.
    - `T_sp_s`: stimulus period (s); `a` follows from f_an through it.
    - `check`: reject-and-resample until [`experiment_problems`][] finds
      nothing (costs one noise-free experiment per draw).
    - `overrides`: fixed values for some sampled quantities, by `RANGES`
      name (e.g. ``{"h2_s_per_deg": 0.0}``; see [`CORNERS`][]).

    **Returns:** a [`MuscleParams`][diffmuscle.params.MuscleParams] with
    scalar leaves, f_angle of 6 knots, recruitment of 7 knots (float64 when
    ``jax_enable_x64`` is on).
    """
    rng = _rng(rng_or_seed)
    overrides = dict(overrides or {})
    unknown = sorted(set(overrides) - set(_ORDER))
    if unknown:
        raise ValueError(f"unknown override(s) {unknown}; choose from {list(_ORDER)}")
    return _accepted(rng, rng.random(len(_ORDER)), overrides, T_sp_s, check)


def _latin_hypercube(rng: np.random.Generator, n: int, d: int) -> np.ndarray:
    """n points in [0, 1)^d, one in each of the n strata of every coordinate."""
    strata = np.stack([rng.permutation(n) for _ in range(d)], axis=1)
    return (strata + rng.random((n, d))) / n


def truth_family(n: int, seed: int = 0, *, corners: bool = False, T_sp_s: float = 0.1, check: bool = True) -> list[MuscleParams]:
    """`n` plausible muscles, deterministic in `seed`.

    The uniform variates behind the sampled quantities are a Latin hypercube
    (each quantity's range cut into `n` equal-probability strata, one member
    in each), so even a small family spans every range: for n >= 5 it has a
    negative h2, one within 1e-4 s/deg of 0 and positive ones. A member that
    fails the check is redrawn independently (leaving its stratum).

    With ``corners=True`` the first ``min(n, len(CORNERS))`` members are the
    corner truths of [`CORNERS`][], in its order (their other quantities
    sampled as usual); the rest are ordinary members.

    **Returns:** a list of `n` [`MuscleParams`][diffmuscle.params.MuscleParams].
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    rng = np.random.default_rng(seed)
    q = _latin_hypercube(rng, n, len(_ORDER))
    corner_list = list(CORNERS.values()) if corners else []
    out = []
    for i in range(n):
        overrides = corner_list[i] if i < len(corner_list) else {}
        out.append(_accepted(rng, q[i], overrides, T_sp_s, check))
    return out
