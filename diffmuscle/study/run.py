"""Running a study: the table's rows in chunks of a memory-bounded size, each
chunk one jitted, vmapped closed loop sharded over every JAX device, its
results written to the checkpoint folder as soon as it is done; a rerun
resumes from the finished chunks.

Memory is flat in the number of trials: a chunk's factor columns are
generated from the config when it runs, and its results go to its chunk
file (or, without a checkpoint folder, to a small array per chunk).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from ..control.score import ran_away
from ..params import MuscleParams
from ..plant import ContinuousPlant, DiscretePlant
from .batch import _get_run_chunk, build_controllers, controller_gain, truth_params
from .checkpoint import (
    RESULT_KEYS,
    STATE_FILE,
    ChunkWriter,
    Segment,
    check_study_paths,
    chunk_dir,
    discard_study_files,
    load_checkpoint,
    remove_stale_temps,
    write_state,
)
from .config import ERROR_KEYS, LOAD_KEYS, MAX_TRIALS, StudyConfig, error_column
from .devices import batch_mesh, gather, put_global
from .lock import study_lock
from .table import Table


class _Progress:
    """Progress on stderr, at most one line per `every_s` seconds (and the last)."""

    def __init__(self, total: int, done: int, quiet: bool = False, every_s: float = 1.0):
        self.total, self.done, self.quiet, self.every_s = total, done, quiet, every_s
        self.t0 = time.perf_counter()
        self.last = -math.inf
        self.ran = 0

    def update(self, n: int, label: str) -> None:
        self.done += n
        self.ran += n
        now = time.perf_counter()
        if self.quiet or (now - self.last < self.every_s and self.done < self.total):
            return
        self.last = now
        dt = now - self.t0
        rate = self.ran / dt if dt > 0 else float("nan")
        eta = (self.total - self.done) / rate if rate > 0 else float("nan")
        pct = 100.0 * self.done / max(self.total, 1)
        print(
            f"study: {self.done}/{self.total} trials ({pct:5.1f} %), {rate:,.0f} trials/s, eta {eta:,.0f} s  [{label}]",
            file=sys.stderr,
            flush=True,
        )


def chunk_rows_for_memory(N: int, n_sub: int, max_memory_mb: float, itemsize: int) -> int:
    """How many trials fit in `max_memory_mb` of working memory.

    The study runs the score-only closed loop (nothing stacked over time),
    so per trial it holds the scanned inputs of shape `(N,)` (feedforward,
    error reference, score reference, noise, gathered reference, sample
    index) and a few dozen carry scalars; we count 16 arrays of N and a
    factor 2 for XLA's temporaries. n_sub adds no memory (the substeps live
    in the carry).
    """
    per_trial = 2 * (16 * N + 64) * itemsize
    # no chunk needs more rows than a table has (and --max-memory-mb 1e308 overflows to inf)
    return max(1, int(min(max_memory_mb * 2**20 / per_trial, MAX_TRIALS)))


def plan_chunks(pending: np.ndarray, chunk_rows: int) -> list[np.ndarray]:
    """Split the pending row indices of one group (sorted, shape ``(n,)``)
    into chunks of at most `chunk_rows` consecutive rows: a run of pending
    rows is cut where a finished row interrupts it, so every chunk is one
    row range and its file name (`chunk_name`) says exactly which rows it
    holds."""
    pending = np.asarray(pending)
    if pending.size == 0:
        return []
    cuts = np.nonzero(np.diff(pending) != 1)[0] + 1
    runs = [(int(r[0]), int(r[-1]) + 1) for r in np.split(pending, cuts)]
    return [np.arange(a, b) for a, b in _split(runs, chunk_rows)]


def _pending_ranges(start: int, stop: int, done: list[Segment]) -> list[tuple[int, int]]:
    """The row ranges of ``start:stop`` that no segment of `done` (sorted, disjoint) holds."""
    out, row = [], start
    for s in done:
        if s.stop <= row or s.start >= stop:
            continue
        if s.start > row:
            out.append((row, s.start))
        row = max(row, s.stop)
    if row < stop:
        out.append((row, stop))
    return out


def _split(ranges: list[tuple[int, int]], chunk_rows: int) -> list[tuple[int, int]]:
    return [(i, min(i + chunk_rows, b)) for a, b in ranges for i in range(a, b, chunk_rows)]


@dataclasses.dataclass
class StudyResult:
    """What `run_study` returns: where the results are (`segments`, sorted
    row ranges, in chunk files or in memory), the `table`, and the run's
    counts and timing (s). `summary` is `write_results`'s summary when
    `run_study` wrote the results (``write=True``), else None.

    `columns` (read on demand; memory proportional to the number of
    trials) is the table's columns plus ``status`` (``ok``, or ``diverged``
    where the closed loop gave a non-finite rms), ``rms_deg`` (deg; NaN
    where diverged), ``n_saturated_low``, ``n_saturated_high``, ``K``
    (the controller gain; NaN where it does not apply: a compensator) and
    ``K_tuning``: ``bracketed`` where the paper's step test found K,
    ``unbracketed`` where its search range did not bracket the overshoot
    target (K is then the range's edge, or beside a jump of the overshoot
    across the target; `control.tune`), ``given`` where
    the config gave K, empty for a compensator."""

    table: Table
    segments: list[Segment]
    n_run: int
    n_resumed: int
    seconds: float
    summary: dict | None = None

    @property
    def names(self) -> tuple[str, ...]:
        """The result columns, in order."""
        return (*self.table.names, *RESULT_COLUMNS)

    def blocks(self, names: tuple[str, ...] | None = None) -> Iterator[tuple[int, int, dict[str, np.ndarray]]]:
        """``(start, stop, columns)`` of each finished segment in row order:
        the result columns `names` (default all) of rows ``start:stop``."""
        names = self.names if names is None else names
        tnames = tuple(k for k in names if k in self.table.names)
        # the raw results the columns need
        raw = tuple(k for k in RESULT_KEYS if any(k in _RAW_OF.get(n, (n,)) for n in names))
        for seg in self.segments:
            cols = self.table.rows(seg.start, seg.stop, tnames) if tnames else {}
            if raw:
                cols.update(result_columns(seg.read(raw)))
            yield seg.start, seg.stop, {k: cols[k] for k in names}

    @functools.cached_property
    def columns(self) -> dict[str, np.ndarray]:
        parts = [c for _, _, c in self.blocks()]
        return {k: np.concatenate([p[k] for p in parts]) for k in self.names}


# the result columns after the table's, and the raw results (`RESULT_KEYS`) each is computed from
RESULT_COLUMNS = ("status", "rms_deg", "n_saturated_low", "n_saturated_high", "K", "K_tuning")
_RAW_OF = {"status": ("rms_deg",), "K_tuning": ("K_bracketed", "K")}
K_TUNING_DTYPE = np.dtype("U11")


def result_columns(values: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """A chunk's result columns from its raw values (some of `RESULT_KEYS`):
    ``status`` and ``rms_deg`` (NaN where the closed loop diverged) from
    the rms, ``K_tuning`` from ``K_bracketed`` and K (see `StudyResult`),
    and the others as int64 / float64."""
    out = {}
    if "rms_deg" in values:
        finite = ~ran_away(np.asarray(values["rms_deg"]))  # NaN, inf, or beyond a full turn
        out["status"] = np.where(finite, "ok", "diverged")
        # a diverged trial's rms is missing, not a number: NaN here, an empty cell in the CSV
        out["rms_deg"] = np.where(finite, values["rms_deg"], np.nan).astype(np.float64)
    for k in ("n_saturated_low", "n_saturated_high"):
        if k in values:
            out[k] = np.asarray(values[k], np.int64)
    if "K" in values:
        out["K"] = np.asarray(values["K"], np.float64)
    if "K_bracketed" in values:
        b = np.asarray(values["K_bracketed"])
        out["K_tuning"] = np.select([b == 1, b == 0], ["bracketed", "unbracketed"], "").astype(K_TUNING_DTYPE)
        if "K" in values:
            out["K_tuning"][(b < 0) & np.isfinite(values["K"])] = "given"
    return out


def run_study(
    config: StudyConfig,
    table: Table,
    out_dir: str | os.PathLike | None = None,
    *,
    chunk_rows: int | None = None,
    max_memory_mb: float = 1024.0,
    restart: bool = False,
    progress: bool = True,
    stop_after_chunks: int | None = None,
    write: bool = False,
    plots: bool = True,
    formats: tuple[str, ...] = ("png",),
) -> StudyResult:
    """Run every row of `table`.

    **Arguments:**
    - `config`, `table`: from `parse_config` / `build_table`.
    - `out_dir`: checkpoint folder (``chunks/``, ``study_state.json``; see
      `diffmuscle.study.checkpoint`); None runs without checkpoints, keeping
      each chunk's results in memory. The folder is locked (`study_lock`)
      for the whole run; in a multi-process run only process 0 writes.
    - `chunk_rows`: trials per chunk; default from `max_memory_mb` (MiB).
      Rounded up to a multiple of the device count.
    - `restart`: discard a checkpoint (of this or another config): delete
      the chunks and results a study wrote there, nothing else.
    - `stop_after_chunks`: stop after this many chunks (tests of resume).
    - `write`, `plots`, `formats`: also `write_results` to `out_dir` (with
      figures in `formats` if `plots`) before the folder's lock is released;
      the summary is then in ``result.summary``.

    **Returns:** a [`StudyResult`][].

    x64 must already be set as wanted (``config.float32`` means off).
    """
    from .output import write_results

    if out_dir is None:
        return _run_study(config, table, None, chunk_rows, max_memory_mb, restart, progress, stop_after_chunks)
    out = Path(out_dir)
    writer = jax.process_index() == 0
    if writer:
        check_study_paths(out, results=write, plots=write and plots)  # before anything is computed or locked
    with study_lock(out) if writer else contextlib.nullcontext():
        result = _run_study(config, table, out, chunk_rows, max_memory_mb, restart, progress, stop_after_chunks)
        if write and writer:
            result.summary = write_results(out, config, result, plots=plots, formats=formats)
    return result


@dataclasses.dataclass(frozen=True)
class _RunContext:
    """What every chunk of a run shares: the truth, the dtype, the device
    layout, the factor columns fed to the compiled chunk (`names` in the
    chunk, `x_cols` in the table) and the compiled chunk itself."""

    config: StudyConfig
    table: Table
    truth: MuscleParams
    dtype: type
    n_dev: int
    row_sh: NamedSharding
    rep_sh: NamedSharding
    mat_sh: NamedSharding
    absolute: dict[str, bool]
    names: tuple[str, ...]
    x_cols: tuple[str, ...]
    model_cols: tuple[str, ...]
    has_noise: bool
    per_chunk_models: bool
    run_chunk: Callable

    @property
    def itemsize(self) -> int:
        return 4 if self.config.float32 else 8


def _run_context(config: StudyConfig, table: Table) -> _RunContext:
    """The run's shared context; refuses a float64 study without x64."""
    dtype = jnp.float32 if config.float32 else jnp.float64
    if not config.float32 and not jax.config.jax_enable_x64:
        raise RuntimeError("run_study: float64 study needs jax_enable_x64 (or set float32 in the config)")
    mesh = batch_mesh()
    err_names = list(config.errors)
    return _RunContext(
        config=config,
        table=table,
        truth=truth_params(config, dtype),
        dtype=dtype,
        n_dev=mesh.devices.size,
        row_sh=NamedSharding(mesh, PartitionSpec("batch")),
        rep_sh=NamedSharding(mesh, PartitionSpec()),
        mat_sh=NamedSharding(mesh, PartitionSpec("batch", None)),
        absolute={k: (f.absolute or ERROR_KEYS[k][0] == "absolute") for k, f in config.errors.items()},
        names=tuple(LOAD_KEYS) + tuple(err_names) + ("noise_deg",),
        x_cols=tuple(LOAD_KEYS) + tuple(error_column(k) for k in err_names) + ("noise_deg",),
        model_cols=("model_velocity", "model_transform", *LOAD_KEYS),
        has_noise=config.noise.bounds()[1] > 0,
        per_chunk_models=any(config.loads[k].is_random for k in LOAD_KEYS),
        run_chunk=_get_run_chunk(),
    )


