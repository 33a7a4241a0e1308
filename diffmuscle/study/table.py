"""The factor table: one row per trial, in groups that share one compiled
closed loop (controller, reference, plant kind, n_sub).

Random factors are drawn from ``numpy.random.default_rng([seed,
crc32(name)])``: a trial's value depends on its (seed, draw) only, so every
controller and every grid cell sees the same plants (common random
numbers, paired comparisons).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable

import numpy as np

from .config import (
    LOAD_KEYS,
    ControllerSpec,
    Factor,
    ReferenceSpec,
    StudyConfig,
    _err,
    _plant_value_check,
    check_load_value,
    group_rows,
)


@dataclasses.dataclass(frozen=True)
class Group:
    """Rows ``start:stop`` of the table share this static structure (one
    compiled closed loop): controller, reference, plant kind and n_sub."""

    controller: ControllerSpec
    reference: ReferenceSpec
    plant: str
    n_sub: int
    start: int
    stop: int


_STR_COLUMNS = ("model_velocity", "model_transform", "controller", "controller_kind", "reference", "plant")


class Table:
    """The factor table, generated chunk by chunk: `rows(start, stop)` gives
    the columns of rows ``start:stop`` (a dict of NumPy arrays of shape
    ``(stop - start,)``; string columns unicode, of one width for the whole
    table) in memory proportional to the chunk, from the config and its
    seeds alone. `columns` is the whole table at once (small studies).
    `groups` partition the rows."""

    def __init__(self, config: StudyConfig, groups: tuple[Group, ...]):
        self.config = config
        self.groups = groups
        self._grid = [config.loads[k] for k in LOAD_KEYS] + list(config.errors.values()) + [config.noise]
        fixed = [f.name for f in self._grid if not f.is_random]
        rand = [f.name for f in self._grid if f.is_random]
        self.names = ("model_velocity", "model_transform", *fixed, "seed", "draw", *rand)
        self.names += ("controller", "controller_kind", "reference", "plant", "n_sub", "row")
        width = {k: 1 for k in _STR_COLUMNS}
        for g in groups:
            for k, v in zip(_STR_COLUMNS, _group_strings(config, g), strict=True):
                width[k] = max(width[k], *(len(x) for x in v))
        self._str_dtype = {k: np.dtype(f"U{w}") for k, w in width.items()}

    @property
    def n_rows(self) -> int:
        return self.groups[-1].stop if self.groups else 0

    def dtype(self, name: str) -> np.dtype:
        """The dtype of column `name`."""
        if name in self._str_dtype:
            return self._str_dtype[name]
        return np.dtype(np.int64) if name in ("seed", "draw", "n_sub", "row") else np.dtype(np.float64)

    def group_of(self, row: int) -> Group:
        """The group holding `row`."""
        starts = [g.start for g in self.groups]
        return self.groups[int(np.searchsorted(starts, row, side="right")) - 1]

    def rows(self, start: int, stop: int, names: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """Columns `names` (default all, in table order) of rows ``start:stop``,
        which may span groups."""
        names = self.names if names is None else names
        parts = []
        for g in self.groups:
            a, b = max(start, g.start), min(stop, g.stop)
            if a < b:
                parts.append(self._group_rows(g, np.arange(a, b), names))
        if len(parts) == 1:
            return parts[0]
        if not parts:
            return {k: np.empty(0, self.dtype(k)) for k in names}
        return {k: np.concatenate([p[k] for p in parts]) for k in names}

    def take(self, rows: np.ndarray, names: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """Columns `names` (default all) of the given rows (sorted, shape ``(n,)``)."""
        names = self.names if names is None else names
        rows = np.asarray(rows, np.int64)
        parts = [self._group_rows(g, rows[(rows >= g.start) & (rows < g.stop)], names) for g in self.groups]
        return {k: np.concatenate([p[k] for p in parts]) if parts else np.empty(0, self.dtype(k)) for k in names}

    @functools.cached_property
    def columns(self) -> dict[str, np.ndarray]:
        """The whole table (memory proportional to the number of trials)."""
        return self.rows(0, self.n_rows)

    def models(self, g: Group) -> tuple[dict[str, np.ndarray], Callable[[int, int], np.ndarray]]:
        """The distinct controller models of group `g` when no load factor is
        random: the columns ``model_velocity, model_transform`` and the
        `LOAD_KEYS` over the grid of those factors (one row per model), and a
        function giving the model of each of rows ``a:b``."""
        axes = self._axes(g)
        keep = [i for i, (name, _) in enumerate(axes) if name in ("model_velocity", "model_transform", *LOAD_KEYS)]
        shape = tuple(len(axes[i][1]) for i in keep)
        grid = np.unravel_index(np.arange(math.prod(shape)), shape)
        cols = {axes[i][0]: axes[i][1][j] for i, j in zip(keep, grid, strict=True)}
        full = tuple(len(v) for _, v in axes)

        def model_of(a: int, b: int) -> np.ndarray:
            idx = np.unravel_index(np.arange(a - g.start, b - g.start), full)
            return np.ravel_multi_index(tuple(idx[i] for i in keep), shape)

        return cols, model_of

    def _axes(self, g: Group) -> list[tuple[str, np.ndarray]]:
        """The group's grid, last axis fastest: model velocity, transform, grid factors, seeds, draws."""
        mvs = _group_strings(self.config, g)[0]
        axes = [("model_velocity", np.array(mvs)), ("model_transform", np.array(self.config.model_transform))]
        axes += [(f.name, np.array(f.grid)) for f in self._grid if not f.is_random]
        return axes + [("seed", np.array(self.config.seeds)), ("draw", np.arange(self.config.draws))]

    def _group_rows(self, g: Group, rows: np.ndarray, names) -> dict[str, np.ndarray]:
        config = self.config
        _, _, ctrl, kind, ref, plant = _group_strings(config, g)
        n = rows.size
        const = {"controller": ctrl[0], "controller_kind": kind[0], "reference": ref[0], "plant": plant[0], "n_sub": g.n_sub}
        cols, idx = {}, ()
        if any(k not in const and k != "row" for k in names):  # (a group's constants need no grid position)
            axes = self._axes(g)
            idx = np.unravel_index(rows - g.start, tuple(len(v) for _, v in axes))
            cols = {name: vals[i] for (name, vals), i in zip(axes, idx, strict=True)}
        out = {}
        by_seed = None
        for k in names:
            if k in cols:
                v = cols[k]
            elif k in const:
                v = np.full(n, const[k])
            elif k == "row":
                v = rows
            else:
                if by_seed is None:
                    by_seed = _by_seed(idx[-2], cols["draw"], config.seeds)
                v = _random_column(next(f for f in self._grid if f.name == k), by_seed, n)
            out[k] = v.astype(self.dtype(k), copy=False)
        return out


