"""Summaries of a study's rms errors per controller (and reference): in
memory (`summarise`) or streamed over the result blocks of any size
(`summarise_blocks`: Chan's merge of per-block means and sums of squares,
exact medians by narrowing histograms over further passes)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Iterator

import numpy as np

_BINS = 4096  # histogram bins per pass of the median search
_COLLECT_MAX = 1 << 16  # values of one median window kept in memory for the exact pick


def summarise(columns: dict[str, np.ndarray], by: tuple[str, ...] = ("controller",)) -> list[dict]:
    """Per value of the `by` columns: n (trials), n_finite and n_diverged
    (trials whose rms is finite / is not), and the mean, sd (ddof 1),
    median, min and max of ``rms_deg`` (deg) over the finite trials (None
    where there are none). Ordered as first seen. Memory: the whole columns."""
    keys = np.stack([columns[b].astype(str) for b in by], axis=1)
    seen = []
    for row in map(tuple, keys):
        if row not in seen:
            seen.append(row)
    out = []
    for key in seen:
        m = np.all(keys == np.array(key), axis=1)
        rms = columns["rms_deg"][m]
        fin = rms[np.isfinite(rms)]
        entry = dict(zip(by, key, strict=False))
        entry.update(
            n=int(m.sum()),
            n_finite=int(fin.size),
            n_diverged=int(m.sum() - fin.size),
            mean_deg=float(fin.mean()) if fin.size else None,
            sd_deg=float(fin.std(ddof=1)) if fin.size > 1 else None,
            median_deg=float(np.median(fin)) if fin.size else None,
            min_deg=float(fin.min()) if fin.size else None,
            max_deg=float(fin.max()) if fin.size else None,
        )
        out.append(entry)
    return out


@dataclasses.dataclass
class RunningStats:
    """Count, mean, sum of squared deviations, min and max of a stream of
    finite values, merged block by block (Chan, Golub & LeVeque's update:
    no cancellation, whatever the block sizes)."""

    n: int = 0
    mean: float = 0.0
    m2: float = 0.0
    lo: float = np.inf
    hi: float = -np.inf

    def add(self, x: np.ndarray) -> None:
        nb = x.size
        if nb == 0:
            return
        mb = float(x.mean())
        m2b = float(np.sum((x - mb) ** 2))
        n = self.n + nb
        d = mb - self.mean
        self.mean += d * nb / n
        self.m2 += m2b + d * d * self.n * nb / n
        self.n = n
        self.lo, self.hi = min(self.lo, float(x.min())), max(self.hi, float(x.max()))

    @property
    def sd(self) -> float | None:
        return float(np.sqrt(self.m2 / (self.n - 1))) if self.n > 1 else None


def kth_smallest(passes: Callable[[], Iterable[tuple[int, np.ndarray]]], targets: dict[int, list[int]], bounds) -> dict:
    """The exact k-th smallest values (0-based ranks) of several streams at
    once, in memory independent of their length.

    `passes()` yields ``(stream, values)`` blocks (finite values) anew on
    every call; `targets` maps a stream to its ranks; `bounds` a stream to
    its ``(min, max)``. Each pass counts the values of every open window
    in `_BINS` bins and narrows it to the bin holding the rank, until the
    window holds at most `_COLLECT_MAX` values (then one pass keeps them and
    picks exactly) or a single value.

    **Returns:** ``{(stream, k): value}``.
    """
    # an open window: [lo, hi) (hi closed at the top) and the count of values below it
    win = {(s, k): [bounds[s][0], bounds[s][1], 0, True] for s, ks in targets.items() for k in ks}
    found = {}
    while len(found) < len(win):
        open_ = {key: w for key, w in win.items() if key not in found}
        counts = {key: np.zeros(_BINS, np.int64) for key in open_}
        edges = {key: np.linspace(w[0], w[1], _BINS + 1) for key, w in open_.items()}
        for s, x in passes():
            for key, w in open_.items():
                if key[0] != s:
                    continue
                inside = x[(x >= w[0]) & ((x <= w[1]) if w[3] else (x < w[1]))]
                b = np.clip(np.searchsorted(edges[key], inside, side="right") - 1, 0, _BINS - 1)
                counts[key] += np.bincount(b, minlength=_BINS)
        collect = {}
        for key, w in open_.items():
            c = np.cumsum(counts[key])
            i = int(np.searchsorted(c, key[1] - w[2], side="right"))
            below = w[2] + (int(c[i - 1]) if i else 0)
            e = edges[key]
            top = w[3] and i == _BINS - 1
            w[:] = [float(e[i]), float(e[i + 1]) if i < _BINS - 1 else w[1], below, top]
            if w[0] == w[1] or np.nextafter(w[0], np.inf) >= w[1] and not top:
                found[key] = w[0]  # a window of one representable value
            elif counts[key][i] <= _COLLECT_MAX:
                collect[key] = []
        if collect:
            for s, x in passes():
                for key in collect:
                    if key[0] == s:
                        w = win[key]
                        collect[key].append(x[(x >= w[0]) & ((x <= w[1]) if w[3] else (x < w[1]))])
            for key, parts in collect.items():
                vals = np.sort(np.concatenate(parts))
                found[key] = float(vals[key[1] - win[key][2]])
    return found


def summarise_blocks(
    blocks: Callable[[], Iterator[tuple[tuple[str, ...], np.ndarray]]], by: tuple[str, ...] = ("controller",)
) -> list[dict]:
    """`summarise`'s output from a stream: `blocks()` yields ``(key, rms_deg)``
    anew on every call, `key` the block's values of the `by` columns (a
    block has one key: a study's chunk is one group). Same numbers as
    `summarise` (mean and sd to rounding), in memory independent of the
    number of trials."""
    stats: dict[tuple[str, ...], RunningStats] = {}
    n_all: dict[tuple[str, ...], int] = {}
    for key, rms in blocks():
        st = stats.setdefault(key, RunningStats())
        n_all[key] = n_all.get(key, 0) + rms.size
        st.add(rms[np.isfinite(rms)])
    keys = list(stats)
    code = {k: i for i, k in enumerate(keys)}
    # the median: the middle value, or the mean of the two middle values (as np.median)
    targets = {code[k]: sorted({(s.n - 1) // 2, s.n // 2}) for k, s in stats.items() if s.n}
    bounds = {code[k]: (s.lo, s.hi) for k, s in stats.items() if s.n}

    def passes():
        for key, rms in blocks():
            yield code[key], rms[np.isfinite(rms)]

    kth = kth_smallest(passes, targets, bounds) if targets else {}
    out = []
    for k in keys:
        s = stats[k]
        med = None
        if s.n:
            a, b = targets[code[k]][0], targets[code[k]][-1]
            med = float(np.mean([kth[(code[k], a)], kth[(code[k], b)]]))
        entry = dict(zip(by, k, strict=True))
        entry.update(
            n=n_all[k],
            n_finite=s.n,
            n_diverged=n_all[k] - s.n,
            mean_deg=s.mean if s.n else None,
            sd_deg=s.sd,
            median_deg=med,
            min_deg=s.lo if s.n else None,
            max_deg=s.hi if s.n else None,
        )
        out.append(entry)
    return out


def format_summary(summary: list[dict], by: tuple[str, ...] = ("controller",)) -> str:
    """A plain-text table of `summarise`'s output (diverged trials, and
    trials whose K tuning did not bracket its target, counted after their row)."""

    def f(x):
        return "-" if x is None else f"{x:.3f}"

    head = "".join(f"{b:<14}" for b in by) + f"{'n':>8} {'mean':>8} {'sd':>8} {'median':>8}  (rms, deg)"
    lines = [head]
    for e in summary:
        n_bad = e.get("n_diverged", e["n"] - e["n_finite"])
        notes = [f"{n_bad} diverged"] if n_bad else []
        if e.get("n_K_unbracketed"):
            notes.append(f"{e['n_K_unbracketed']} K unbracketed")
        bad = f"  ({', '.join(notes)})" if notes else ""
        lines.append(
            "".join(f"{e[b]:<14}" for b in by) + f"{e['n']:>8} {f(e['mean_deg']):>8} {f(e['sd_deg']):>8} "
            f"{f(e['median_deg']):>8}{bad}"
        )
    return "\n".join(lines)
