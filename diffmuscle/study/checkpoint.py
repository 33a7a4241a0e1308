"""Checkpoints: a study's results streamed to ``OUT/chunks/`` one chunk file
per row range, read back (validated) to resume, or to write the results.

An output folder of a study holds (besides the results of `write_results`):

- ``study_state.json``: ``{"config_hash", "n_rows", "format",
  "chunk_format", "source"}``;
- ``study.lock`` while a run is in progress (see `study_lock`);
- ``chunks/rows_AAAAAAA-BBBBBBB.npz``: rows A..B (inclusive, contiguous,
  one group) of one config: arrays chunk_format, config_hash, n_rows, rows,
  rms_deg, n_saturated_low, n_saturated_high, K, K_bracketed (1 where K's
  tuning bracketed its target, 0 where not, -1 where K was not tuned; the
  columnar store of the results; the factor columns are regenerated from
  the config).

A chunk's name is its row range, so a recomputed chunk can only replace a
chunk of the same rows; its config hash is inside, so a chunk of another
config (a folder two runs wrote into) is never taken for this one.
"""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import dataclasses
import json
import re
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io import _short, dumps_json
from ..outputs import FIGURE_FORMATS, atomic_file
from ._files import check_own_path, write_npz
from ._files import remove as _remove
from ._files import warn as _warn
from .config import FORMAT_VERSION, StudyConfig

CHUNK_FORMAT = 3  # 3: K_bracketed
STATE_FILE = "study_state.json"
RESULT_FILES = ("results.npz", "results.csv", "summary.json", "config.json")
# the files `plots.study_figures` can give, in every format `plots.save_figures` writes
PLOT_FILES = tuple(f"{name}.{fmt}" for name in ("rms_vs_errors", "rms_loads") for fmt in FIGURE_FORMATS)
_CHUNK_RE = re.compile(r"rows_(\d{7,})-(\d{7,})\.npz")
_LEGACY_CHUNK_RE = re.compile(r"chunk_\d{6,}\.npz")  # format 1: a serial number, no config hash
RESULT_KEYS = ("rms_deg", "n_saturated_low", "n_saturated_high", "K", "K_bracketed")
_MAX_NAMED = 10  # bad chunks named one by one; the rest are counted in one line


def chunk_dir(out: Path) -> Path:
    return out / "chunks"


def chunk_name(first: int, last: int) -> str:
    """The file name of the chunk of rows ``first..last`` (inclusive)."""
    return f"rows_{first:07d}-{last:07d}.npz"


def chunk_path(out: Path, start: int, stop: int) -> Path:
    """The chunk file of rows ``start:stop`` in the output folder `out`."""
    return chunk_dir(out) / chunk_name(start, stop - 1)


def write_chunk(out: Path, config: StudyConfig, n_rows: int, rows: np.ndarray, values: dict[str, np.ndarray]) -> Path:
    """Write the chunk of the contiguous `rows` with its result `values`
    (each of shape ``(rows.size,)``), stamped with the config hash."""
    path = chunk_path(out, int(rows[0]), int(rows[-1]) + 1)
    write_npz(
        path,
        {
            "chunk_format": np.asarray(CHUNK_FORMAT),
            "config_hash": np.asarray(config.hash),
            "n_rows": np.asarray(n_rows),
            "rows": np.asarray(rows, np.int64),
            "rms_deg": np.asarray(values["rms_deg"], np.float64),
            "n_saturated_low": np.asarray(values["n_saturated_low"], np.int64),
            "n_saturated_high": np.asarray(values["n_saturated_high"], np.int64),
            "K": np.asarray(values["K"], np.float64),
            "K_bracketed": np.asarray(values["K_bracketed"], np.int8),
        },
    )
    return path