def _group_strings(config: StudyConfig, g: Group) -> tuple[tuple[str, ...], ...]:
    """The string values a group's rows take, per string column (`_STR_COLUMNS`)."""
    mvs = (g.controller.model_velocity,) if g.controller.model_velocity else config.model_velocity
    return mvs, config.model_transform, (g.controller.name,), (g.controller.kind,), (g.reference.name,), (g.plant,)


def _random_column(f: Factor, by_seed: list[tuple[int, np.ndarray, np.ndarray]], n: int) -> np.ndarray:
    """A random factor's values at `n` rows given as `by_seed`: ``(seed, rows
    of that seed, their draws)``; each seed's draws are read as one slice of
    its stream."""
    out = np.empty(n)
    for s, m, d in by_seed:
        lo = int(d.min())
        out[m] = f.draw(s, int(d.max()) - lo + 1, lo)[d - lo]
    return out


def _by_seed(seed_idx: np.ndarray, draw: np.ndarray, seeds: tuple[int, ...]) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """Rows grouped by seed: ``(seed, row positions, draws)`` per seed present."""
    if seed_idx.size and seed_idx[0] == seed_idx[-1] and np.all(seed_idx == seed_idx[0]):
        return [(int(seeds[seed_idx[0]]), slice(None), draw)]
    out = []
    for i in np.unique(seed_idx):
        m = np.nonzero(seed_idx == i)[0]
        out.append((int(seeds[i]), m, draw[m]))
    return out


def build_table(config: StudyConfig) -> Table:
    """The study's trials as a [`Table`][], one row per trial.

    Grid factors are crossed; random factors are drawn per (seed, draw) and
    checked value by value (one seed at a time) against the plant's
    validity limits. Nothing proportional to the number of trials is
    allocated until `Table.columns` is read.
    """
    _check_drawn(config)
    groups = []
    start = 0
    factors = [*config.loads.values(), *config.errors.values(), config.noise]
    per_structure = group_rows(config.model_transform, factors, config.seeds, config.draws)
    for ctrl in config.controllers:
        mvs = (ctrl.model_velocity,) if ctrl.model_velocity else config.model_velocity
        for ref in config.references:
            for plant in config.plants:
                for n_sub in config.n_sub if plant == "continuous" else (0,):
                    n = len(mvs) * per_structure
                    groups.append(Group(ctrl, ref, plant, n_sub, start, start + n))
                    start += n
    return Table(config, tuple(groups))


def _check_drawn(config: StudyConfig) -> None:
    """Random draws can leave the valid range (a normal error): name the first."""
    for k, f in config.errors.items():
        if not f.is_random:
            continue
        for s in config.seeds:
            vals = f.draw(s, config.draws)
            for v in (vals.min(), vals.max()):
                _plant_value_check(
                    config.source,
                    k,
                    dataclasses.replace(f, grid=(float(v),), dist=None, args=None),
                    config.model_dict,
                    config.loads,
                )
    for k, f in config.loads.items():
        if f.is_random:
            for s in config.seeds:
                vals = f.draw(s, config.draws)
                lo = vals.min()
                if lo <= 0 and k != "phi_nom_deg":
                    raise _err(config.source, f"loads.{k}", f"seed {s} draws {lo:.6g} <= 0; narrow the distribution")
                for v in (lo, vals.max()):
                    check_load_value(config.source, k, float(v), note=f" (a draw of seed {s}; narrow the distribution)")