class _InterruptLatch:
    """Ctrl-C remembered until the end of the current chunk.

    Python raises KeyboardInterrupt at the next bytecode the main thread
    runs; when that is inside a garbage-collection callback (JAX registers
    one), the exception is printed as "Exception ignored" and lost, and the
    study ran to its end (2 of 6 tries in an audit, 2026-12-24). While the
    latch is on, SIGINT sets `requested` and then raises as before, and the
    chunk loop raises again at the next chunk boundary if the first one
    was lost. Only in the main thread (signal handlers live there)."""

    def __init__(self):
        self.requested = False
        self._installed = False
        self._previous = None

    def _handler(self, signum, frame):
        self.requested = True
        previous = self._previous
        if callable(previous):
            previous(signum, frame)
        elif previous != signal.SIG_IGN:
            raise KeyboardInterrupt

    def __enter__(self) -> _InterruptLatch:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.getsignal(signal.SIGINT)
            signal.signal(signal.SIGINT, self._handler)
            self._installed = True
        return self

    def __exit__(self, *exc) -> None:
        if self._installed:
            # None: a handler not set from Python, which cannot be put back; Python's own then
            signal.signal(signal.SIGINT, self._previous if self._previous is not None else signal.default_int_handler)
            self._installed = False

    def check(self) -> None:
        """Raise KeyboardInterrupt if Ctrl-C came (and was lost)."""
        if self.requested:
            raise KeyboardInterrupt("interrupted (Ctrl-C), at the end of a chunk")


