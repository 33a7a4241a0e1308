"""Global search of the dynamic factor's threshold.

The exact teacher loss is piecewise constant in thr (it changes only when
thr crosses a recorded velocity), so thr is searched over the gaps between
recorded velocities: a profile with every other free parameter re-fitted by
Levenberg-Marquardt for each candidate, the candidates vmapped.

Recorded velocities are the model's own quotients (`model.velocity_deg_per_s`),
so a candidate splits the samples exactly as the model's ``v > thr`` does.
Values equal up to rounding form a cluster (`_clusters`): the samples of a
stretch that slid at ``v = thr`` have quotients a few ulp either side of
thr, and which side each lands on decided its branch in the data. The
passes compare the gaps between clusters (and a split of each cluster); the
last one tries every gap inside the cluster at the winner.

A split inside a cluster of imposed velocities alone (a ramp's samples) is
kept as the estimate, but it is not reported as thr's interval
(`thr_gap`): such samples share one true velocity, so the rounding that
splits them tells thr from the velocity itself only where the model is
exactly right (a truth at exactly a ramp velocity: the split fits to 1e-23).
Where it is not (imposed trials alone, the start's knots defaults), the
split fitted a few samples' last bits, and the gap inside the cluster,
1.4e-13 deg/s wide, missed truths of 6.7-11.5 deg/s (an audit, 2026-12-25).
The interval is then the cluster with the gaps on both sides of it."""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import _exported
from .._dtypes import as_array
from . import newton
from .data import velocity_gap
from .objective import residuals
from .parameterisation import from_raw, leaf, unflatten

_PROFILE_COARSE = 32  # candidate gaps in the coarse pass (at quantiles of the recorded velocities)
_LANES = 32  # lanes of the one compiled profile program (a pass takes as many blocks as it needs)
_PROFILE_FINE_MAX = 96  # gaps in the fine pass, around the two best coarse candidates
_THR_MIN_DEG_PER_S = 0.5  # lowest coarse candidate (a lower gap is still reachable in the fine pass)
_PROFILE_ITERS = 3  # Levenberg-Marquardt steps per candidate of the coarse and fine passes (from a warm point: ranks only)
_START_ITERS = 5  # steps per candidate of the first pass (from the start) and of the micro-gaps
POLISH_ITERS = 200
_POLISH_LANES = 4  # best gaps polished to convergence: neighbouring gaps can tie to a few digits
_CLUSTER_REL = 1e-9  # recorded velocities this close (relative) are one physical velocity up to rounding
_FIRST_PASS = 8  # coarse candidates of the first pass (from the start), spread over the coarse ones


def params_at(x, template, fixed, thr):
    """The parameter set of flat unconstrained values `x` (the free leaves of
    `template`'s structure) with the threshold set to `thr` (deg/s)."""
    p = from_raw(eqx.combine(unflatten(x, template), fixed))
    return eqx.tree_at(leaf("thr_deg_per_s"), p, thr)


def _ls_residuals(x, template, fixed, data, thr):
    return residuals(params_at(x, template, fixed, thr), data).ravel()


def _ls_value(x, template, fixed, data, thr):
    return 0.5 * jnp.sum(_ls_residuals(x, template, fixed, data, thr) ** 2)


@_exported.program(lambda leaves, args: newton.NewtonResult(*leaves))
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


