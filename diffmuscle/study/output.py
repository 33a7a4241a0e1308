"""A study's results in its output folder: ``results.npz`` (every column),
``results.csv`` (studies of at most `CSV_MAX_ROWS` trials), ``summary.json``,
``config.json`` and the figures, all streamed from the finished chunks in
memory independent of the number of trials."""

from __future__ import annotations

import json
import os
import sys
import zipfile
from pathlib import Path

import numpy as np

from ..io import dumps_json
from ..outputs import atomic_file
from .config import ERROR_KEYS, LOAD_KEYS, StudyConfig, error_column
from .run import K_TUNING_DTYPE, StudyResult
from .summary import summarise_blocks

# A CSV is for a spreadsheet: Excel and LibreOffice hold 1,048,576 rows. A
# larger study writes results.npz only.
CSV_MAX_ROWS = 1_000_000
# The figures of a larger study are drawn from this many of its rows, evenly spaced.
PLOT_MAX_ROWS = 200_000


def csv_cells(col: np.ndarray) -> np.ndarray:
    """A column's CSV cells (strings): integers, booleans and strings as
    they are, floats with 10 significant digits, and an empty cell for a
    non-finite float (a diverged rms, a K that does not apply): the CSV
    holds numbers or empty cells, never ``nan`` or ``inf``."""
    if col.dtype.kind in "iuUb":
        return col.astype(str)
    col = np.asarray(col, np.float64)
    finite = np.isfinite(col)
    return np.where(finite, np.char.mod("%.10g", np.where(finite, col, 0.0)), "")


def varied_columns(config: StudyConfig, result: StudyResult) -> list[str]:
    """The factor columns that take more than one value in the study."""
    names = (
        list(LOAD_KEYS)
        + [error_column(k) for k in config.errors]
        + ["noise_deg", "model_velocity", "model_transform", "plant", "n_sub", "reference", "seed", "draw"]
    )
    first: dict[str, object] = {}
    varied: set[str] = set()
    for _, _, cols in result.blocks(tuple(names)):
        for k in names:
            if k in varied or cols[k].size == 0:
                continue
            first.setdefault(k, cols[k][0])
            if np.any(cols[k] != first[k]):
                varied.add(k)
    return [k for k in names if k in varied]