def _run_study(config, table, out, chunk_rows, max_memory_mb, restart, progress, stop_after_chunks) -> StudyResult:
    """`run_study`'s work, with `out` (a Path or None) already locked."""
    t0 = time.perf_counter()
    ctx = _run_context(config, table)
    n_rows = table.n_rows
    writer = jax.process_index() == 0
    done = _open_checkpoint(out, config, n_rows, restart) if out is not None else []
    n_resumed = sum(s.stop - s.start for s in done)
    prog = _Progress(n_rows, n_resumed, quiet=not progress)
    new: list[Segment] = []
    latch = _InterruptLatch()
    with latch, ChunkWriter(out, config, n_rows) if out is not None and writer else contextlib.nullcontext() as chunks:
        for g in table.groups:
            pending = _pending_ranges(g.start, g.stop, done)
            if not pending:
                continue
            for a, b, values in _run_group(ctx, g, pending, chunk_rows, max_memory_mb):
                if out is not None:
                    new.append(Segment(a, b, chunks.submit(a, b, values), a) if writer else Segment(a, b))
                else:
                    new.append(Segment(a, b, values=values, first=a))
                prog.update(b - a, f"{g.controller.name}/{g.reference.name}/{g.plant}{g.n_sub or ''}")
                if stop_after_chunks is not None and len(new) >= stop_after_chunks:
                    raise KeyboardInterrupt(f"stopped after {len(new)} chunks")
                latch.check()
    segments = sorted(done + new, key=lambda s: s.start)
    return StudyResult(table, segments, n_rows - n_resumed, n_resumed, time.perf_counter() - t0)


