"""Calibration of a fit's error bars over a truth family, and the noise-free
recovery check (issue 11, items 2 and 7). Used by ``diffmuscle bench fit
--calibration`` / ``--recovery`` and importable as
``diffmuscle.bench.fit.calibration`` / ``recovery``.

[`calibration`][]: for every truth and noise seed, synthesise the standard
experiment (`protocols.identification_experiment`), fit it, and compare each
estimate with its truth in units of its reported standard error,
``z = (estimate - truth)/SE``. A calibrated estimator has mean z near 0, sd
of z near 1 and the truth within 2 SE in about 95 % of estimates.

Parameters compared (names in files, docs/model.md; ``bench.fit.param_values``): the
scalars `a`, `tau_s`, `h1`, `h2_s_per_deg`, `thr_deg_per_s`, `M_p0_Nm`,
`C_p_deg_per_Nm`, every knot ``f_angle.torque_Nm[i]`` and the interior
recruitment knots ``recruitment.u[i]``, i = 1 .. n-2 (the end knots are 0
and 1 by definition). thr: z from ``standard_errors["thr_deg_per_s"]`` where
the estimator reports one; independently, whether ``thr_interval_deg_per_s``
``[lo, hi)`` holds the truth (interval coverage). An estimate without a
finite SE counts in ``n_no_se``, not in the z statistics.

[`recovery`][]: noise-free, whether every parameter comes back within 1 %
(h2 within 1e-5 s/deg absolute) and thr in its true gap between recorded
velocities (`identify.fit.velocity_gap`).
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import time
import warnings
from collections.abc import Callable, Sequence

import numpy as np

__all__ = [
    "SCALARS",
    "FitRecord",
    "CalibrationTable",
    "calibration",
    "RecoveryRecord",
    "RecoveryTable",
    "recovery",
]

SCALARS = ("a", "tau_s", "h1", "h2_s_per_deg", "thr_deg_per_s", "M_p0_Nm", "C_p_deg_per_Nm")
_THR = "thr_deg_per_s"
_H2 = "h2_s_per_deg"


def _enable_x64() -> None:
    import jax

    jax.config.update("jax_enable_x64", True)


def _flat_values(params) -> dict[str, float]:
    """Every compared parameter as one float: scalars by name, knots as
    ``name[i]`` (recruitment: interior knots only, numbered as in the full curve)."""
    from .fit import param_values

    out = {}
    for name, val in param_values(params).items():
        val = np.asarray(val, float)
        if val.ndim == 0:
            out[name] = float(val)
        else:
            first = 1 if name == "recruitment.u" else 0
            out.update({f"{name}[{i + first}]": float(x) for i, x in enumerate(val)})
    return out


def _flat_se(se: dict) -> dict[str, float]:
    """Standard errors keyed like `_flat_values`; None becomes NaN. Curves in
    `se` are full lists (recruitment's end knots included, then dropped)."""
    out = {}
    for name, val in (se or {}).items():
        if isinstance(val, (list, tuple, np.ndarray)):
            vals = list(val)
            first = 0
            if name == "recruitment.u":
                vals, first = vals[1:-1], 1
            out.update({f"{name}[{i + first}]": _num(x) for i, x in enumerate(vals)})
        else:
            out[name] = _num(val)
    return out


def _num(x) -> float:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return math.nan
    return x if math.isfinite(x) else math.nan


def _g(x) -> str:
    return "-" if x is None else f"{x:.4g}"


def _order_key(name: str):
    base = name.split("[")[0]
    idx = int(name.split("[")[1][:-1]) if "[" in name else -1
    rank = SCALARS.index(base) if base in SCALARS else len(SCALARS) + (0 if base.startswith("f_angle") else 1)
    return rank, base, idx


def _default_fit_fn():
    from ..identify.fit import fit

    return lambda experiment: fit(experiment, velocity="dynamic", quiet=True)


def _call_fit(fit_fn, experiment, truth):
    try:
        accepts_truth = "truth" in inspect.signature(fit_fn).parameters
    except (TypeError, ValueError):
        accepts_truth = False
    return fit_fn(experiment, truth=truth) if accepts_truth else fit_fn(experiment)


# --------------------------------------------------------------------------- calibration


@dataclasses.dataclass(frozen=True)
class FitRecord:
    """One fit of a calibration or recovery sweep: which truth (index into
    the truths given) and noise seed, wall time (s), whether the estimator
    said it converged, and the exception's text if it raised (then no
    estimates were recorded)."""

    truth_index: int
    seed: int
    wall_s: float
    converged: bool
    error: str | None = None


@dataclasses.dataclass(frozen=True)
class CalibrationTable:
    """Estimates against truths over a calibration sweep.

    **Fields:**
    - `parameter`, `truth_index`, `seed`: one entry per (fit, parameter), shape `(R,)`.
    - `estimate`, `truth`, `se`: natural units, shape `(R,)`; `se` NaN where
      the estimator gave none.
    - `interval_lo`, `interval_hi`: thr's reported interval (NaN elsewhere,
      `interval_hi` inf for an open interval), shape `(R,)`.
    - `fits`: one [`FitRecord`][] per fit.
    - `noise_angle_deg`, `noise_torque_frac`: the noise of the sweep.
    """

    parameter: np.ndarray
    truth_index: np.ndarray
    seed: np.ndarray
    estimate: np.ndarray
    truth: np.ndarray
    se: np.ndarray
    interval_lo: np.ndarray
    interval_hi: np.ndarray
    fits: tuple[FitRecord, ...]
    noise_angle_deg: float
    noise_torque_frac: float

    @property
    def z(self) -> np.ndarray:
        """``(estimate - truth)/se``, shape `(R,)`; NaN without a finite positive SE."""
        ok = np.isfinite(self.se) & (self.se > 0)
        return np.where(ok, (self.estimate - self.truth) / np.where(ok, self.se, 1.0), np.nan)

    @property
    def in_interval(self) -> np.ndarray:
        """Whether ``interval_lo <= truth < interval_hi``, shape `(R,)` (False without an interval)."""
        return (self.interval_lo <= self.truth) & (self.truth < self.interval_hi)

    def parameters(self) -> list[str]:
        """The parameters present, scalars first (in `SCALARS` order), then f_angle and recruitment knots."""
        return sorted(set(self.parameter.tolist()), key=_order_key)

    def _stats(self, sel: np.ndarray) -> dict:
        z = self.z[sel]
        zf = z[np.isfinite(z)]
        has_iv = np.isfinite(self.interval_lo[sel])
        n_iv = int(has_iv.sum())
        return {
            "n": int(zf.size),
            "n_no_se": int(sel.sum() - zf.size),
            "mean_z": float(zf.mean()) if zf.size else None,
            "sd_z": float(zf.std(ddof=1)) if zf.size > 1 else None,
            "coverage_2se": float(np.mean(np.abs(zf) <= 2.0)) if zf.size else None,
            "n_interval": n_iv,
            "interval_coverage": float(self.in_interval[sel][has_iv].mean()) if n_iv else None,
        }

    def summary(self) -> dict[str, dict]:
        """Per parameter and pooled: ``{"n", "n_no_se", "mean_z", "sd_z",
        "coverage_2se" (fraction |z| <= 2), "n_interval", "interval_coverage"}``
        (None where undefined). Pooled rows: ``"pooled: scalars"`` (the seven
        scalars) and ``"pooled: all"``."""
        out = {name: self._stats(self.parameter == name) for name in self.parameters()}
        out["pooled: scalars"] = self._stats(np.isin(self.parameter, SCALARS))
        out["pooled: all"] = self._stats(np.ones(self.parameter.shape, bool))
        return out

    def fit_summary(self) -> dict:
        """``{"fits", "failed", "converged_share", "wall_s_median", "wall_s_total"}`` over all fits."""
        wall = np.array([f.wall_s for f in self.fits], float)
        ok = [f for f in self.fits if f.error is None]
        return {
            "fits": len(self.fits),
            "failed": len(self.fits) - len(ok),
            "converged_share": float(np.mean([f.converged for f in self.fits])) if self.fits else None,
            "wall_s_median": float(np.median(wall)) if wall.size else None,
            "wall_s_total": float(wall.sum()),
        }

    def to_dict(self) -> dict:
        """JSON-ready: the noise, the fit summary, the per-parameter summary
        and every record (NaN and inf as None)."""

        def num(x):
            return float(x) if math.isfinite(float(x)) else None

        records = [
            {
                "parameter": str(p),
                "truth_index": int(i),
                "seed": int(s),
                "estimate": num(e),
                "truth": num(t),
                "se": num(se),
                "z": num(z),
                **({"interval": [num(lo), num(hi)], "in_interval": bool(iv)} if math.isfinite(lo) else {}),
            }
            for p, i, s, e, t, se, z, lo, hi, iv in zip(
                self.parameter,
                self.truth_index,
                self.seed,
                self.estimate,
                self.truth,
                self.se,
                self.z,
                self.interval_lo,
                self.interval_hi,
                self.in_interval,
                strict=True,
            )
        ]
        return {
            "noise_angle_deg": self.noise_angle_deg,
            "noise_torque_frac": self.noise_torque_frac,
            "fits": self.fit_summary(),
            "fit_records": [dataclasses.asdict(f) for f in self.fits],
            "summary": self.summary(),
            "records": records,
        }

    def format(self) -> str:
        """A compact aligned text table (one row per parameter, then the pooled rows)."""
        fs = self.fit_summary()
        n_truths = len({f.truth_index for f in self.fits})
        n_seeds = len({f.seed for f in self.fits})
        conv = "-" if fs["converged_share"] is None else f"{fs['converged_share']:.0%}"
        med = "-" if fs["wall_s_median"] is None else f"{fs['wall_s_median']:.1f}"
        head = (
            f"calibration: {n_truths} truths x {n_seeds} seeds, angle sd {self.noise_angle_deg:g} deg, "
            f"torque sd {100 * self.noise_torque_frac:g} % of max f_angle: {fs['fits']} fits ({fs['failed']} failed), "
            f"converged {conv}, fit time median {med} s, total {fs['wall_s_total']:.0f} s"
        )

        def f(x, fmt):
            return "-" if x is None else format(x, fmt)

        lines = [head, f"{'parameter':<24s} {'n':>4s} {'no SE':>5s} {'mean z':>8s} {'sd z':>7s} {'|z|<=2':>7s} {'interval':>13s}"]
        for name, s in self.summary().items():
            iv = "" if not s["n_interval"] else f"{100 * s['interval_coverage']:5.1f} % of {s['n_interval']}"
            cov = "-" if s["coverage_2se"] is None else f"{100 * s['coverage_2se']:5.1f} %"
            if name.startswith("pooled"):
                lines.append("-" * len(lines[1]))
            row = (
                f"{name:<24s} {s['n']:>4d} {s['n_no_se']:>5d} {f(s['mean_z'], '+8.2f'):>8s} "
                f"{f(s['sd_z'], '7.2f'):>7s} {cov:>7s} {iv:>13s}"
            )
            lines.append(row.rstrip())
        return "\n".join(lines)


def calibration(
    truths: Sequence,
    seeds: Sequence[int],
    *,
    noise_angle_deg: float,
    noise_torque_frac: float = 0.01,
    fit_fn: Callable | None = None,
    make_experiment: Callable | None = None,
    progress: Callable[[str], None] | None = None,
) -> CalibrationTable:
    """Fit every (truth, seed) experiment and tabulate z-scores against the truth.

    **Arguments:**
    - `truths`: `MuscleParams` with the dynamic velocity factor (e.g.
      `truths.truth_family`); build them with ``jax_enable_x64`` on.
    - `seeds`: noise seeds; each truth is fitted once per seed.
    - `noise_angle_deg`: sd of the load-trial angle noise (deg).
    - `noise_torque_frac`: torque noise sd as a fraction of max f_angle.
    - `fit_fn`: ``fit_fn(experiment) -> result`` with `params`,
      `standard_errors` (keys of docs/model.md, curves as full lists) and optionally
      `thr_interval_deg_per_s` and `converged`; default
      ``identify.fit.fit_many`` over all seeds of a truth at once (one batch;
      each fit's wall time is then the batch's share). If it
      accepts a keyword `truth`, the truth is passed too (for oracles and stubs).
      An exception is recorded in the fit's [`FitRecord`][], not raised.
    - `make_experiment`: ``make_experiment(truth, seed) -> experiment``;
      default ``protocols.identification_experiment(truth,
      noise_angle_deg=..., noise_torque_frac=..., seed=seed)``.
    - `progress`: called with one line per fit.

    Turns on ``jax_enable_x64``. Truths are the outer loop, seeds the inner.

    **Returns:** a [`CalibrationTable`][].
    """
    _enable_x64()
    from ..simulate import StabilityWarning

    if make_experiment is None:
        from ..protocols import identification_experiment

        def make_experiment(truth, seed):
            return identification_experiment(
                truth, noise_angle_deg=noise_angle_deg, noise_torque_frac=noise_torque_frac, seed=seed
            )

    batched = fit_fn is None
    say = progress or (lambda msg: None)
    rows: list[tuple] = []
    fits: list[FitRecord] = []
    n_total = len(truths) * len(seeds)
    for ti, truth in enumerate(truths):
        ref = _flat_values(truth)
        thr_true = ref[_THR]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", StabilityWarning)  # h2 < 0 truths
            exps = [make_experiment(truth, int(seed)) for seed in seeds]
        if batched:
            # every seed of one truth has one layout: one batch, each stage one vmapped program
            from ..identify.fit import fit_many

            t0 = time.perf_counter()
            try:
                outcomes = fit_many(exps, velocity="dynamic", quiet=True)
            except Exception as e:  # noqa: BLE001 - recorded, a sweep goes on
                outcomes = [e] * len(exps)
            walls = [(time.perf_counter() - t0) / len(exps)] * len(exps)
        else:
            outcomes, walls = [], []
            for exp in exps:
                t0 = time.perf_counter()
                try:
                    outcomes.append(_call_fit(fit_fn, exp, truth))
                except Exception as e:  # noqa: BLE001 - recorded, a sweep goes on
                    outcomes.append(e)
                walls.append(time.perf_counter() - t0)
        for seed, res, wall in zip(seeds, outcomes, walls, strict=True):
            if isinstance(res, Exception):
                fits.append(FitRecord(ti, int(seed), wall, False, f"{type(res).__name__}: {res}"))
                say(f"[{len(fits)}/{n_total}] truth {ti} seed {seed}: failed ({type(res).__name__}: {res})")
                continue
            converged = bool(getattr(res, "converged", True))
            fits.append(FitRecord(ti, int(seed), wall, converged))
            got = _flat_values(res.params)
            se = _flat_se(getattr(res, "standard_errors", {}) or {})
            interval = getattr(res, "thr_interval_deg_per_s", None)
            for name, t_val in ref.items():
                if name not in got:
                    continue  # a curve of another knot count: not comparable knot by knot
                lo = hi = math.nan
                if name == _THR and interval is not None:
                    lo = -math.inf if interval[0] is None else float(interval[0])
                    hi = math.inf if interval[1] is None else float(interval[1])
                rows.append((name, ti, int(seed), got[name], t_val, se.get(name, math.nan), lo, hi))
            thr_est = got.get(_THR, math.nan)
            iv = "" if interval is None else f", interval [{_g(interval[0])}, {_g(interval[1])})"
            say(
                f"[{len(fits)}/{n_total}] truth {ti} seed {seed}: {wall:.1f} s, converged {converged}, "
                f"thr {thr_est:.4g} (truth {thr_true:.4g}{iv})"
            )
    cols = list(zip(*rows, strict=True)) if rows else [()] * 8
    return CalibrationTable(
        parameter=np.array(cols[0], dtype=str),
        truth_index=np.array(cols[1], int),
        seed=np.array(cols[2], int),
        estimate=np.array(cols[3], float),
        truth=np.array(cols[4], float),
        se=np.array(cols[5], float),
        interval_lo=np.array(cols[6], float),
        interval_hi=np.array(cols[7], float),
        fits=tuple(fits),
        noise_angle_deg=float(noise_angle_deg),
        noise_torque_frac=float(noise_torque_frac),
    )


# --------------------------------------------------------------------------- noise-free recovery


@dataclasses.dataclass(frozen=True)
class RecoveryRecord:
    """One noise-free fit: the worst relative error over the compared
    parameters (thr and h2 excluded), which parameter it was, h2's absolute
    error (s/deg), whether thr is in its true gap, and whether all tolerances
    hold (`recovered`)."""

    truth_index: int
    wall_s: float
    converged: bool
    worst_relative_error: float
    worst_parameter: str
    h2_abs_error_s_per_deg: float
    thr_deg_per_s: float
    thr_true_deg_per_s: float
    thr_in_true_gap: bool
    recovered: bool
    error: str | None = None


@dataclasses.dataclass(frozen=True)
class RecoveryTable:
    """The records of [`recovery`][] and its tolerances."""

    records: tuple[RecoveryRecord, ...]
    rel_tol: float
    h2_abs_tol_s_per_deg: float

    @property
    def share_recovered(self) -> float:
        """Fraction of truths recovered (NaN for none)."""
        return float(np.mean([r.recovered for r in self.records])) if self.records else math.nan

    def to_dict(self) -> dict:
        """JSON-ready (NaN as None)."""

        def clean(d):
            return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}

        return {
            "rel_tol": self.rel_tol,
            "h2_abs_tol_s_per_deg": self.h2_abs_tol_s_per_deg,
            "share_recovered": None if not self.records else self.share_recovered,
            "records": [clean(dataclasses.asdict(r)) for r in self.records],
        }

    def format(self) -> str:
        """One line per truth and the share recovered."""
        lines = [
            f"noise-free recovery: every parameter within {100 * self.rel_tol:g} % (h2 within "
            f"{self.h2_abs_tol_s_per_deg:g} s/deg), thr in its true gap",
            f"{'truth':>5s} {'wall s':>7s} {'conv':>5s} {'worst rel err':>13s} {'(parameter)':<22s} "
            f"{'|dh2|':>9s} {'thr':>9s} {'true thr':>9s} {'gap':>4s} {'ok':>3s}",
        ]
        for r in self.records:
            if r.error:
                lines.append(f"{r.truth_index:>5d} failed: {r.error}")
                continue
            lines.append(
                f"{r.truth_index:>5d} {r.wall_s:7.1f} {str(r.converged):>5s} {r.worst_relative_error:13.2e} "
                f"{'(' + r.worst_parameter + ')':<22s} {r.h2_abs_error_s_per_deg:9.1e} {r.thr_deg_per_s:9.4f} "
                f"{r.thr_true_deg_per_s:9.4f} {'in' if r.thr_in_true_gap else 'OUT':>4s} {'yes' if r.recovered else 'NO':>3s}"
            )
        n_ok = sum(r.recovered for r in self.records)
        lines.append(f"recovered {n_ok} of {len(self.records)}")
        return "\n".join(lines)


