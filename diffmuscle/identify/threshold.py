"""Global search of the dynamic factor's threshold.

The exact teacher loss is piecewise constant in thr (it changes only when
thr crosses a recorded velocity), so thr is searched over the gaps between
recorded velocities: a profile with every other free parameter re-fitted by
Levenberg-Marquardt for each candidate, the candidates vmapped."""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import newton
from .data import velocity_gap
from .objective import residuals
from .parameterisation import from_raw, leaf, unflatten

_PROFILE_COARSE = 32  # candidate gaps in the coarse pass (at quantiles of the recorded velocities)
_LANES = 32  # lanes of the one compiled profile program (a pass takes as many blocks as it needs)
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
def _profile_thr(x0s, thrs, max_iters, template, fixed, data):
    """Levenberg-Marquardt from each start ``x0s[e, i]`` at the fixed
    threshold ``thrs[e, i]`` for at most ``max_iters[e, i]`` iterations, for
    every experiment e (the leading axis of `template`, `fixed` and `data`)
    and lane i, as one program. The lanes run one after another (`lax.map`),
    so each stops at its own convergence and a lane with ``max_iters = 0``
    costs nothing: every pass of the search, the polish included, is this one
    compiled program at one lane count.

    **Returns:** a `newton.NewtonResult` with leading axes ``(E, L)``.
    """
    model = newton.least_squares_model(_ls_residuals)

    def lanes(x0s, thrs, max_iters, template, fixed, data):
        def one(lane):
            x0, thr, max_iter = lane
            return newton.damped_newton(model, _ls_value, x0, template, fixed, data, thr, max_iter=max_iter)

        return jax.lax.map(one, (x0s, thrs, max_iters))

    return jax.vmap(lanes)(x0s, thrs, max_iters, template, fixed, data)


def _thr_candidates(velocities: np.ndarray) -> np.ndarray:
    """Midpoints of every gap between distinct positive recorded velocities
    (and one beyond the largest), sorted: each stands for its whole gap."""
    v = np.unique(np.round(velocities[velocities > 0], 12))
    if v.size == 0:
        return np.array([1.0])
    mids = 0.5 * (v[1:] + v[:-1])
    return np.concatenate([[0.5 * v[0]], mids, [v[-1] + max(1.0, 0.05 * v[-1])]])


def _coarse_indices(cand: np.ndarray) -> np.ndarray:
    """At most `_PROFILE_COARSE` candidates spread geometrically in velocity
    (not in gap index: most gaps lie among the near-zero velocities of rests,
    where no muscle puts its threshold)."""
    if cand.size <= _PROFILE_COARSE:
        return np.arange(cand.size)
    lo = max(_THR_MIN_DEG_PER_S, float(cand[0]))
    targets = np.geomspace(lo, max(float(cand[-1]), 2.0 * lo), _PROFILE_COARSE)
    return np.unique(np.clip(np.searchsorted(cand, targets), 0, cand.size - 1))


