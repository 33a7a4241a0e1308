"""Small file helpers shared by the study's checkpoint, lock and output."""

from __future__ import annotations

import os
import sys
import zipfile
from pathlib import Path

import numpy as np

from ..outputs import atomic_file


def warn(msg: str) -> None:
    """One line on stderr (not `warnings.warn`: no source-line echo)."""
    print(f"study: warning: {msg}", file=sys.stderr, flush=True)


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write `arrays` as an uncompressed ``.npz`` atomically and
    reproducibly: fixed zip timestamps (np.savez stamps the current time,
    so equal arrays would give different bytes), fsync before the rename."""
    with atomic_file(path) as tmp:
        with open(tmp, "wb") as fh:
            with zipfile.ZipFile(fh, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
                for name, a in arrays.items():
                    info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                    with zf.open(info, "w", force_zip64=True) as f:
                        np.lib.format.write_array(f, np.asanyarray(a), allow_pickle=False)
            fh.flush()
            os.fsync(fh.fileno())


def remove(path: Path) -> None:
    try:
        path.unlink()
    except FileNotFoundError:
        pass