class ChunkWriter:
    """Writes chunk files (`write_chunk`) on one background thread, so that
    a chunk's fsync overlaps the next chunk's closed loop; at most
    `max_pending` chunks wait (memory stays bounded). As a context manager
    it waits for every submitted chunk on leaving (an interrupt included),
    and raises the first write error."""

    def __init__(self, out: Path, config: StudyConfig, n_rows: int, max_pending: int = 2):
        self.out, self.config, self.n_rows, self.max_pending = out, config, n_rows, max_pending
        self.pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="diffmuscle-chunks")
        self.pending: collections.deque[concurrent.futures.Future] = collections.deque()

    def submit(self, start: int, stop: int, values: dict[str, np.ndarray]) -> Path:
        """Queue the chunk of rows ``start:stop``; returns its path."""
        while len(self.pending) >= self.max_pending:
            self.pending.popleft().result()
        rows = np.arange(start, stop)
        self.pending.append(self.pool.submit(write_chunk, self.out, self.config, self.n_rows, rows, values))
        return chunk_path(self.out, start, stop)

    def __enter__(self) -> ChunkWriter:
        return self

    def __exit__(self, *exc) -> None:
        try:
            while self.pending:
                self.pending.popleft().result()
        finally:
            self.pool.shutdown(wait=True)


def read_chunk(path: Path, config_hash: str, n_rows: int) -> tuple[np.ndarray, dict[str, np.ndarray]] | str:
    """The rows and results of a chunk file, or why it cannot be used (a
    short phrase for the warning)."""
    m = _CHUNK_RE.fullmatch(path.name)
    if m is None:
        return "not a chunk name"
    first, last = int(m.group(1)), int(m.group(2))
    if not first <= last < n_rows:
        return f"rows {first}..{last} are not within this study's {n_rows} rows"
    try:
        # anything np.load or a damaged zip member can raise (BadZipFile,
        # EOFError, ValueError, OSError, zlib.error, ...) means the same
        # here: the file is not a chunk we wrote; name it and recompute
        # (our own file object: np.load leaks the one it opens when the zip is bad)
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
            missing = [k for k in ("chunk_format", "config_hash", "n_rows", "rows", *RESULT_KEYS) if k not in z.files]
            if missing:
                return f"not a chunk of format {CHUNK_FORMAT} (no {', '.join(missing)})"
            if z["chunk_format"].shape != () or int(z["chunk_format"]) != CHUNK_FORMAT:
                return f"chunk format {z['chunk_format']!s}, expected {CHUNK_FORMAT}"
            h = str(z["config_hash"])
            if h != config_hash:
                return f"written by another config (hash {h}, this study {config_hash})"
            if z["n_rows"].shape != () or int(z["n_rows"]) != n_rows:
                return f"written for a study of {int(z['n_rows'])} rows, this one has {n_rows}"
            rows = z["rows"]
            if rows.dtype.kind not in "iu" or not np.array_equal(rows, np.arange(first, last + 1)):
                return f"its rows do not match its name ({first}..{last})"
            values = {k: z[k] for k in RESULT_KEYS}
    except Exception as e:  # see the comment above
        return f"unreadable ({type(e).__name__}: truncated or corrupt)"
    for k, v in values.items():
        if v.shape != rows.shape or v.dtype.kind not in ("f" if k in ("rms_deg", "K") else "iu"):
            return f"its {k} has shape {v.shape} and dtype {v.dtype}, expected ({rows.size},) numbers"
    return rows, values


def _is_own_temp(name: str, finals: tuple[str, ...] | re.Pattern) -> bool:
    """Whether `name` is an `atomic_file`/`atomic_dir` temporary of one of
    our files (``.NAME.XXXXXX.tmp``, or ``.old`` for a replaced folder),
    left by a run killed mid-write; `finals` are our files' names."""
    if not (name.startswith(".") and name.endswith((".tmp", ".old"))):
        return False
    base = name[1:].rsplit(".", 2)[0]
    return bool(finals.fullmatch(base)) if isinstance(finals, re.Pattern) else base in finals