def _fine_indices(idx: np.ndarray, f: list, n_cand: int) -> list[int]:
    """Every gap between the coarse neighbours of the two best coarse
    candidates not yet tried (at most `_PROFILE_FINE_MAX`, the nearest first)."""
    seen, fine = {int(i) for i in idx}, []
    for j in np.argsort(f)[:2]:
        lo_i = int(idx[j - 1]) if j > 0 else 0
        hi_i = int(idx[j + 1]) if j + 1 < idx.size else n_cand - 1
        window = [i for i in range(lo_i, hi_i + 1) if i not in seen]
        window.sort(key=lambda i: abs(i - int(idx[j])))
        for i in window[: _PROFILE_FINE_MAX // 2]:
            seen.add(i)
            fine.append(i)
    return fine


def _profile_lanes(thrs, starts, n_params, template, fixed, data, max_iter):
    """`_profile_thr` at the thresholds ``thrs[e]`` (a list per experiment,
    lengths may differ) from the starts ``starts[e]`` (one row each), in
    blocks of `_LANES` lanes per experiment (`n_params` free values each);
    the unused lanes of a block get no iterations, so every pass reuses one
    compiled program.

    **Returns:** per experiment, one `newton.NewtonResult` of NumPy arrays
    with a leading axis over its candidates (a non-finite `f` as inf)."""
    E = len(thrs)
    empty = newton.NewtonResult(np.zeros((0, n_params)), np.zeros(0), np.zeros(0), np.zeros(0, np.int64), np.zeros(0, bool))
    parts: list[list] = [[empty] for _ in range(E)]
    longest = max(len(t) for t in thrs)
    for k in range(0, longest, _LANES):
        T, X, M, counts = np.ones((E, _LANES)), np.zeros((E, _LANES, n_params)), np.zeros((E, _LANES), np.int64), []
        for e in range(E):
            part = thrs[e][k : k + _LANES]
            n = len(part)
            counts.append(n)
            if n:
                T[e, :n] = part
                X[e, :n] = np.stack(starts[e][k : k + _LANES])
                M[e, :n] = max_iter
        r = _profile_thr(jnp.asarray(X), jnp.asarray(T), jnp.asarray(M), template, fixed, data)
        r = jax.tree.map(np.asarray, r)
        for e in range(E):
            parts[e].append(jax.tree.map(lambda a, e=e, n=counts[e]: a[e, :n], r))
    out = []
    for e in range(E):
        res = jax.tree.map(lambda *a: np.concatenate(a), *parts[e])
        out.append(eqx.tree_at(lambda q: q.f, res, np.where(np.isfinite(res.f), res.f, np.inf)))
    return out


class ThrSearch(NamedTuple):
    """The outcome of [`global_thr`][] for one experiment: the best `thr`
    (deg/s, the midpoint of its gap), the free values `x` there, the
    least-squares value `f` (half the sum of squared residuals), whether the
    polish converged, its gradient max-norm, the Levenberg-Marquardt
    iterations, and the profile (candidate thr, value) for the
    multimodality check."""

    thr: float
    x: np.ndarray
    f: float
    converged: bool
    gnorm: float
    n_iter: int
    profile: tuple[np.ndarray, np.ndarray]


def global_thr(x0, template, fixed, data, velocities, progress) -> list[ThrSearch]:
    """The best gap for thr in each experiment, every candidate with the
    other parameters re-fitted; the experiments (leading axis of `x0`
    `(E, P)`, `template`, `fixed`, `data`; `velocities` a list of E arrays of
    recorded velocities) are searched together, each pass one program.

    1. Coarse: `_PROFILE_COARSE` candidates spread geometrically over the
       recorded velocities, from `x0`.
    2. Coarse again, warm: every candidate from the best point of pass 1, so
       the profile compares thresholds, not how far each start had to go.
    3. Fine: every gap between the coarse neighbours of the two best coarse
       candidates (at most `_PROFILE_FINE_MAX`, the nearest first).
    4. Polish: the `_POLISH_LANES` best gaps to convergence; the lowest wins
       (near-ties between neighbouring gaps are decided only there).
    """
    x0 = np.asarray(x0)
    E, P = x0.shape
    cand = [_thr_candidates(v) for v in velocities]
    idx = [_coarse_indices(c) for c in cand]
    coarse = [c[i] for c, i in zip(cand, idx, strict=True)]

    def profile(thrs, starts, max_iter):
        return _profile_lanes(thrs, starts, P, template, fixed, data, max_iter)

    r1 = profile(coarse, [[x0[e]] * idx[e].size for e in range(E)], _PROFILE_ITERS)
    warm = [r1[e].x[int(np.argmin(r1[e].f))] for e in range(E)]
    r2 = profile(coarse, [[warm[e]] * idx[e].size for e in range(E)], _PROFILE_ITERS)
    progress("thr profile (coarse)", 2 * _PROFILE_ITERS, float(min(np.min(r.f) for r in r2)), float("nan"))
    fine = [_fine_indices(idx[e], r2[e].f, cand[e].size) for e in range(E)]
    best_x = [r2[e].x[int(np.argmin(r2[e].f))] for e in range(E)]
    r3 = profile([cand[e][fine[e]] for e in range(E)], [[best_x[e]] * len(fine[e]) for e in range(E)], _PROFILE_ITERS)
    all_idx = [list(idx[e]) + fine[e] for e in range(E)]
    all_f = [np.concatenate([r2[e].f, r3[e].f]) for e in range(E)]
    all_x = [np.concatenate([r2[e].x, r3[e].x]) for e in range(E)]
    progress("thr profile (fine)", max(len(i) for i in all_idx), float(min(np.min(f) for f in all_f)), float("nan"))
    lanes = [[all_idx[e][j] for j in np.argsort(all_f[e])[:_POLISH_LANES]] for e in range(E)]
    mids = [[gap_midpoint(velocities[e], float(cand[e][i])) for i in lanes[e]] for e in range(E)]
    starts = [[all_x[e][all_idx[e].index(i)] for i in lanes[e]] for e in range(E)]
    polished = profile(mids, starts, POLISH_ITERS)
    out = []
    for e in range(E):
        r = polished[e]
        b = int(np.argmin(r.f))
        for j, i in enumerate(lanes[e]):
            all_f[e][all_idx[e].index(i)] = r.f[j]
        n_iter = 2 * _PROFILE_ITERS + (_PROFILE_ITERS if fine[e] else 0) + int(np.max(r.n_iter))
        out.append(
            ThrSearch(
                thr=float(mids[e][b]),
                x=r.x[b],
                f=float(r.f[b]),
                converged=bool(r.converged[b]),
                gnorm=float(r.gnorm[b]),
                n_iter=n_iter,
                profile=(cand[e][np.asarray(all_idx[e])], all_f[e]),
            )
        )
    return out


def gap_midpoint(velocities: np.ndarray, thr: float) -> float:
    """The midpoint of the gap between recorded velocities that holds `thr`
    (`thr` itself if it lies above them all)."""
    lo, hi = velocity_gap(velocities, thr)
    return 0.5 * (lo + hi) if (hi is not None and math.isfinite(lo)) else thr