def write_npz_streamed(path: Path, result: StudyResult) -> None:
    """``results.npz``: one ``.npy`` member per column of `result`, each
    written block by block (the same bytes `np.savez` would hold, with fixed
    zip timestamps, atomically, fsynced)."""
    n = result.table.n_rows
    with atomic_file(path) as tmp:
        with open(tmp, "wb") as fh:
            with zipfile.ZipFile(fh, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
                for name in result.names:
                    dtype = _dtype(result, name)
                    info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                    with zf.open(info, "w", force_zip64=True) as f:
                        header = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": (n,)}
                        np.lib.format.write_array_header_1_0(f, header)
                        for _, _, cols in result.blocks((name,)):
                            f.write(np.ascontiguousarray(cols[name], dtype).tobytes())
            fh.flush()
            os.fsync(fh.fileno())


def _dtype(result: StudyResult, name: str) -> np.dtype:
    if name in result.table.names:
        return result.table.dtype(name)
    fixed = {"status": np.dtype("U8"), "rms_deg": np.dtype(np.float64), "K": np.dtype(np.float64), "K_tuning": K_TUNING_DTYPE}
    return fixed.get(name, np.dtype(np.int64))


def write_csv_streamed(path: Path, result: StudyResult) -> None:
    """``results.csv``: one row per trial, cells as `csv_cells`, block by block."""
    names = result.names
    with atomic_file(path) as tmp:
        with open(tmp, "w", newline="") as f:
            f.write(",".join(names) + "\n")
            for _, _, cols in result.blocks():
                parts = [csv_cells(cols[k]) for k in names]
                lines = parts[0]
                for p in parts[1:]:
                    lines = np.char.add(np.char.add(lines, ","), p)
                f.write("\n".join(lines.tolist()) + "\n")


def count_unbracketed(result: StudyResult) -> dict[str, int]:
    """Per controller name, the trials whose K tuning did not bracket its
    overshoot target (``K_tuning == "unbracketed"``), streamed."""
    counts: dict[str, int] = {}
    for _, _, cols in result.blocks(("controller", "K_tuning")):
        names, n = np.unique(cols["controller"][cols["K_tuning"] == "unbracketed"], return_counts=True)
        for name, k in zip(names.tolist(), n.tolist(), strict=True):
            counts[name] = counts.get(name, 0) + k
    return counts


def plot_sample(result: StudyResult, names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Columns `names` at every row (at most `PLOT_MAX_ROWS`), or at evenly spaced rows beyond."""
    step = -(-result.table.n_rows // PLOT_MAX_ROWS)
    parts = []
    for a, _, cols in result.blocks(names):
        keep = (np.arange(a, a + cols[names[0]].size) % step) == 0
        parts.append({k: v[keep] for k, v in cols.items()})
    return {k: np.concatenate([p[k] for p in parts]) for k in names}


def write_results(
    out: str | os.PathLike, config: StudyConfig, result: StudyResult, plots: bool = True, formats: tuple[str, ...] = ("png",)
) -> dict:
    """Write ``results.npz`` (every column; NaN marks a missing float: the
    rms of a diverged trial, K of a compensator), ``results.csv`` (the same,
    one row per trial, if at most `CSV_MAX_ROWS`; an empty cell where the
    npz has NaN, see `csv_cells`), ``summary.json`` (`summarise` per
    controller, ``n_diverged`` in all), ``config.json`` and, if `plots`,
    the figures to ``out/plots/`` in `formats` (`outputs.FIGURE_FORMATS`;
    each file atomically; the npz byte-reproducible). Streams over the result's blocks: memory does not
    grow with the number of trials. Returns the summary object."""
    out = Path(out)
    n = result.table.n_rows

    def by(keys):
        def blocks():
            for _, _, cols in result.blocks((*keys, "rms_deg")):
                yield tuple(str(cols[k][0]) for k in keys), cols["rms_deg"]

        return summarise_blocks(blocks, keys)

    by_controller = by(("controller",))
    unbracketed = count_unbracketed(result)
    for e in by_controller:
        e["n_K_unbracketed"] = unbracketed.get(e["controller"], 0)
    summary = {
        "config_hash": config.hash,
        "n_trials": n,
        "n_diverged": sum(e["n_diverged"] for e in by_controller),
        "by_controller": by_controller,
    }
    if len(config.references) > 1:
        summary["by_controller_reference"] = by(("controller", "reference"))
    summary["varied"] = varied_columns(config, result)
    write_npz_streamed(out / "results.npz", result)
    if n <= CSV_MAX_ROWS:
        write_csv_streamed(out / "results.csv", result)
    else:
        print(
            f"study: {n} trials, more than the {CSV_MAX_ROWS} of a spreadsheet: no results.csv (see results.npz)", file=sys.stderr
        )
    with atomic_file(out / "summary.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    with atomic_file(out / "config.json") as tmp:
        # everything the hash covers (`config_digest` of all but source, hash and float32 gives it back)
        record = {"source": config.source, "hash": config.hash, "float32": config.float32, **config.canonical}
        tmp.write_text(dumps_json(record) + "\n")
    if plots:
        from .. import plots as plotmod

        errs = [error_column(k) for k in config.errors]
        cols = plot_sample(result, ("controller", "rms_deg", *errs, *LOAD_KEYS))
        figs = plotmod.study_figures(
            cols,
            errs,
            list(LOAD_KEYS),
            units={error_column(k): ERROR_KEYS[k][1] for k in config.errors},
            absolute={error_column(k): config.errors[k].absolute or ERROR_KEYS[k][0] == "absolute" for k in config.errors},
        )
        plotmod.save_figures(figs, out / "plots", formats, dpi=110)
    return summary