def _midpoints(lo, hi):
    """A threshold inside each gap ``[lo, hi)`` (arrays): its midpoint, or
    `lo` itself where the midpoint rounds to `hi` (two adjacent floats), so
    that ``lo <= thr < hi``: the model's ``v > thr`` splits the samples at the gap."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    mid = 0.5 * (lo + hi)
    return np.where((mid >= lo) & (mid < hi), mid, lo)


def _clusters(velocities: np.ndarray) -> list[np.ndarray]:
    """The distinct positive recorded velocities, sorted, in clusters of
    values within `_CLUSTER_REL` (relative) of their neighbour: the samples
    of one physical velocity whose quotients differ by rounding (a stretch
    sliding at ``v = thr``, a ramp). Between clusters lie the gaps the
    search compares; inside one lie the micro-gaps of `_micro_candidates`."""
    v = np.unique(velocities[velocities > 0])
    if v.size == 0:
        return []
    cut = np.flatnonzero(np.diff(v) > _CLUSTER_REL * np.maximum(1.0, v[1:])) + 1
    return np.split(v, cut)


def _thr_candidates(velocities: np.ndarray) -> np.ndarray:
    """Midpoints of every gap between clusters of positive recorded
    velocities (`_clusters`; one below the lowest, one beyond the largest),
    and of the gaps at a quarter, half and three quarters of each cluster of
    several values (a stretch sliding at thr splits there, by rounding, into
    samples on either branch; `_micro_candidates` refines the split), sorted:
    each stands for its whole gap."""
    c = _clusters(velocities)
    if not c:
        return np.array([1.0])
    lo = np.array([x[0] for x in c])
    hi = np.array([x[-1] for x in c])
    mids = [_midpoints(hi[:-1], lo[1:])]
    for x in c:
        if x.size > 1:
            inner = _midpoints(x[:-1], x[1:])
            mids.append(inner[np.unique(np.round(np.array([0.25, 0.5, 0.75]) * (inner.size - 1)).astype(int))])
    return np.sort(np.concatenate([[0.5 * lo[0]], *mids, [hi[-1] + max(1.0, 0.05 * hi[-1])]]))


def _micro_candidates(velocities: np.ndarray, thr: float) -> np.ndarray:
    """Midpoints of every gap inside the clusters (`_clusters`) that hold
    `thr` or border its gap: where a cluster's samples lie on both sides of
    the true thr (a stretch sliding at ``v = thr``, its quotients scattered
    around thr by a few ulp), only one of those gaps holds the truth, and
    noise-free data say which (the others give some samples the other
    branch). Empty when no such cluster has several values."""
    v = velocities[velocities > 0]
    lo = v[v <= thr].max(initial=-np.inf)
    hi = v[v > thr].min(initial=np.inf)
    out = [_midpoints(x[:-1], x[1:]) for x in _clusters(velocities) if x.size > 1 and x[0] <= hi and x[-1] >= lo]
    return np.concatenate(out) if out else np.zeros(0)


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
        r = _profile_thr(as_array(X), as_array(T), as_array(M), template, fixed, data)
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

    1. Start: `_FIRST_PASS` of the coarse candidates (below), spread over
       them, from `x0`; the best gives the warm point.
    2. Coarse: `_PROFILE_COARSE` candidates spread geometrically over the
       recorded velocities, every one from the warm point, so the profile
       compares thresholds, not how far each start had to go.
    3. Fine: every gap between the coarse neighbours of the two best coarse
       candidates (at most `_PROFILE_FINE_MAX`, the nearest first).
    4. Polish: the `_POLISH_LANES` best gaps to convergence; the lowest wins
       (near-ties between neighbouring gaps are decided only there).
    5. Micro-gaps: where the winner's gap is bordered by a cluster of
       velocities equal up to rounding (`_micro_candidates`), every gap
       inside it, then the best of them polished; one wins if it fits better.
    """
    x0 = np.asarray(x0)
    E, P = x0.shape
    cand = [_thr_candidates(v) for v in velocities]
    idx = [_coarse_indices(c) for c in cand]
    coarse = [c[i] for c, i in zip(cand, idx, strict=True)]

    def profile(thrs, starts, max_iter):
        return _profile_lanes(thrs, starts, P, template, fixed, data, max_iter)

    # the start only has to find the basin of a good thr: a few candidates, spread over the coarse ones
    first = [c[np.unique(np.linspace(0, c.size - 1, min(_FIRST_PASS, c.size)).round().astype(int))] for c in coarse]
    r1 = profile(first, [[x0[e]] * first[e].size for e in range(E)], _START_ITERS)
    warm = [r1[e].x[int(np.argmin(r1[e].f))] for e in range(E)]
    r2 = profile(coarse, [[warm[e]] * idx[e].size for e in range(E)], _PROFILE_ITERS)
    progress("thr profile (coarse)", _START_ITERS + _PROFILE_ITERS, float(min(np.min(r.f) for r in r2)), None)
    fine = [_fine_indices(idx[e], r2[e].f, cand[e].size) for e in range(E)]
    best_x = [r2[e].x[int(np.argmin(r2[e].f))] for e in range(E)]
    r3 = profile([cand[e][fine[e]] for e in range(E)], [[best_x[e]] * len(fine[e]) for e in range(E)], _PROFILE_ITERS)
    prof_thr = [np.concatenate([coarse[e], cand[e][fine[e]]]) for e in range(E)]
    all_f = [np.concatenate([r2[e].f, r3[e].f]) for e in range(E)]
    all_x = [np.concatenate([r2[e].x, r3[e].x]) for e in range(E)]
    progress("thr profile (fine)", max(t.size for t in prof_thr), float(min(np.min(f) for f in all_f)), None)
    won, n_iter = _polish_best(profile, velocities, prof_thr, all_f, all_x)
    n_iter = [_START_ITERS + _PROFILE_ITERS + (_PROFILE_ITERS if fine[e] else 0) + n_iter[e] for e in range(E)]
    micro = [_micro_candidates(velocities[e], won[e][0]) for e in range(E)]
    if any(m.size for m in micro):
        r4 = profile(micro, [[won[e][1].x] * micro[e].size for e in range(E)], _START_ITERS)
        m_f = [r4[e].f for e in range(E)]
        m_won, m_iter = _polish_best(profile, velocities, micro, m_f, [r4[e].x for e in range(E)])
        for e in range(E):
            if micro[e].size:
                n_iter[e] += _START_ITERS + m_iter[e]
                prof_thr[e] = np.concatenate([prof_thr[e], micro[e]])
                all_f[e] = np.concatenate([all_f[e], m_f[e]])
                if m_won[e][1].f < won[e][1].f:
                    won[e] = m_won[e]
    out = []
    for e in range(E):
        thr, r = won[e]
        order = np.argsort(prof_thr[e], kind="stable")
        out.append(
            ThrSearch(
                thr=thr,
                x=r.x,
                f=float(r.f),
                converged=bool(r.converged),
                gnorm=float(r.gnorm),
                n_iter=int(n_iter[e]),
                profile=(prof_thr[e][order], all_f[e][order]),
            )
        )
    return out


