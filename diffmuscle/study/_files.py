"""Small file helpers shared by the study's checkpoint, lock and output."""

from __future__ import annotations

import os
import stat
import sys
import zipfile
from pathlib import Path

import numpy as np

from ..errors import InputError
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


def check_own_path(path: Path, what: str, folder: bool = False) -> None:
    """Refuse (`InputError`, naming `path`) where the study would write its
    `what` (a phrase: "results file", ...) at `path` and finds there
    something it cannot have made: for a file (`folder` False), anything but
    a regular file; for a folder, anything but a real folder. A symbolic
    link is refused either way: replacing it would drop the user's link, and
    writing through it would write outside the output folder. The study
    never deletes or replaces what it did not create, with --restart too;
    the message says what to do. Absent is fine."""
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return
    if stat.S_ISDIR(mode) if folder else stat.S_ISREG(mode):
        return
    kind = (
        "a symbolic link"
        if stat.S_ISLNK(mode)
        else "a folder"
        if stat.S_ISDIR(mode)
        else "a file"
        if stat.S_ISREG(mode)
        else "a special file"
    )
    expected = "a folder" if folder else "a file"
    raise InputError(
        f"{path}: is {kind}, where the study keeps its {what} ({expected} it writes itself); diffmuscle never deletes or "
        "replaces what it did not create, with --restart too: move it away yourself, or choose another --out"
    )