def recovery(
    truths: Sequence,
    *,
    fit_fn: Callable | None = None,
    rel_tol: float = 0.01,
    h2_abs_tol_s_per_deg: float = 1e-5,
    make_experiment: Callable | None = None,
    progress: Callable[[str], None] | None = None,
) -> RecoveryTable:
    """Noise-free recovery (issue 11, item 2): fit each truth's noise-free
    standard experiment and check that every compared parameter (scalars,
    f_angle knots, interior recruitment knots) is within `rel_tol` of its
    truth (relative), h2 within `h2_abs_tol_s_per_deg` (absolute, s/deg),
    and thr in the same gap between recorded velocities as the truth's
    (`identify.fit.velocity_gap` over `recorded_velocities` of the packed
    experiment).

    `fit_fn`, `make_experiment` (here ``make_experiment(truth) ->
    experiment``, default the noise-free `identification_experiment`) and
    `progress` as in [`calibration`][]. Turns on ``jax_enable_x64``.

    **Returns:** a [`RecoveryTable`][].
    """
    _enable_x64()
    from ..identify.fit import pack_experiment, recorded_velocities, velocity_gap
    from ..simulate import StabilityWarning

    if make_experiment is None:
        from ..protocols import identification_experiment

        make_experiment = identification_experiment
    fit_fn = _default_fit_fn() if fit_fn is None else fit_fn
    say = progress or (lambda msg: None)
    records = []
    for ti, truth in enumerate(truths):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", StabilityWarning)
            exp = make_experiment(truth)
        ref = _flat_values(truth)
        t0 = time.perf_counter()
        try:
            res = _call_fit(fit_fn, exp, truth)
        except Exception as e:  # noqa: BLE001
            nan = math.nan
            records.append(
                RecoveryRecord(ti, time.perf_counter() - t0, False, nan, "", nan, nan, ref[_THR], False, False, f"{e}")
            )
            say(f"[{ti + 1}/{len(truths)}] failed: {e}")
            continue
        wall = time.perf_counter() - t0
        got = _flat_values(res.params)
        worst, where = 0.0, ""
        for name, t_val in ref.items():
            if name in (_THR, _H2):
                continue
            err = abs(got.get(name, math.nan) - t_val) / abs(t_val) if t_val != 0 else abs(got.get(name, math.nan))
            err = err if math.isfinite(err) else math.inf  # a missing knot counts as the worst
            if err > worst:
                worst, where = err, name
        dh2 = abs(got[_H2] - ref[_H2])
        v_rec = recorded_velocities(pack_experiment(exp), exp.T_sp_s)
        in_gap = velocity_gap(v_rec, got[_THR]) == velocity_gap(v_rec, ref[_THR])
        ok = bool(worst <= rel_tol and dh2 <= h2_abs_tol_s_per_deg and in_gap)
        conv = bool(getattr(res, "converged", True))
        records.append(RecoveryRecord(ti, wall, conv, float(worst), where, float(dh2), got[_THR], ref[_THR], bool(in_gap), ok))
        say(
            f"[{ti + 1}/{len(truths)}] {wall:.1f} s, worst rel. error {worst:.2e} ({where}), |dh2| {dh2:.1e}, "
            f"thr {'in' if in_gap else 'NOT in'} its gap: {'recovered' if ok else 'NOT recovered'}"
        )
    return RecoveryTable(tuple(records), float(rel_tol), float(h2_abs_tol_s_per_deg))