def _polish_best(profile, velocities, thrs, fs, xs):
    """The `_POLISH_LANES` best of the candidates ``thrs[e]`` (values
    ``fs[e]``, points ``xs[e]``) run to convergence from their points at
    their gaps' midpoints; their values in ``fs[e]`` are replaced (in place)
    by the polished ones. **Returns:** per experiment ``(thr, result)`` of
    the lowest, and the polish's iterations."""
    E = len(thrs)
    lanes = [list(np.argsort(fs[e])[:_POLISH_LANES]) for e in range(E)]
    mids = [[gap_midpoint(velocities[e], float(thrs[e][i])) for i in lanes[e]] for e in range(E)]
    polished = profile(mids, [[xs[e][i] for i in lanes[e]] for e in range(E)], POLISH_ITERS)
    won, iters = [], []
    for e in range(E):
        r = polished[e]
        if not lanes[e]:  # no candidates here (a micro-gap pass of another experiment)
            won.append((math.nan, None))
            iters.append(0)
            continue
        for j, i in enumerate(lanes[e]):
            fs[e][i] = r.f[j]
        b = int(np.argmin(r.f))
        won.append((float(mids[e][b]), jax.tree.map(lambda a, b=b: a[b], r)))
        iters.append(int(np.max(r.n_iter)))
    return won, iters


def thr_gap(velocities: np.ndarray, free: np.ndarray, thr: float) -> tuple[float, float | None]:
    """Noise-free thr's interval ``[lo, hi)``: the gap of `velocities` that
    holds `thr` (`velocity_gap`), or, where `thr` splits a cluster
    (`_clusters`) that holds none of the load trials' velocities `free`, from
    the largest velocity below that cluster to the smallest above it (`hi`
    None if none; see the module docstring)."""
    lo, hi = velocity_gap(velocities, thr)
    for c in _clusters(velocities):
        if c[0] <= thr < c[-1] and not np.isin(c, free).any():
            below, above = velocities[velocities < c[0]], velocities[velocities > c[-1]]
            return (float(below.max()) if below.size else -math.inf), (float(above.min()) if above.size else None)
    return lo, hi


def gap_midpoint(velocities: np.ndarray, thr: float) -> float:
    """The midpoint of the gap between recorded velocities that holds `thr`
    (`thr` itself if it lies above them all)."""
    lo, hi = velocity_gap(velocities, thr)
    return float(_midpoints(lo, hi)) if (hi is not None and math.isfinite(lo)) else thr
