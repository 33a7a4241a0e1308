"""Global search of the dynamic factor's threshold.

The exact teacher loss is piecewise constant in thr (it changes only when
thr crosses a recorded velocity), so thr is searched over the gaps between
recorded velocities: a profile with every other free parameter re-fitted by
Levenberg-Marquardt for each candidate, the candidates vmapped."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import newton
from .data import velocity_gap
from .objective import residuals
from .parameterisation import from_raw, leaf, unflatten

_PROFILE_COARSE = 32  # candidate gaps in the coarse pass (at quantiles of the recorded velocities)
_PROFILE_FINE_MAX = 96  # gaps in the fine pass, around the two best coarse candidates
_THR_MIN_DEG_PER_S = 0.5  # lowest coarse candidate (a lower gap is still reachable in the fine pass)
_PROFILE_ITERS = 8  # Levenberg-Marquardt steps per candidate
POLISH_ITERS = 200
_POLISH_LANES = 4  # best gaps polished to convergence: neighbouring gaps can tie to a few digits


def params_at(x, template, fixed, thr):
    """The parameter set of flat unconstrained values `x` (the free leaves of
    `template`'s structure) with the threshold set to `thr` (deg/s)."""
    p = from_raw(eqx.combine(unflatten(x, template), fixed))
    return eqx.tree_at(leaf("thr_deg_per_s"), p, thr)


def _ls_residuals(x, template, fixed, data, thr):
    return residuals(params_at(x, template, fixed, thr), data).ravel()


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


def global_thr(x0, template, fixed, data, velocities, progress):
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
    mids = np.array([gap_midpoint(velocities, float(cand[i])) for i in lanes])
    r = _profile_thr(jnp.asarray(np.stack(starts)), jnp.asarray(mids), template, fixed, data, POLISH_ITERS)
    f = np.where(np.isfinite(np.asarray(r.f)), np.asarray(r.f), np.inf)[:n]
    b = int(np.argmin(f))
    for j, i in enumerate(lanes[:n]):
        all_f[all_idx.index(i)] = f[j]
    n_iter = 2 * _PROFILE_ITERS + (_PROFILE_ITERS if fine else 0) + int(np.max(np.asarray(r.n_iter)))
    profile = (cand[np.asarray(all_idx)], np.asarray(all_f))
    return float(mids[b]), r.x[b], float(f[b]), bool(r.converged[b]), float(r.gnorm[b]), n_iter, profile


def gap_midpoint(velocities: np.ndarray, thr: float) -> float:
    lo, hi = velocity_gap(velocities, thr)
    return 0.5 * (lo + hi) if (hi is not None and math.isfinite(lo)) else thr