def _run_group(ctx: _RunContext, g, pending: list[tuple[int, int]], chunk_rows, max_memory_mb):
    """Run the `pending` row ranges of group `g` chunk by chunk.

    **Yields:** ``(start, stop, values)`` per chunk, `values` its raw results
    (`RESULT_KEYS`) on the host."""
    plant = ContinuousPlant(g.n_sub) if g.plant == "continuous" else DiscretePlant()
    built = model_of = None
    if not ctx.per_chunk_models:
        # grid loads: the group's models are its grid of model factors, built once
        mcols, model_of = ctx.table.models(g)
        built = _device_controllers(ctx.truth, g, mcols, plant, ctx.dtype, ctx.rep_sh)
    rows_per_chunk = chunk_rows or chunk_rows_for_memory(g.reference.N, g.n_sub, max_memory_mb, ctx.itemsize)
    size = min(rows_per_chunk, sum(b - a for a, b in pending))
    size = -(-size // ctx.n_dev) * ctx.n_dev
    for a, b in _split(pending, size):
        cols = ctx.table.rows(a, b, (*ctx.x_cols, "seed", "draw", *ctx.model_cols))
        if ctx.per_chunk_models:
            ctrl_all, refs_all, Kvals, of_row = _device_controllers(ctx.truth, g, cols, plant, ctx.dtype, ctx.rep_sh, size)
        else:
            ctrl_all, refs_all, Kvals, of_model = built
            of_row = of_model[model_of(a, b)]
        yield a, b, _run_rows(ctx, cols, b - a, size, ctrl_all, refs_all, Kvals, of_row, plant)


def _run_rows(ctx: _RunContext, cols, n: int, size: int, ctrl_all, refs_all, Kvals, of_row, plant) -> dict[str, np.ndarray]:
    """One chunk: its `n` rows (columns `cols`) padded to `size`, placed on
    the devices, run by the compiled chunk and gathered back.

    **Returns:** the raw results of the `n` rows (`RESULT_KEYS`)."""
    pad = np.concatenate([np.arange(n), np.full(size - n, n - 1)])  # one shape per group: no retrace
    X = np.stack([cols[k][pad] for k in ctx.x_cols], axis=1)
    X = put_global(np.asarray(X, ctx.dtype), ctx.mat_sh)
    sd = np.stack([cols["seed"][pad], cols["draw"][pad]], axis=1).astype(np.uint32)
    sd = put_global(sd, ctx.mat_sh)
    idx = put_global(of_row[pad].astype(np.int32), ctx.row_sh)
    rms, lo, hi = ctx.run_chunk(ctrl_all, refs_all, ctx.truth, idx, X, ctx.names, sd, plant, ctx.absolute, ctx.has_noise)
    rms, lo, hi = gather(rms)[:n], gather(lo)[:n], gather(hi)[:n]
    Kvals, tuning = Kvals
    K = Kvals[of_row] if Kvals is not None else np.full(n, np.nan)
    return {"rms_deg": rms, "n_saturated_low": lo, "n_saturated_high": hi, "K": K, "K_bracketed": tuning[of_row]}


def _open_checkpoint(out: Path, config: StudyConfig, n_rows: int, restart: bool) -> list[Segment]:
    """The finished rows of `out`, in every process, with the folder made
    ready for new chunks (by process 0, which alone reads and cleans it; the
    others run the same chunks, collectively, whether or not they see it)."""
    writer = jax.process_index() == 0
    done = load_checkpoint(out, config, n_rows, restart, writer) if writer else []
    if jax.process_count() > 1:
        done = _share_segments(done)
    if writer:
        remove_stale_temps(out)
        if restart and (out / STATE_FILE).exists():
            discard_study_files(out)
        chunk_dir(out).mkdir(parents=True, exist_ok=True)
        write_state(out, config, n_rows)
    return done


def _share_segments(done: list[Segment]) -> list[Segment]:
    """Process 0's finished row ranges, in every process (the others' segments
    name no file: only process 0 reads or writes results)."""
    from jax.experimental import multihost_utils

    ranges = np.asarray([(s.start, s.stop) for s in done], np.int64).reshape(-1, 2)
    k = int(multihost_utils.broadcast_one_to_all(np.asarray(ranges.shape[0], np.int64)))
    if k == 0:
        return []
    mine = ranges if jax.process_index() == 0 else np.zeros((k, 2), np.int64)
    ranges = np.asarray(multihost_utils.broadcast_one_to_all(mine))
    return done if jax.process_index() == 0 else [Segment(int(a), int(b)) for a, b in ranges]


def _device_controllers(truth, g, cols, plant, dtype, sharding, pad_to=None):
    """`build_controllers` for the rows of `cols` (in batches of `pad_to`
    models, and as many controllers, if given), the controllers and
    references replicated on every device, and their gains K on the host
    (None for a compensator) with whether their tuning bracketed its target."""
    ctrl_all, refs_all, bracketed, of_row = build_controllers(truth, g, cols, plant, dtype, pad_to)
    n_models = refs_all.shape[0]
    if pad_to is not None and n_models < pad_to:
        # a chunk's count of distinct models varies: one shape for the compiled chunk
        fill = np.concatenate([np.arange(n_models), np.full(pad_to - n_models, n_models - 1)])
        ctrl_all, refs_all = jax.tree.map(lambda x: x[fill], (ctrl_all, refs_all))
    K = controller_gain(ctrl_all)
    K = None if K is None else np.asarray(K)
    # per model: 1 where K's tuning bracketed its target, 0 where not, -1 where K is not tuned
    tuning = np.full(n_models, -1, np.int8) if bracketed is None else np.asarray(bracketed).astype(np.int8)
    return jax.device_put(ctrl_all, sharding), jax.device_put(refs_all, sharding), (K, tuning), of_row