def discard_study_files(out: Path) -> list[str]:
    """``--restart``: delete what a study wrote to `out` (its chunks, its
    results and figures, their temporaries), and nothing else; a folder
    left empty is removed. Returns the names deleted (relative to `out`)."""
    gone = []
    cdir = chunk_dir(out)
    if cdir.is_dir():
        for f in cdir.iterdir():
            own = _CHUNK_RE.fullmatch(f.name) or _LEGACY_CHUNK_RE.fullmatch(f.name) or _is_own_temp(f.name, _CHUNK_RE)
            if own and f.is_file() and not f.is_symlink():
                _remove(f)
                gone.append(f"chunks/{f.name}")
        with contextlib.suppress(OSError):
            cdir.rmdir()  # only if empty: a user's file in it stays, and so does the folder
    for name in RESULT_FILES:
        f = out / name
        if f.is_file() and not f.is_symlink():
            _remove(f)
            gone.append(name)
    pdir = out / "plots"
    if pdir.is_dir() and not pdir.is_symlink():
        for name in PLOT_FILES:
            f = pdir / name
            if f.is_file() and not f.is_symlink():
                _remove(f)
                gone.append(f"plots/{name}")
        with contextlib.suppress(OSError):
            pdir.rmdir()
    return gone


def check_study_paths(out: Path, results: bool = True, plots: bool = True) -> None:
    """Refuse (`InputError`), before a run computes anything, what the
    study would have to replace or write through at its own paths in `out`
    (`check_own_path`): its state, its chunks (the folder and every entry
    of a chunk's name), and if `results` its result files and if `plots`
    its figures. A folder or link there was reported deleted and was not,
    then crashed the write (IsADirectoryError), or a link was silently
    replaced by a file (an audit, 2026-12-25); ``--restart`` leaves them too."""
    check_own_path(out / STATE_FILE, "checkpoint state")
    cdir = chunk_dir(out)
    check_own_path(cdir, "chunk folder", folder=True)
    if cdir.is_dir():
        for f in sorted(cdir.iterdir()):
            if _CHUNK_RE.fullmatch(f.name) or _LEGACY_CHUNK_RE.fullmatch(f.name):
                check_own_path(f, "chunk of results")
    if results:
        for name in RESULT_FILES:
            check_own_path(out / name, "results")
    if plots:
        pdir = out / "plots"
        check_own_path(pdir, "figure folder", folder=True)
        for name in PLOT_FILES:
            check_own_path(pdir / name, "figure")


def remove_stale_temps(out: Path) -> None:
    """Temporaries of a run killed mid-write (only ours, by name). A
    temporary folder (of ``plots``) loses only the figure files a study
    writes, and goes only if that leaves it empty: a folder of that name
    holding anything else is not all ours, and stays."""
    for d, finals in ((chunk_dir(out), _CHUNK_RE), (out, (*RESULT_FILES, STATE_FILE, "plots"))):
        if not d.is_dir():
            continue
        for f in d.iterdir():
            if not _is_own_temp(f.name, finals) or f.is_symlink():
                continue
            if f.is_dir():
                for g in f.iterdir():
                    if g.name in PLOT_FILES and g.is_file() and not g.is_symlink():
                        _remove(g)
                with contextlib.suppress(OSError):
                    f.rmdir()
            else:
                _remove(f)


@dataclasses.dataclass(frozen=True)
class Segment:
    """Finished rows ``start:stop`` of one group: their results are in the
    chunk file `path` (whose first row is `first`), or in `values` (a run
    without checkpoints)."""

    start: int
    stop: int
    path: Path | None = None
    first: int = 0
    values: dict[str, np.ndarray] | None = dataclasses.field(default=None, repr=False)

    def read(self, keys: tuple[str, ...] = RESULT_KEYS) -> dict[str, np.ndarray]:
        """The results `keys` of rows ``start:stop``, shape ``(stop - start,)`` each."""
        a, b = self.start - self.first, self.stop - self.first
        if self.values is not None:
            return {k: self.values[k][a:b] for k in keys}
        with open(self.path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
            return {k: z[k][a:b] for k in keys}


def write_state(out: Path, config: StudyConfig, n_rows: int) -> None:
    """The folder's ``study_state.json`` (which config its chunks are of)."""
    state = {
        "config_hash": config.hash,
        "n_rows": n_rows,
        "format": FORMAT_VERSION,
        "chunk_format": CHUNK_FORMAT,
        "source": config.source,
    }
    with atomic_file(out / STATE_FILE) as tmp:
        tmp.write_text(dumps_json(state) + "\n")


def covered(segments: list[Segment], start: int, stop: int) -> bool:
    """Whether every row of ``start:stop`` is in one of the sorted, disjoint `segments`."""
    row = start
    for s in segments:
        if s.start > row:
            break
        row = max(row, s.stop)
    return row >= stop


def load_checkpoint(out: Path, config: StudyConfig, n_rows: int, restart: bool, writer: bool = True) -> list[Segment]:
    """The finished rows of an output folder's chunks, as sorted, disjoint
    segments (none if there is no checkpoint, or with `restart`); each chunk
    is validated and its results left on disk. Refuses (`InputError`) a
    folder whose ``study_state.json`` is of another config unless `restart`.
    A chunk that cannot be used (truncated, corrupt, of another config, of
    the old serial-numbered format) is named in a one-line warning on
    stderr, deleted (if `writer`) and its rows are run again; a folder, link
    or other non-file at a chunk's name is refused (`check_own_path`), never
    deleted. A state whose config hash is this config's but whose n_rows is
    not is refused as inconsistent, naming the field."""
    state_path = out / STATE_FILE
    if restart or not state_path.exists():
        return []
    try:
        state = json.loads(state_path.read_text())
        if not isinstance(state, dict):
            raise ValueError("not an object")
    except (ValueError, UnicodeDecodeError, OSError):
        raise InputError(f"{state_path}: unreadable checkpoint state; use --restart to start over") from None
    if state.get("config_hash") != config.hash:
        raise InputError(
            f"{out}: holds a study of a different config (hash {_short(state.get('config_hash'))}, this config "
            f"{config.hash}); refusing to resume. Use --restart to discard it and start over, or choose another --out"
        )
    n = state.get("n_rows")
    if not isinstance(n, int) or isinstance(n, bool) or n != n_rows:
        # the hash is this config's, so its row count is known: the state contradicts itself (edited, damaged)
        raise InputError(
            f"{state_path}: field n_rows is {_short(n)}, but its config_hash {config.hash} is this config's, whose table "
            f"has n_rows = {n_rows}: the checkpoint state is inconsistent (edited or damaged); refusing to resume. Use "
            "--restart to discard it and start over, or choose another --out"
        )
    cdir = chunk_dir(out)
    bad: list[tuple[Path, str]] = []
    good: list[tuple[int, int, Path]] = []
    files = sorted(cdir.iterdir()) if cdir.is_dir() else []
    for f in files:
        if not (_LEGACY_CHUNK_RE.fullmatch(f.name) or _CHUNK_RE.fullmatch(f.name)):
            continue  # not ours: left alone
        check_own_path(f, "chunk of results")  # a folder or link: not ours to delete or to replace
        if _LEGACY_CHUNK_RE.fullmatch(f.name):
            got = "an old serial-numbered chunk without a config hash"
        else:
            got = read_chunk(f, config.hash, n_rows)
        if isinstance(got, str):
            bad.append((f, got))
            continue
        rows, _ = got
        good.append((int(rows[0]), int(rows[-1]) + 1, f))
    segments: list[Segment] = []
    for a, b, f in sorted(good, key=lambda t: (t[0], -t[1])):
        done_to = segments[-1].stop if segments else 0
        if b > done_to:  # rows already held by an earlier chunk are read from that one
            segments.append(Segment(max(a, done_to), b, f, a))
    fate = "deleted" if writer else "left to the writing process"  # the message says what was done
    for i, (f, why) in enumerate(bad):
        if writer:
            _remove(f)  # ours by its name; its rows get a new chunk if no other chunk holds them
        if i < _MAX_NAMED:
            m = _CHUNK_RE.fullmatch(f.name)
            held = m is not None and int(m.group(2)) < n_rows and covered(segments, int(m.group(1)), int(m.group(2)) + 1)
            _warn(f"{f}: {why}; {fate}" + (" (its rows are in other chunks)" if held else ", its rows run again"))
    if len(bad) > _MAX_NAMED:
        _warn(f"and {len(bad) - _MAX_NAMED} more unusable chunks in {cdir}; {fate}, their rows run again")
    return segments
